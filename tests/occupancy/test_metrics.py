"""OccupancyMetrics against hand-computed grids; streaming, merging and all-reduce."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from vg3s.data.kitti360 import KITTI360_LABELS
from vg3s.data.nuscenes import SURROUNDOCC_LABELS
from vg3s.data.occ3d import OCC3D_LABELS
from vg3s.engine.evaluate import format_table, metrics_summary
from vg3s.interfaces import ContractError
from vg3s.occupancy.metrics import OccupancyMetrics, predict_labels

CLASS_NAMES = SURROUNDOCC_LABELS.scored_names

# one sample, 8 voxels: gt / pred
GT = torch.tensor([4, 4, 4, 17, 17, 0, 11, 1]).view(1, 2, 2, 2)
PRED = torch.tensor([4, 4, 17, 4, 0, 4, 11, 11]).view(1, 2, 2, 2)


def test_hand_computed_small_grid():
    m = OccupancyMetrics(SURROUNDOCC_LABELS)
    m.update(PRED, GT)
    r = m.compute()
    # noise voxel (index 5) dropped. car (4): seen 3, positive 3 (idx 0, 1, 3), correct 2 -> 2 / 4
    # driveable_surface (11): seen 1, positive 2, correct 1 -> 1 / 2; barrier (1): seen 1, positive 0 -> 0
    # unseen classes score 1 (reference). geometry: occupied gt {0,1,2,6,7}, pred != 17 {0,1,3,4,6,7}
    # -> correct 4, union 5 + 6 - 4 = 7
    per = r["per_class_iou"]
    assert list(per) == list(CLASS_NAMES)
    assert per["car"] == pytest.approx(50.0)
    assert per["driveable_surface"] == pytest.approx(50.0)
    assert per["barrier"] == pytest.approx(0.0)
    assert per["bus"] == pytest.approx(100.0)
    assert r["ssc_miou"] == pytest.approx(100.0 * (0.5 + 0.5 + 0.0 + 13) / 16)
    assert r["sc_iou"] == pytest.approx(100.0 * 4 / 7)


def _confusion(pred: np.ndarray, gt: np.ndarray, n: int) -> np.ndarray:
    """``[n, n]`` gt x pred counts over the voxels with ``gt < n`` (both official metrics' ``hist_info``)."""
    k = gt < n
    return np.bincount(n * gt[k].astype(int) + pred[k].astype(int), minlength=n * n).reshape(n, n)


def _occ3d_official_miou(pred: np.ndarray, gt: np.ndarray) -> tuple[float, np.ndarray]:
    """SparseOcc ``loaders/old_metrics.py`` ``Metric_mIoU`` (per_class_iu :104-108, count_miou :143-153):
    NaN for a class absent from the gt, NaN-mean over labels 0..16."""
    hist = _confusion(pred, gt, 18)
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.diag(hist) / (hist.sum(1) + hist.sum(0) - np.diag(hist))
    iou[hist.sum(1) == 0] = np.nan
    return 100.0 * float(np.nanmean(iou[:17])), iou


def _sscbench_official_miou(pred: np.ndarray, gt: np.ndarray) -> float:
    """SSCBench ``method/MonoScene/monoscene/loss/sscMetrics.py`` (get_score_semantic_and_completion :166-204,
    get_stats :102, :108): 255 voxels count as empty in both, ``tp / (tp + fp + fn + 1e-5)``, mean over 1..18."""
    pred, gt = pred.copy(), gt.copy()
    pred[gt == 255] = 0
    gt[gt == 255] = 0
    tp = np.array([np.sum((gt == j) & (pred == j)) for j in range(19)])
    fp = np.array([np.sum((gt != j) & (pred == j)) for j in range(19)])
    fn = np.array([np.sum((gt == j) & (pred != j)) for j in range(19)])
    return 100.0 * float(np.mean((tp / (tp + fp + fn + 1e-5))[1:]))


def test_occ3d_drops_absent_classes_as_its_benchmark():
    # labels 0..17 (17 free), 255 outside the camera mask; the gt lacks classes 2 and 5..16; class 3 is predicted
    # but never in the gt (still absent: NaN), class 4 is in the gt but never predicted (0)
    gt = np.array([0, 0, 1, 1, 4, 17, 17, 255, 255, 1, 17, 0])
    pred = np.array([0, 1, 1, 1, 17, 17, 3, 2, 4, 1, 17, 0])
    want, official = _occ3d_official_miou(pred, gt)
    m = OccupancyMetrics(OCC3D_LABELS)
    m.update(torch.from_numpy(pred).view(1, 3, 2, 2), torch.from_numpy(gt).view(1, 3, 2, 2))
    r = m.compute()
    # by hand: others 2 / 3 (tp 2, gt 3, pred 2), barrier 3 / 4 (tp 3, gt 3, pred 4), car 0 / 1 -> mean over 3
    assert r["ssc_miou"] == pytest.approx(want) == pytest.approx(100.0 * (2 / 3 + 3 / 4 + 0.0) / 3)
    assert r["absent_classes"] == [OCC3D_LABELS.class_names[c] for c in (2, 3, *range(5, 17))]
    assert math.isnan(r["per_class_iou"]["bus"]) and r["per_class_iou"]["car"] == 0.0
    np.testing.assert_allclose([r["per_class_iou"][n] for n in OCC3D_LABELS.scored_names], 100.0 * official[:17])
    # the table shows an absent class as "–", a class present but missed as 0
    table = format_table({"model": metrics_summary(m)}, OCC3D_LABELS)
    row = table.splitlines()[-1].split("|")
    assert row[1 + 3 + OCC3D_LABELS.column_names.index("bus")].strip() == "–"
    assert row[1 + 3 + OCC3D_LABELS.column_names.index("car")].strip() == "0.00"


def test_sscbench_scores_absent_classes_zero_as_its_benchmark():
    # SSCBench file ids (0 empty, 1..18, 255 invalid) -> vg3s ids (empty last) through the label spec
    rng = np.random.default_rng(1)
    gt = rng.choice([0, 1, 7, 7, 11, 13, 255], size=600)
    pred = rng.choice([0, 1, 2, 7, 11, 13, 13], size=600)
    want = _sscbench_official_miou(pred, gt)
    lut = torch.from_numpy(KITTI360_LABELS.file_lut().astype(np.int64))
    m = OccupancyMetrics(KITTI360_LABELS)
    m.update(lut[torch.from_numpy(pred)].view(1, 10, 6, 10), lut[torch.from_numpy(gt)].view(1, 10, 6, 10))
    r = m.compute()
    assert r["ssc_miou"] == pytest.approx(want, abs=1e-4)  # up to the official 1e-5 in the denominator
    assert len(r["absent_classes"]) == 18 - 4 and r["per_class_iou"]["bicycle"] == 0.0  # predicted, absent
    # the absent classes count as 0: the mean is over all 18 classes, not the 4 present ones
    present = [r["per_class_iou"][n] for n in ("car", "road", "building", "vegetation")]
    assert r["ssc_miou"] == pytest.approx(sum(present) / 18)


def test_nuscenes_keeps_gaussianformers_convention_and_table_dashes():
    m = OccupancyMetrics(SURROUNDOCC_LABELS)
    m.update(PRED, GT)
    s = metrics_summary(m)
    assert s["per_class_iou"]["bus"] == 1.0 and "bus" in s["absent_classes"] and "car" not in s["absent_classes"]
    table = format_table({"model": s}, SURROUNDOCC_LABELS).splitlines()
    cells = [c.strip() for c in table[-1].split("|")[1:-1]]  # method, SC IoU, mIoU, then the scored classes
    names = SURROUNDOCC_LABELS.scored_names
    assert cells[3 + names.index("bus")] == "–" and cells[3 + names.index("car")] == "50.00"


def test_streaming_equals_one_shot_and_state_round_trips():
    g = torch.Generator().manual_seed(0)
    gts = [torch.randint(0, 18, (2, 4, 4, 3), generator=g) for _ in range(3)]
    preds = [torch.randint(0, 18, (2, 4, 4, 3), generator=g) for _ in range(3)]
    streamed = OccupancyMetrics(SURROUNDOCC_LABELS)
    for p, t in zip(preds, gts):
        streamed.update(p, t)
    once = OccupancyMetrics(SURROUNDOCC_LABELS)
    once.update(torch.cat(preds), torch.cat(gts))
    assert torch.equal(streamed.state(), once.state())
    a, b = OccupancyMetrics(SURROUNDOCC_LABELS), OccupancyMetrics(SURROUNDOCC_LABELS)
    a.update(preds[0], gts[0])
    b.update(torch.cat(preds[1:]), torch.cat(gts[1:]))
    a.merge(b)
    assert a.compute() == once.compute()
    restored = OccupancyMetrics(SURROUNDOCC_LABELS)
    restored.load_state(once.state())
    assert restored.compute() == once.compute()
    restored.reset()
    assert int(restored.state().sum()) == 0 and math.isnan(restored.compute()["sc_iou"])


def test_predict_labels_and_bad_input():
    probs = torch.zeros(1, 1, 1, 2, 18)
    probs[0, 0, 0, 0, 3] = 1.0
    probs[0, 0, 0, 1, 17] = 1.0
    assert predict_labels(probs).tolist() == [[[[3, 17]]]]
    m = OccupancyMetrics(SURROUNDOCC_LABELS)
    with pytest.raises(ContractError, match="same shape"):
        m.update(PRED, GT[..., :1])
    with pytest.raises(ContractError, match="integer labels"):
        m.update(PRED.float(), GT)
    with pytest.raises(ContractError, match="must lie"):
        m.update(PRED + 1, GT)
    with pytest.raises(ContractError, match="expected"):
        m.load_state(torch.zeros(2, 2))


def _reduce_worker(rank: int, world: int, init_file: str, queue) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        m = OccupancyMetrics(SURROUNDOCC_LABELS)
        m.update(PRED if rank == 0 else GT, GT)
        m.all_reduce()
        # by value: a tensor would travel as a shared-memory handle, which fails when this process exits before
        # the parent has opened it
        queue.put((rank, m.state().numpy().copy()))
    finally:
        dist.destroy_process_group()


def test_all_reduce_sums_over_processes(tmp_path):
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_reduce_worker, args=(r, 2, str(tmp_path / "init"), queue)) for r in range(2)]
    for p in procs:
        p.start()
    states = dict(queue.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    expected = OccupancyMetrics(SURROUNDOCC_LABELS)
    expected.update(PRED, GT)
    expected.update(GT, GT)
    assert all(torch.equal(torch.from_numpy(states[r]), expected.state()) for r in (0, 1))
    OccupancyMetrics(SURROUNDOCC_LABELS).all_reduce()  # no process group: a no-op
