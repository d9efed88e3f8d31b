"""Seeing what the model predicts: 3DGS / voxel-mesh PLY exports and a self-contained browser viewer.

* :mod:`vg3s.viz.scene`: one sample's voxels, Gaussians, cameras and metrics (``SampleGaussians``, ``Scene``);
* :mod:`vg3s.viz.voxels`: drawn voxels and their exposed faces;
* :mod:`vg3s.viz.ply`: ``write_gaussian_ply`` (3D Gaussian Splatting layout), ``write_voxel_ply``;
* :mod:`vg3s.viz.viewer`: ``write_viewer`` (one HTML file, three.js inlined);
* :mod:`vg3s.viz.cli`: ``python -m vg3s view RUN_DIR``; :mod:`vg3s.viz.browser`: headless Chromium for tests.
"""
