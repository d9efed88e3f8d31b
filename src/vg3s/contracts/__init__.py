"""The contracts between the pieces of a vg3s pipeline, one small module each; :mod:`vg3s.interfaces`
re-exports the public names and is where plugins import them from.

* :mod:`.tokens`: the values between the plugins and their up-front declarations (``VFMSpec``, ``VFMTokens``,
  ``PyramidSpec``, ``FeaturePyramid``);
* :mod:`.vfm` / :mod:`.adapter`: the plugin base classes (the VFM's frozen and compute-dtype policy);
* :mod:`.decoder`: ``VoxelGrid`` and ``GaussianSet``;
* :mod:`.batch`: ``MultiViewBatch``;
* :mod:`.labels`: the ignored label id (torch-free);
* :mod:`.checks`: the value checks and when the costly (host-synchronising) ones run.

This ``__init__`` imports nothing, so a torch-free module here (``labels``) costs no torch import.
"""
