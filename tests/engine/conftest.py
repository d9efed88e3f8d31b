"""A tiny end-to-end configuration shared by the engine tests (seconds per run on 2 cores)."""

from __future__ import annotations

from pathlib import Path

import pytest

#: frozen tiny VGGT + small HGFA + a 48-Gaussian one-block decoder on a 20 x 20 x 4 grid, 28 x 56 images
TINY = [
    "+vfm=vggt", "+adapter=hgfa", "vfm.variant=tiny",  # the demo preset's VGGT is the N = 12 deep one
    "data.synthetic.num_train=2", "data.synthetic.num_val=2", "data.synthetic.frames_per_scene=2",
    "data.synthetic.native_size=[56,112]", "data.image_size=[28,56]",
    "data.grid.pc_range=[-20,-20,-4,20,20,4]", "data.grid.voxel_size=2.0",
    "decoder.num_gaussians=48", "decoder.num_random=16", "decoder.num_blocks=1", "decoder.dim=32",
    "decoder.ffn_dim=64", "decoder.depth_bins=16", "adapter.groups=2", "adapter.hidden_dims_schedule=[16,16,16,16]",
    "train.warmup_iters=2", "train.lr=2e-3", "train.log_every=1", "train.tensorboard=false",
    "predict.num_samples=1",
]
#: the same without the synthetic generator's keys, for the other datasets
TINY_MODEL = [o for o in TINY if not o.startswith(("data.synthetic.", "data.grid.", "data.image_size"))]


@pytest.fixture(scope="session")
def synthetic_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("synthetic-cache")


@pytest.fixture
def tiny_cfg(synthetic_cache, tmp_path):
    """``tiny_cfg(*overrides, run="run")`` -> a composed tiny config writing into ``tmp_path / run``."""
    from vg3s.registry.compose import compose

    def make(*overrides: str, run: str = "run"):
        return compose([*TINY, f"data.synthetic.cache_dir={synthetic_cache}", f"run_dir={tmp_path / run}",
                        *overrides])

    return make

