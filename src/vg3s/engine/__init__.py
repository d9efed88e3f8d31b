"""Training, evaluation and prediction: the Hydra task behind ``python -m vg3s``."""
