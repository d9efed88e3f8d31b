"""The dataset formats are parallel packages, found by the registry the data CLI iterates."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from importlib import import_module
from pathlib import Path

import pytest

from vg3s.data.cli import main as data_cli
from vg3s.data.configs import GridConfig, SyntheticConfig
from vg3s.data.formats import DatasetFormat, dataset_formats, get_format
from vg3s.errors import DataError

FORMATS = Path(__file__).resolve().parents[2] / "src" / "vg3s" / "data" / "formats"


def test_every_format_is_one_package_with_the_same_modules():
    found = dataset_formats()
    assert list(found) == ["nuscenes", "occ3d", "kitti360"]  # the default first, then by rank
    for name, fmt in found.items():
        assert isinstance(fmt, DatasetFormat)
        assert {"labels.py", "reader.py", "writer.py", "config.py"} <= {p.name for p in (FORMATS / name).glob("*.py")}
        for field in ("writer", "reader") + (("info_builder",) if fmt.infos else ()):
            assert callable(fmt.load(field)), (name, field)
    assert [f.infos for f in found.values() if f.infos] == ["gaussianformer", "occ3d"]
    with pytest.raises(DataError, match="unknown dataset format 'nope'"):
        get_format("nope")


def test_the_old_module_paths_name_the_same_objects():
    pairs = {"vg3s.data.dataset": ("vg3s.data.multiview", "collate_batch"),
             "vg3s.data.datasets": ("vg3s.data.formats.occ3d.config", "Occ3DDataConfig"),
             "vg3s.data.nuscenes": ("vg3s.data.formats.nuscenes.labels", "SURROUNDOCC_LABELS"),
             "vg3s.data.occ3d": ("vg3s.data.formats.occ3d.reader", "Occ3DDataset"),
             "vg3s.data.kitti360": ("vg3s.data.formats.kitti360.calib", "load_kitti360_calib"),
             "vg3s.data.synthetic": ("vg3s.data.formats.nuscenes.writer", "generate_dataset"),
             "vg3s.data.infos": ("vg3s.data.formats.nuscenes.infos", "validate_infos"),
             "vg3s.data.builder": ("vg3s.data.formats.kitti360.reader", "build_kitti360"),
             "vg3s.occupancy.rayiou": ("vg3s.data.rays", "cast_rays")}
    for old, (new, name) in pairs.items():
        assert getattr(import_module(old), name) is getattr(import_module(new), name), old


def _imports(code: str) -> str:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout


def test_configs_are_torch_free_and_reading_occ3d_does_not_render():
    configs = "; ".join(f"import vg3s.data.formats.{n}.config" for n in dataset_formats())
    out = _imports(f"import sys; {configs}; import vg3s.data.datasets; from vg3s.data.formats import dataset_formats; "
                   "dataset_formats(); print('torch' in sys.modules)")
    assert out.strip() == "False"
    out = _imports("import sys; import vg3s.data.formats.occ3d.reader; "
                   "print(sorted(m for m in sys.modules if m in ('vg3s.data.render', 'vg3s.data.world') "
                   "or m.startswith('vg3s.occupancy')))")
    assert out.strip() == "[]"


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


def test_generate_through_the_registry_writes_what_the_writer_writes(tmp_path, capsys):
    args = ["--num-train", "2", "--num-val", "1", "--frames-per-scene", "2", "--seed", "3", "--native-size", "24", "40"]
    assert data_cli(["generate", "--out", str(tmp_path / "cli"), *args, "--pc-range", "-20", "-20", "-4", "20", "20",
                     "4"]) == 0
    assert "train with data=synthetic" in capsys.readouterr().out
    synth = SyntheticConfig(num_train=2, num_val=1, frames_per_scene=2, seed=3, native_size=[24, 40])
    get_format("nuscenes").load("writer")(tmp_path / "direct", synth, GridConfig([-20.0, -20.0, -4.0, 20.0, 20.0, 4.0],
                                                                                 1.0), show_progress=False)
    assert _digests(tmp_path / "cli") == _digests(tmp_path / "direct")
    with pytest.raises(DataError, match="--format kitti360 has a fixed label grid"):
        data_cli(["generate", "--out", str(tmp_path / "k"), "--format", "kitti360", "--voxel-size", "0.5"])
