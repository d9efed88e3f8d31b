"""Pretraining small VFMs on the synthetic world (the shipped demo weights in :mod:`vg3s.weights`).

* :mod:`~vg3s.vfm.pretrain.data` -- the pool of rendered views (seeds disjoint from the occupancy splits);
* :mod:`~vg3s.vfm.pretrain.heads` -- light dense / camera heads, dropped after pretraining;
* :mod:`~vg3s.vfm.pretrain.objectives` -- VGGT-style geometry and the semantic-only contrast;
* :mod:`~vg3s.vfm.pretrain.loop` -- the resumable training loop;
* :mod:`~vg3s.vfm.pretrain.export` -- official-layout export and shipping into ``vg3s/weights``;
* :mod:`~vg3s.vfm.pretrain.cli` -- ``python -m vg3s pretrain``.
"""
