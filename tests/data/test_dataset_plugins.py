"""Datasets as plugins: discovery, the conformance kit over every dataset plugin, label specs, masks, RayIoU in
evaluation, the BEVDet info builder, the report's per-dataset tables, and no nuScenes class constant elsewhere."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from vg3s.__main__ import plugins_table
from vg3s.data.configs import to_data_config
from vg3s.data.dataset import collate_batch
from vg3s.data.datasets import Kitti360DataConfig, Occ3DDataConfig
from vg3s.data.kitti360 import KITTI360_LABELS, Kitti360Dataset, read_sscbench_voxels, split_sequences
from vg3s.data.labels import IGNORE_INDEX, LabelSpec
from vg3s.data.nuscenes import SURROUNDOCC_LABELS, bevdet_record
from vg3s.data.occ3d import OCC3D_LABELS, occ3d_frames
from vg3s.engine.evaluate import evaluate_predictor, format_table, most_frequent_label_map
from vg3s.errors import ContractError, DataError
from vg3s.interfaces import MultiViewBatch, VoxelGrid
from vg3s.occupancy.metrics import OccupancyMetrics
from vg3s.occupancy.rayiou import RayIoU
from vg3s.registry import list_plugins, load_config_class
from vg3s.testing import check_dataset

BUILTIN = {"synthetic", "nuscenes", "occ3d_nuscenes", "kitti360_sscbench"}
SRC = Path(__file__).resolve().parents[2] / "src" / "vg3s"


def test_the_dataset_plugins_are_listed_and_compose_as_data():
    names = {p.name for p in list_plugins("dataset")}
    assert names >= BUILTIN and "example_coarse" in names
    rows = [line.split() for line in plugins_table().splitlines() if line.startswith("dataset ")]
    assert {r[1] for r in rows} >= BUILTIN and all(r[-1] == "ok" for r in rows)
    from vg3s.registry.compose import compose

    cfg = compose(["+vfm=vggt", "+adapter=hgfa", "data=occ3d_nuscenes"])
    assert cfg.data.name == "occ3d_nuscenes" and list(cfg.data.grid.pc_range) == [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4]
    assert cfg.data.image_size == [112, 224]  # the demo preset; the grid is the label files' own
    from vg3s.errors import PluginError

    with pytest.raises(PluginError, match="no dataset plugin named 'occ3d'.*occ3d_nuscenes"):
        compose(["+vfm=vggt", "+adapter=hgfa", "data=occ3d"])


@pytest.mark.parametrize("name", sorted(p.name for p in list_plugins("dataset")))
def test_every_dataset_plugin_passes_the_conformance_kit(name, tmp_path):
    cls = load_config_class("dataset", name)
    batch = check_dataset(cls.conformance_config(tmp_path))
    spec = cls().label_spec()
    assert isinstance(batch, MultiViewBatch) and batch.images.shape[2] == len(spec.camera_names)


def test_check_dataset_names_a_broken_plugin(tmp_path):
    cfg = Occ3DDataConfig.conformance_config(tmp_path)
    with pytest.raises(AssertionError, match="give the conformance config a data.image_size"):
        check_dataset(dataclasses.replace(cfg, image_size=None))

    class WrongLabels(Occ3DDataConfig):
        def label_spec(self) -> LabelSpec:
            return KITTI360_LABELS

    with pytest.raises(AssertionError, match="dataset.labels must be the config's label spec"):
        check_dataset(WrongLabels(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}))


def test_label_specs_of_the_builtin_datasets():
    # nuScenes-SurroundOcc: noise 0 ignored, classes 1..16 scored, empty 17
    assert SURROUNDOCC_LABELS.num_labels == 18 and SURROUNDOCC_LABELS.empty_label == 17
    assert SURROUNDOCC_LABELS.scored_labels == tuple(range(1, 17)) and SURROUNDOCC_LABELS.num_logits == 17
    # Occ3D: 0 others .. 16 vegetation scored, 17 free
    assert OCC3D_LABELS.scored_labels == tuple(range(17)) and OCC3D_LABELS.class_names[-1] == "free"
    assert "rayiou" in OCC3D_LABELS.extra_metrics
    # SSCBench-KITTI-360: file ids 1..18 -> 0..17, 0 (empty) -> 18, 255 ignored
    assert KITTI360_LABELS.num_labels == 19 and KITTI360_LABELS.class_names[0] == "car"
    lut = KITTI360_LABELS.file_lut()
    assert lut[0] == 18 and lut[1] == 0 and lut[18] == 17 and lut[255] == IGNORE_INDEX
    ids = np.array([0, 1, 7, 18, 255])
    np.testing.assert_array_equal(KITTI360_LABELS.to_file_ids(lut[ids]), ids)
    assert len(KITTI360_LABELS.camera_names) == 1 and KITTI360_LABELS.ce_weights[-1] < KITTI360_LABELS.ce_weights[0]


def test_an_inconsistent_label_spec_lists_every_problem():
    with pytest.raises(ContractError) as e:
        LabelSpec("bad", ("a", "a", "empty"), ((0, 0, 0),), ignore_label=2, miou_labels=(5,), ce_weights=(1.0,))
    msg = str(e.value)
    for part in ("repeat a name", "colors", "never the empty label", "miou_labels", "ce_weights"):
        assert part in msg


def _batch(gt: torch.Tensor, mask: torch.Tensor | None, origins=None) -> MultiViewBatch:
    meta = [{"token": "t", **({"ray_origins": origins} if origins is not None else {})}]
    return MultiViewBatch(images=torch.zeros(1, 1, 1, 3, 4, 4), lidar2img=torch.eye(4).expand(1, 1, 1, 4, 4),
                          occupancy=gt[None], mask=None if mask is None else mask[None], meta=meta)


def test_the_camera_mask_restricts_the_metric():
    g = torch.Generator().manual_seed(0)
    gt = torch.randint(0, 18, (6, 5, 4), generator=g)
    pred = torch.randint(0, 18, (6, 5, 4), generator=g)
    mask = torch.rand(6, 5, 4, generator=g) > 0.5
    masked = evaluate_predictor(lambda b: pred[None], [_batch(gt, mask)], torch.device("cpu"), OCC3D_LABELS)
    ref = OccupancyMetrics(OCC3D_LABELS)
    ref.update(pred[mask][None], gt[mask][None])  # only the camera-visible voxels, by hand
    want = ref.compute()
    assert masked["ssc_miou"] == pytest.approx(want["ssc_miou"] / 100) and masked["sc_iou"] == pytest.approx(
        want["sc_iou"] / 100)
    unmasked = evaluate_predictor(lambda b: pred[None], [_batch(gt, None)], torch.device("cpu"), OCC3D_LABELS)
    assert unmasked["ssc_miou"] != pytest.approx(masked["ssc_miou"])
    # the loss sees the same voxels: outside the mask the label is 255
    scored = _batch(gt, mask).scored_occupancy()[0]
    assert torch.equal(scored[~mask], torch.full_like(scored[~mask], IGNORE_INDEX))
    assert torch.equal(scored[mask], gt[mask])


def test_rayiou_is_evaluated_on_the_unmasked_grid_for_samples_with_origins():
    grid = VoxelGrid((-4.0, -4.0, -1.0, 4.0, 4.0, 1.0), 0.5)
    gt = torch.full(grid.shape, 17)
    gt[12:, :, :2] = 4  # a wall of cars ahead
    pred = gt.clone()
    pred[12:, :8] = 17  # half of it missing
    origins = np.zeros((1, 3))
    mask = torch.zeros(grid.shape, dtype=torch.bool)  # nothing visible: mIoU counts no voxel, RayIoU all rays
    out = evaluate_predictor(lambda b: pred[None], [_batch(gt, mask, origins)], torch.device("cpu"), OCC3D_LABELS, grid)
    ref = RayIoU(OCC3D_LABELS.class_names, 17, grid.pc_range, grid.voxel_size)
    ref.update(pred[None], gt[None], [torch.zeros(1, 3)])
    assert out["rayiou"] == pytest.approx(ref.compute()["rayiou"] / 100) and 0 < out["rayiou"] < 1
    assert {"rayiou@1", "rayiou@2", "rayiou@4"} <= set(out)
    table = format_table({"model": out}, OCC3D_LABELS)
    assert table.splitlines()[0].startswith("| Method | SC IoU | SSC mIoU | RayIoU | others | barrier |")
    no_origins = evaluate_predictor(lambda b: pred[None], [_batch(gt, mask)], torch.device("cpu"), OCC3D_LABELS, grid)
    assert "rayiou" not in no_origins


def test_the_per_voxel_prior_skips_ignored_voxels():
    grids = torch.tensor([[[[255, 3]]], [[[255, 3]]], [[[0, 255]]]])  # [3, 1, 1, 2]
    prior = most_frequent_label_map(grids, (1, 1, 2), OCC3D_LABELS)
    assert prior.tolist() == [[[0, 3]]]  # an ignored voxel never wins; voxel 0 was labelled 0 once
    prior = most_frequent_label_map(torch.tensor([[[[0, 0]]]]), (1, 1, 2), SURROUNDOCC_LABELS)
    assert prior.tolist() == [[[17, 17]]]  # SurroundOcc's noise never wins either


def test_occ3d_dataset_items_carry_the_camera_mask_and_ray_origins(tmp_path):
    cfg = Occ3DDataConfig.conformance_config(tmp_path)
    from vg3s.data.builder import build_datasets

    train, val = build_datasets(cfg, (24, 40))
    item = val[0]
    labels = val.frames[0].load_labels()
    assert torch.equal(item["mask"], torch.from_numpy(labels.mask_camera))
    assert item["meta"]["ray_origins"].shape[1] == 3 and "ray_origins" not in train[0]["meta"]
    no_mask, _ = build_datasets(dataclasses.replace(cfg, train_camera_mask=False), (24, 40))
    assert "mask" not in no_mask[0] and "mask" in train[0]
    # the current frame's projection is the info file's ego2img (grid frame = ego frame), resized
    s = 24 / val.native_size[0]
    np.testing.assert_allclose(item["lidar2img"][0, :, 0, :3].numpy(), s * val.frames[0].ego2img[:, 0, :3], rtol=1e-5)
    with pytest.raises(DataError, match="Occ3D-nuScenes labels are"):
        build_datasets(dataclasses.replace(cfg, grid=dataclasses.replace(cfg.grid, voxel_size=0.8)), (24, 40))


def test_occ3d_temporal_frames_project_through_both_ego_poses(tmp_path):
    cfg = dataclasses.replace(Occ3DDataConfig.conformance_config(tmp_path), num_frames=2)
    from vg3s.data.builder import build_datasets

    train, _ = build_datasets(cfg, (24, 40))
    item, prev = train[1], train.frames[0]
    assert item["images"].shape[0] == 2
    cur = train.frames[1]
    p = np.array([3.0, 1.0, 0.5, 1.0])  # a point in the current ego frame, seen by the earlier front camera
    k4 = np.eye(4)
    k4[:3, :3] = prev.intrinsics[0]
    want = k4 @ np.linalg.inv(prev.cam2global[0]) @ cur.ego2global @ p  # the camera's own ego pose inside
    s = 24 / train.native_size[0]
    got = item["lidar2img"][0, 0].double().numpy() @ p
    np.testing.assert_allclose(got[:2] / got[2], s * want[:2] / want[2], rtol=1e-4)


def test_kitti360_dataset_is_one_camera_in_vg3s_label_ids(tmp_path):
    cfg = Kitti360DataConfig.conformance_config(tmp_path)
    from vg3s.data.builder import build_datasets

    train, val = build_datasets(cfg, (24, 88))
    item = train[0]
    assert item["images"].shape == (1, 1, 3, 24, 88) and item["lidar2img"].shape == (1, 1, 4, 4)
    f = train.frames[0]
    raw = read_sscbench_voxels(f.label_file, f.invalid_file)  # SSCBench ids: 0 empty, 1..18, 255
    got = item["occupancy"].numpy()
    np.testing.assert_array_equal(got[raw == 0], 18)
    np.testing.assert_array_equal(got[raw == 255], 255)
    sem = (raw > 0) & (raw < 255)
    np.testing.assert_array_equal(got[sem], raw[sem] - 1)
    assert split_sequences(cfg.root, "val") and len(val) >= 1
    with pytest.raises(DataError, match="data.train_split"):
        build_datasets(dataclasses.replace(cfg, train_split="nope"), (24, 88))
    two = Kitti360Dataset(cfg.root, split_sequences(cfg.root, "train"), train.grid, (24, 88), num_frames=2)
    assert two[1]["images"].shape[0] == 2


def test_bevdet_records_reproduce_the_gaussianformer_projection(tiny_root):
    """``data infos --format occ3d`` writes BEVDet entries; their projection equals the GaussianFormer record's."""
    from vg3s.data.files import load_pickle
    from vg3s.data.geometry import CAMERA_NAMES, lidar2img_from_info
    from vg3s.data.infos import INFO_NAMES, validate_infos

    infos, meta = validate_infos(load_pickle(tiny_root / INFO_NAMES["train"]), "x")
    scene, idx = meta[0]
    frame = infos[scene][idx]
    entry = bevdet_record(frame, "scene-0001")
    assert entry["occ_path"] == f"gts/scene-0001/{frame['token']}"
    (got,) = occ3d_frames([entry], tiny_root)
    want = np.stack([lidar2img_from_info(frame["data"][c], frame["data"]["LIDAR_TOP"]) for c in CAMERA_NAMES])
    np.testing.assert_allclose(got.lidar2img, want, rtol=1e-9, atol=1e-9)


def test_report_groups_a_dataset_sweep_by_dataset(tmp_path):
    from vg3s.report.collect import collect
    from vg3s.report.tables import write_report

    for num, (dataset, spec) in enumerate((("nuscenes", SURROUNDOCC_LABELS), ("occ3d_nuscenes", OCC3D_LABELS))):
        job = tmp_path / str(num)
        (job / ".hydra").mkdir(parents=True)
        metrics = {"status": "ok", "dataset": dataset, "sc_iou": 0.3, "ssc_miou": 0.1 + num / 10,
                   "per_class_iou": {c: 0.2 for c in spec.scored_names}, "report": {"table": "table1", "row": "dvgt"}}
        if dataset == "occ3d_nuscenes":
            metrics["rayiou"] = 0.25
        (job / "metrics.json").write_text(json.dumps(metrics))
    paths = write_report(tmp_path, collect(tmp_path))
    md = paths["md"].read_text()
    nus, occ = md.split("# Table 1")[1:]
    assert "data=nuscenes" in nus and "34.41" in nus and "RayIoU" not in nus  # the paper's numbers, nuScenes only
    assert "data=occ3d_nuscenes" in occ and "RayIoU" in occ and "25.00" in occ and "others" in occ
    assert "34.41" not in occ
    assert paths["png:occ3d_nuscenes"].is_file() and paths["png"].is_file()
    csv_rows = paths["csv"].read_text().splitlines()
    assert csv_rows[0].startswith("dataset,") and {r.split(",")[0] for r in csv_rows[1:]} == {"nuscenes",
                                                                                              "occ3d_nuscenes"}


def test_no_nuscenes_class_constant_outside_the_nuscenes_datasets():
    """The nuScenes class names live in the nuScenes-family dataset modules (and the synthetic world that is drawn
    in them); everything else reads a LabelSpec."""
    allowed = {"data/formats/nuscenes/labels.py", "data/formats/occ3d/labels.py", "data/render.py", "data/world.py"}
    pattern = re.compile(r"driveable_surface|construction_vehicle|\b(NUM_SEMANTIC_CLASSES|CLASS_NAMES|EMPTY_LABEL|"
                         r"NOISE_LABEL|MANUAL_CLASS_WEIGHTS)\b")
    offenders = []
    for path in SRC.rglob("*.py"):
        rel = path.relative_to(SRC).as_posix()
        if rel in allowed:
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if pattern.search(line):
                offenders.append(f"{rel}:{n}: {line.strip()}")
    assert offenders == []


def test_collate_keeps_masks_only_when_every_item_has_one(tmp_path):
    cfg = Occ3DDataConfig.conformance_config(tmp_path)
    from vg3s.data.builder import build_datasets

    train, val = build_datasets(cfg, (24, 40))
    both = collate_batch([train[0], val[0]])
    assert both.mask is not None and both.mask.shape == (2, 200, 200, 16)
    item = dict(train[0])
    del item["mask"]
    assert collate_batch([item, val[0]]).mask is None
    assert to_data_config({"name": "occ3d_nuscenes"}).label_spec() is OCC3D_LABELS


def test_a_dataset_choice_wins_over_the_paper_preset_and_sweeps_over_datasets_are_checked():
    from vg3s.errors import ConfigError
    from vg3s.registry.compose import check_command_line, compose

    assert compose(["+vfm=vggt", "+adapter=hgfa", "preset=paper"]).data.name == "nuscenes"
    paper_occ3d = compose(["+vfm=vggt", "+adapter=hgfa", "preset=paper", "data=occ3d_nuscenes"]).data
    assert paper_occ3d.name == "occ3d_nuscenes" and paper_occ3d.image_size is None
    check_command_line(["--multirun", "+vfm=vggt", "+adapter=hgfa", "data=nuscenes,occ3d_nuscenes"])
    with pytest.raises(ConfigError, match="data.camera_mask: no such setting.*train_camera_mask"):
        check_command_line(["+vfm=vggt", "+adapter=hgfa", "data=occ3d_nuscenes", "data.camera_mask=false"])


def test_demo_scale_sweeps_on_synthetic_data_keep_the_papers_numbers(tmp_path):
    """The synthetic data has the paper's label set, so its tables stand beside the paper's nuScenes numbers."""
    from vg3s.report.collect import collect
    from vg3s.report.tables import write_report

    job = tmp_path / "0"
    (job / ".hydra").mkdir(parents=True)
    (job / "metrics.json").write_text(json.dumps({
        "status": "ok", "dataset": "synthetic", "sc_iou": 0.3, "ssc_miou": 0.1,
        "per_class_iou": {c: 0.2 for c in SURROUNDOCC_LABELS.scored_names},
        "report": {"table": "table1", "row": "dvgt"}}))
    md = write_report(tmp_path, collect(tmp_path))["md"].read_text()
    assert "34.41" in md and "21.52" in md
