"""A plugin author's first sweep, through the public commands only (docs/plugins.md, "Your first sweep").

The test writes a throwaway adapter package into a temporary folder -- a config dataclass, an ``Adapter`` that
averages the VFM's layers into a strided conv pyramid, its own conformance test -- and makes it discoverable as
an installed distribution would be (a ``.dist-info`` with ``entry_points.txt`` on ``PYTHONPATH``; what ``pip
install -e`` leaves, without the minute pip takes). Then, each as a subprocess: ``python -m vg3s plugins`` lists
it, ``pytest`` runs its conformance test, ``python -m vg3s --multirun`` sweeps it against ``hgfa`` with 2 seeds
for 2 training steps on tiny synthetic data, and ``python -m vg3s report`` lays the sweep out: one row per
adapter, n = 2 each.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

CONFIG = '''
"""Config of the meanpool adapter: light (no torch), vg3s imports it to list and compose plugins."""
from dataclasses import dataclass


@dataclass
class MeanPoolConfig:
    """Mean of every VFM layer, a 1x1 projection, then stride-2 convs: ``levels`` pyramid levels."""

    _target_: str = "vg3s_meanpool.model.MeanPool"
    levels: int = 3
'''

MODEL = '''
"""The meanpool adapter: vg3s's Adapter base class checks the tokens, so forward only computes."""
import torch
from torch import nn

from vg3s.errors import ConfigError
from vg3s.interfaces import Adapter, FeaturePyramid, PyramidSpec


class MeanPool(Adapter):
    def __init__(self, spec, out_dim, levels=3):
        super().__init__(spec, out_dim)
        if len(set(spec.token_dims)) > 1 or len(set(spec.grids)) > 1:
            raise ConfigError("meanpool needs one token width and grid for every layer (a ViT-style VFM)")
        self.levels = levels
        self.proj = nn.Conv2d(spec.token_dims[0], out_dim, 1)
        self.down = nn.ModuleList(nn.Conv2d(out_dim, out_dim, 3, stride=2, padding=1) for _ in range(levels - 1))

    @property
    def pyramid(self):
        return PyramidSpec(tuple(float(self.in_spec.strides[0] * 2**k) for k in range(self.levels)), self.out_dim)

    def forward(self, tokens):
        x = torch.stack(tokens.layers).mean(0)  # [B, S, L, D]
        b, s = x.shape[:2]
        h, w = tokens.grids[0]
        maps = [self.proj(x.flatten(0, 1).transpose(1, 2).reshape(b * s, -1, h, w))]
        for conv in self.down:
            maps.append(conv(maps[-1]))
        return FeaturePyramid([m.unflatten(0, (b, s)) for m in maps], list(self.pyramid.strides))
'''

CONFORMANCE = '''
from vg3s_meanpool.model import MeanPool

from vg3s.testing import check_adapter, small_spec


def test_meanpool_contract():
    out = check_adapter(lambda spec, dim: MeanPool(spec, dim), spec=small_spec(num_layers=4))
    assert len(out.levels) == 3
'''

ENTRY_POINTS = """
[vg3s.adapter]
meanpool = vg3s_meanpool.config:MeanPoolConfig
"""

#: two training steps of the demo pipeline on a few tiny synthetic samples (cf. tests/report/test_experiments.py)
TINY = [
    "vfm.variant=tiny",  # the demo preset's VGGT is the N = 12 deep one; the sweep is about the adapters
    "data.synthetic.num_train=2", "data.synthetic.num_val=1", "data.synthetic.frames_per_scene=1",
    "data.synthetic.native_size=[56,112]", "data.image_size=[28,56]",
    "data.grid.pc_range=[-20,-20,-4,20,20,4]", "data.grid.voxel_size=2.0",
    "decoder.num_gaussians=48", "decoder.num_random=16", "decoder.num_blocks=1", "decoder.dim=32",
    "decoder.ffn_dim=64", "decoder.depth_bins=16", "train.max_steps=2", "train.warmup_iters=1",
    "train.log_every=1", "train.tensorboard=false", "predict.num_samples=1",
]


def write_plugin(root: Path) -> Path:
    """The package ``vg3s_meanpool`` and its distribution metadata in ``root`` (a ``sys.path`` entry)."""
    pkg = root / "vg3s_meanpool"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text('"""A throwaway vg3s adapter plugin."""\n')
    (pkg / "config.py").write_text(textwrap.dedent(CONFIG).lstrip())
    (pkg / "model.py").write_text(textwrap.dedent(MODEL).lstrip())
    dist = root / "vg3s_meanpool-0.1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: vg3s-meanpool\nVersion: 0.1.0\n")
    (dist / "entry_points.txt").write_text(ENTRY_POINTS.lstrip())
    tests = root.parent / "tests"
    tests.mkdir()
    (tests / "test_meanpool.py").write_text(textwrap.dedent(CONFORMANCE).lstrip())
    return tests


def test_a_plugin_authors_first_sweep(tmp_path):
    site = tmp_path / "plugin" / "src"
    tests = write_plugin(site)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), *filter(None, [os.environ.get("PYTHONPATH")])]),
           "OMP_NUM_THREADS": "1"}

    def run(*args: str, timeout: int = 120) -> subprocess.CompletedProcess:
        out = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=tmp_path,
                             check=False, timeout=timeout)
        assert out.returncode == 0, f"{' '.join(args)}:\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}"
        return out

    # 1. listed, as an installed distribution's plugin
    rows = [line.split() for line in run("-m", "vg3s", "plugins").stdout.splitlines()]
    assert ["adapter", "meanpool", "vg3s-meanpool", "0.1.0", "vg3s_meanpool.model.MeanPool", "ok"] in rows

    # 2. conformance-checked by its own test (vg3s.testing)
    assert "1 passed" in run("-m", "pytest", "-q", "-p", "no:cacheprovider", str(tests)).stdout

    # 3. swept against hgfa with 2 seeds; the sweep writes its report when it ends
    sweep = tmp_path / "multirun" / "first-sweep"
    run("-m", "vg3s", "--multirun", "+vfm=vggt", "+adapter=hgfa,meanpool", "seeds=2", f"hydra.sweep.dir={sweep}",
        f"data.synthetic.cache_dir={tmp_path / 'synthetic'}", *TINY, timeout=300)
    assert sorted(p.name for p in sweep.iterdir() if p.is_dir()) == ["0", "1", "2", "3"]
    assert "| adapter=meanpool | ok | 2 | 0,1 |" in (sweep / "table.md").read_text()

    # 4. reported (again) by the report command: the two adapters as rows, n = 2 each, compared with the first
    (sweep / "table.md").unlink()
    out = run("-m", "vg3s", "report", str(sweep)).stdout
    assert "reference row **adapter=hgfa**" in out and "p (mIoU)" in out
    with (sweep / "table.csv").open() as f:
        table = [(r["key"], r["status"], r["n"], r["seeds"]) for r in csv.DictReader(f)]
    assert table == [("adapter=hgfa", "ok", "2", "0 1"), ("adapter=meanpool", "ok", "2", "0 1")]
