"""Pretraining small VFMs on the synthetic world (the shipped demo weights in :mod:`vg3s.weights`).

* :mod:`~vg3s.vfm.pretrain.data` -- the pool of rendered views (seeds disjoint from the occupancy splits);
* :mod:`~vg3s.vfm.pretrain.heads` -- light dense / camera heads, dropped after pretraining;
* :mod:`~vg3s.vfm.pretrain.objectives` -- VGGT-style geometry, DVGT's ego geometry over frames and the
  label-supervised 2D control;
* :mod:`~vg3s.vfm.pretrain.ssl` -- DINOv2's and DINOv3's self-supervised objectives (no labels);
* :mod:`~vg3s.vfm.pretrain.probes` -- linear depth / semantic probes of frozen tokens on held-out scenes;
* :mod:`~vg3s.vfm.pretrain.loop` -- the resumable training loop;
* :mod:`~vg3s.vfm.pretrain.export` -- official-layout export and shipping into ``vg3s/weights``;
* :mod:`~vg3s.vfm.pretrain.cli` -- ``python -m vg3s pretrain``.
"""
