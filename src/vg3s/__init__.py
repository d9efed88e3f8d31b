"""vg3s: visual-geometry-grounded Gaussian splatting for semantic occupancy prediction."""

__version__ = "0.1.0"
