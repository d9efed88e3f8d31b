import subprocess
import sys
import types

import pytest
from omegaconf import OmegaConf
from synth_helpers import tiny_grid, tiny_synth

import vg3s.data.formats.nuscenes.writer as synthetic
from vg3s.data.builder import build_datasets, native_image_size, voxel_grid
from vg3s.data.configs import to_data_config
from vg3s.data.datasets import NuScenesDataConfig, SyntheticDataConfig
from vg3s.data.files import load_pickle
from vg3s.data.infos import validate_infos
from vg3s.errors import ConfigError, DataError, PluginError
from vg3s.registry.compose import compose


def _cfg(cache, **synth):
    synth = tiny_synth(num_train=2, num_val=1, cache_dir=str(cache), **synth)
    return SyntheticDataConfig(grid=tiny_grid(), synthetic=synth)


def test_synthetic_cache_is_generated_once_reused_and_keyed_by_parameters(tmp_path, monkeypatch):
    cfg = _cfg(tmp_path)
    train, val = build_datasets(cfg, (32, 56))
    assert (len(train), len(val)) == (2, 1)
    assert train.photometric and not val.photometric
    key = synthetic.cache_key(cfg.synthetic, cfg.grid)
    assert (tmp_path / key / "manifest.json").is_file()

    def boom(*a, **k):
        raise AssertionError("regenerated although the cache is valid")

    with monkeypatch.context() as m:
        m.setattr(synthetic, "generate_dataset", boom)
        again, _ = build_datasets(cfg, (32, 56))
    assert again.root == train.root
    changed = _cfg(tmp_path, seed=99)
    assert synthetic.cache_key(changed.synthetic, changed.grid) != key
    other, _ = build_datasets(changed, (32, 56))
    assert other.root != train.root and other.root.parent == train.root.parent


def test_interrupted_generation_is_never_reused(tmp_path, monkeypatch):
    cfg = _cfg(tmp_path, seed=7)
    real = synthetic.generate_split
    calls = []

    def dies_on_val(root, spec, progress=None, pool=None):
        if spec.name == "val":
            raise KeyboardInterrupt
        calls.append(spec.name)
        return real(root, spec, progress, pool)

    with monkeypatch.context() as m:
        m.setattr(synthetic, "generate_split", dies_on_val)
        with pytest.raises(KeyboardInterrupt):
            build_datasets(cfg, (32, 56))
    key = synthetic.cache_key(cfg.synthetic, cfg.grid)
    assert calls == ["train"] and not (tmp_path / key).exists()
    train, val = build_datasets(cfg, (32, 56))  # starts over, completes
    assert (tmp_path / key / "manifest.json").is_file() and len(val) == 1


def test_explicit_synthetic_root_must_match_the_grid(tiny_root):
    cfg = SyntheticDataConfig(root=str(tiny_root), grid=tiny_grid())
    train, val = build_datasets(cfg, (48, 80))
    assert train.root == tiny_root and len(val) == 2
    with pytest.raises(DataError, match="was generated for data.grid"):
        build_datasets(SyntheticDataConfig(root=str(tiny_root)), (48, 80))


def test_the_data_nodes_compose_into_their_config_classes(tmp_path):
    """``data=synthetic`` / ``data=nuscenes`` are the dataclasses (paper defaults; the demo preset's values)."""
    for name, cls in (("synthetic", SyntheticDataConfig), ("nuscenes", NuScenesDataConfig)):
        paper = compose(["+vfm=vggt", "+adapter=hgfa", "preset=paper", f"data={name}"]).data
        assert OmegaConf.get_type(paper) is cls and paper.name == name and paper.image_size is None
        assert voxel_grid(to_data_config(paper)).shape == (200, 200, 16)
    demo = to_data_config(compose(["+vfm=vggt", "+adapter=hgfa"]).data)
    assert voxel_grid(demo).shape == (48, 48, 8) and demo.image_size == [112, 224]
    assert native_image_size(demo) == (144, 256) and (demo.synthetic.num_train, demo.synthetic.num_val) == (96, 24)
    assert native_image_size(to_data_config({"name": "nuscenes"})) == (900, 1600)
    node = {"synthetic": {"cache_dir": str(tmp_path), "num_train": 1, "num_val": 1, "native_size": [48, 80]},
            "grid": {"pc_range": [-20, -20, -4, 20, 20, 4], "voxel_size": 1.0}}
    train, _ = build_datasets(node, (48, 80))
    assert train[0]["images"].shape == (1, 6, 3, 48, 80)
    with pytest.raises(ConfigError) as e:
        to_data_config({**node, "colour": 1, "grid": {"voxel_sise": 2}})
    assert "data.colour: not a setting" in str(e.value) and "data.grid.voxel_sise" in str(e.value)
    assert "did you mean voxel_size?" in str(e.value)


def test_bad_config_values_are_reported():
    with pytest.raises(PluginError, match="no dataset plugin named 'kitti'.*kitti360_sscbench"):
        to_data_config({"name": "kitti", "image_size": [0, 10]})
    with pytest.raises(ConfigError) as e:
        to_data_config({"name": "nuscenes", "image_size": [0, 10], "num_frames": 0})
    assert "data.image_size" in str(e.value) and "data.num_frames" in str(e.value)


def test_missing_nuscenes_root_says_where_and_how(tmp_path):
    cfg = NuScenesDataConfig(root=str(tmp_path / "nuscenes"))
    with pytest.raises(DataError) as e:
        build_datasets(cfg, (294, 518))
    msg = str(e.value)
    assert str(tmp_path / "nuscenes") in msg and "surroundocc/samples" in msg and "data=synthetic" in msg


def test_cli_generate_and_show(tmp_path, capsys):
    from vg3s.data.cli import main

    out = tmp_path / "ds"
    args = ["--num-train", "1", "--num-val", "1", "--frames-per-scene", "1", "--pc-range", "-20", "-20", "-4",
            "20", "20", "4", "--native-size", "48", "80"]
    assert main(["generate", "--out", str(out), *args]) == 0
    assert (out / "manifest.json").is_file()
    png = tmp_path / "show.png"
    assert main(["show", "--root", str(out), "--split", "train", "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    with pytest.raises(DataError, match="outside the 1 samples"):
        main(["show", "--root", str(out), "--index", "5", "-o", str(png)])


def test_cli_runs_as_a_module_and_reports_a_missing_root(tmp_path):
    r = subprocess.run([sys.executable, "-m", "vg3s", "data", "show", "--root", str(tmp_path / "none"), "-o",
                        str(tmp_path / "x.png")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "data generate" in r.stderr


class _FakeNuScenes:
    """The few nuscenes-devkit tables the info builder reads: one train scene with two samples."""

    def __init__(self, version, dataroot, verbose):
        from vg3s.data.geometry import CAMERA_NAMES

        self.tables = {"sample": {}, "sample_data": {}, "calibrated_sensor": {}, "ego_pose": {}}
        self.scene = [{"token": "sc1", "name": "scene-0001", "first_sample_token": "s0"},
                      {"token": "sc2", "name": "scene-0999", "first_sample_token": "s9"}]
        for tok, nxt, ts in (("s0", "s1", 100), ("s1", "", 600), ("s9", "", 50)):
            data = {}
            for i, name in enumerate((*CAMERA_NAMES, "LIDAR_TOP")):
                sd = f"{tok}-{name}"
                data[name] = sd
                self.tables["sample_data"][sd] = {"filename": f"samples/{name}/{sd}.jpg", "timestamp": ts + i,
                                                  "calibrated_sensor_token": f"cs-{name}", "ego_pose_token": f"p-{sd}"}
                intr = [] if name == "LIDAR_TOP" else [[1000.0, 0, 800], [0, 1000.0, 450], [0, 0, 1]]
                self.tables["calibrated_sensor"][f"cs-{name}"] = {"translation": [1.0, 0, 1.5],
                                                                  "rotation": [1.0, 0, 0, 0], "camera_intrinsic": intr}
                self.tables["ego_pose"][f"p-{sd}"] = {"translation": [ts, 2.0, 0], "rotation": [1.0, 0, 0, 0]}
            self.tables["sample"][tok] = {"token": tok, "timestamp": ts, "data": data, "next": nxt}

    def get(self, table, token):
        return self.tables[table][token]


def test_nuscenes_info_builder_with_a_fake_devkit(tmp_path, monkeypatch):
    from vg3s.data.nuscenes import build_nuscenes_infos

    (tmp_path / "v1.0-trainval").mkdir()
    pkg, sub, utils, splits = (types.ModuleType(n) for n in ("nuscenes", "nuscenes.nuscenes", "nuscenes.utils",
                                                               "nuscenes.utils.splits"))
    sub.NuScenes = _FakeNuScenes
    splits.train, splits.val = ["scene-0001"], ["scene-0999"]
    utils.splits = splits
    for name, mod in (("nuscenes", pkg), ("nuscenes.nuscenes", sub), ("nuscenes.utils", utils),
                      ("nuscenes.utils.splits", splits)):
        monkeypatch.setitem(sys.modules, name, mod)
    paths = build_nuscenes_infos(tmp_path)
    infos, meta = validate_infos(load_pickle(paths["train"]), paths["train"])
    assert meta == [("sc1", 0), ("sc1", 1)]
    frame = infos["sc1"][1]
    assert frame["token"] == "s1" and frame["data"]["CAM_FRONT"]["filename"] == "samples/CAM_FRONT/s1-CAM_FRONT.jpg"
    assert frame["data"]["CAM_BACK"]["pose"]["translation"] == [600, 2.0, 0]
    assert "camera_intrinsic" not in frame["data"]["LIDAR_TOP"]["calib"]
    _, meta_val = validate_infos(load_pickle(paths["val"]), paths["val"])
    assert meta_val == [("sc2", 0)]


def test_nuscenes_info_builder_without_devkit(tmp_path, monkeypatch):
    from vg3s.data.nuscenes import build_nuscenes_infos

    (tmp_path / "v1.0-mini").mkdir()
    monkeypatch.setitem(sys.modules, "nuscenes", None)
    monkeypatch.setitem(sys.modules, "nuscenes.nuscenes", None)
    with pytest.raises(DataError, match=r"pip install 'vg3s\[nuscenes\]'"):
        build_nuscenes_infos(tmp_path, "v1.0-mini")
    with pytest.raises(DataError, match="not found"):
        build_nuscenes_infos(tmp_path / "missing")


def test_bev_labels_take_the_highest_labelled_voxel():
    import numpy as np

    from vg3s.data.cli import bev_labels

    occ = np.full((2, 3, 4), 17, dtype=np.uint8)
    occ[0, 0, 0], occ[0, 0, 2] = 11, 4  # road under a car
    occ[1, 2, 1] = 0  # a noise voxel is still the top one
    np.testing.assert_array_equal(bev_labels(occ, 17), [[4, 17, 17], [17, 17, 0]])
