"""Evaluation: SC IoU / SSC mIoU (and a dataset's further metrics) of the model and of two trivial predictors.

Metrics are the reference ``MeanIoU`` (``vg3s.occupancy.metrics.OccupancyMetrics``) over the dataset's
:class:`~vg3s.data.labels.LabelSpec`: sums over the whole split, reduced across ranks, ignored voxels (noise,
voxels outside a sample's evaluation mask) left out, stored as fractions in [0, 1]. A dataset whose spec lists
``"rayiou"`` (Occ3D-nuScenes) also gets RayIoU (:class:`vg3s.occupancy.rayiou.RayIoU`) for the samples whose
``meta`` carries ``ray_origins``.

Trivial predictors (evidence that training learned something beyond the label statistics):

* ``all_empty`` predicts the empty label everywhere;
* ``most_frequent`` predicts, per voxel, the label seen most often at that voxel over the training split
  (ignored voxels never count; ties go to empty). It is a fixed prior map, the best input-independent guess.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from contextlib import nullcontext
from typing import Any

import torch
from torch import Tensor

from vg3s.data.labels import LabelSpec
from vg3s.engine.distributed import all_reduce_sum
from vg3s.interfaces import MultiViewBatch, VoxelGrid
from vg3s.occupancy.metrics import OccupancyMetrics
from vg3s.occupancy.rayiou import RayIoU
from vg3s.report.render import markdown_table

__all__ = ["evaluate_model", "evaluate_predictor", "evaluate_labels", "label_batches", "most_frequent_label_map",
           "metrics_summary", "format_table"]


def autocast_for(device: torch.device, precision: str):
    """bf16 autocast for ``precision == "bfloat16"`` (``train.precision``), else a no-op context."""
    if precision == "bfloat16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return nullcontext()


def metrics_summary(metrics: OccupancyMetrics, ray: RayIoU | None = None) -> dict[str, Any]:
    """``{"sc_iou", "ssc_miou", "per_class_iou": {class: iou}, "absent_classes": [class]}`` (plus ``"rayiou"``,
    ``"rayiou@<t>"`` with ``ray``) as fractions in [0, 1]; ``absent_classes`` are those the ground truth lacks.

    ``OccupancyMetrics.compute()`` gives percent (as the paper's tables); ``metrics.json`` stores fractions.
    """
    res = metrics.compute()
    out: dict[str, Any] = {"sc_iou": res["sc_iou"] / 100.0, "ssc_miou": res["ssc_miou"] / 100.0,
                           "per_class_iou": {k: float(v) / 100.0 for k, v in res["per_class_iou"].items()},
                           "absent_classes": list(res["absent_classes"])}
    if ray is not None:
        out.update({k: float(v) / 100.0 for k, v in ray.compute().items() if k.startswith("rayiou")})
    return out


def evaluate_predictor(predict: Callable[[MultiViewBatch], Tensor], batches: Iterable[MultiViewBatch],
                       device: torch.device, labels: LabelSpec, grid: VoxelGrid | None = None) -> dict[str, Any]:
    """Stream ``predict(batch) -> [B, X, Y, Z]`` labels over ``batches`` into the metrics; reduced over ranks.

    mIoU / SC IoU are scored inside each batch's ``mask``; RayIoU (when ``labels`` lists it and ``grid`` is given)
    on the whole grid of the samples with ``meta["ray_origins"]``.
    """
    metrics = OccupancyMetrics(labels)
    ray = None
    if "rayiou" in labels.extra_metrics and grid is not None:
        ray = RayIoU(labels.class_names, labels.empty_label, grid.pc_range, grid.voxel_size)
    used_ray = False
    for batch in batches:
        batch = batch.to(device, non_blocking=True)
        pred = predict(batch)
        metrics.update(pred, batch.scored_occupancy())
        origins = [m.get("ray_origins") for m in batch.meta]
        if ray is not None and origins and all(o is not None for o in origins):
            ray.update(pred, batch.occupancy, [torch.as_tensor(o) for o in origins])
            used_ray = True
    metrics.all_reduce()
    if ray is not None:
        ray.all_reduce()
    return metrics_summary(metrics, ray if used_ray else None)


@torch.no_grad()
def evaluate_model(model: torch.nn.Module, batches: Iterable[MultiViewBatch], device: torch.device,
                   precision: str = "float32", seed: int = 0) -> dict[str, Any]:
    """Model metrics on ``batches`` in eval mode, over the model's labels (``model.labels``).

    The lifter samples its anchors from the predicted depth distribution also at test time (reference
    ``deterministic=False``), so the RNG is re-seeded with ``seed`` for every evaluation: the same weights
    give the same numbers whether evaluated during training or by ``task=eval``. The caller's RNG state
    is restored afterwards, so evaluating never changes the training trajectory. Batches that carry their
    ``tokens`` (computed by the loader's workers) skip the model's VFM.
    """
    was_training = model.training
    model.eval()
    devices = [device] if device.type == "cuda" else []
    try:
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(seed)
            def predict(batch: MultiViewBatch) -> Tensor:
                with autocast_for(device, precision):
                    return model(batch.images, batch.lidar2img, batch.tokens).prediction()

            return evaluate_predictor(predict, batches, device, model.labels, model.grid)
    finally:
        model.train(was_training)


def label_batches(ds, dist) -> Iterator[Tensor]:
    """This rank's share of the ground-truth grids ``[1, X, Y, Z]`` of ``ds`` (evaluation mask applied: 255 outside
    it), read without the images when the dataset can (``ds.label_grid(i)``: a ``.npy`` / ``.npz`` read per
    sample, so a pass over the 28k nuScenes training samples takes minutes, not hours); other datasets fall back
    to their items."""
    direct = getattr(ds, "label_grid", None)
    for i in range(dist.rank, len(ds), dist.world_size):
        if direct is not None:
            yield direct(i).long()[None]
        else:
            item = ds[i]
            occ = torch.as_tensor(item["occupancy"]).long()
            mask = item.get("mask")
            yield (occ if mask is None else occ.masked_fill(~torch.as_tensor(mask, dtype=torch.bool), 255))[None]


def most_frequent_label_map(labels: Iterable[Tensor], shape: tuple[int, int, int], spec: LabelSpec) -> Tensor:
    """``[X, Y, Z]`` label seen most often per voxel over ``labels`` (``[B, X, Y, Z]`` grids, summed over ranks).

    Ignored voxels never count and the ignored label never wins; ties (and voxels never labelled) go to empty.
    """
    n = spec.num_labels
    counts = torch.zeros(*shape, n + 1, dtype=torch.float64)  # the last column collects ignored voxels
    for occ in labels:
        occ = occ.cpu().long()
        occ = occ.masked_fill((occ < 0) | (occ >= n) | (occ == spec.ignore_label), n)
        counts += torch.nn.functional.one_hot(occ, n + 1).sum(0).double()
    all_reduce_sum(counts)
    counts = counts[..., :n]
    if spec.ignore_label < n:
        counts[..., spec.ignore_label] = -1.0
    counts[..., spec.empty_label] += 0.5
    return counts.argmax(-1)


def evaluate_labels(predict: Callable[[Tensor], Tensor], labels: Iterable[Tensor], spec: LabelSpec) -> dict[str, Any]:
    """Metrics of ``predict(gt [B, X, Y, Z]) -> labels`` (an input-independent predictor) over ``labels``."""
    metrics = OccupancyMetrics(spec)
    for gt in labels:
        metrics.update(predict(gt), gt)
    metrics.all_reduce()
    return metrics_summary(metrics)


def _pct(x: float | None) -> str:
    return "  -  " if x is None else f"{100.0 * x:5.2f}"


def _class_cell(m: dict[str, Any], name: str) -> str:
    """A per-class cell: "–" for a class the ground truth lacks (its IoU is the benchmark's convention, not a
    measurement)."""
    return "–" if name in m.get("absent_classes", ()) else _pct((m.get("per_class_iou") or {}).get(name))


def format_table(rows: dict[str, dict[str, Any]], labels: LabelSpec) -> str:
    """Markdown table laid out like the paper's Table 1: method, SC IoU, SSC mIoU, (RayIoU when any row has it),
    then the dataset's scored classes (percent; "–" for a class absent from the ground truth)."""
    ray = any("rayiou" in m for m in rows.values())
    head = ["Method", "SC IoU", "SSC mIoU", *(["RayIoU"] if ray else []), *labels.column_names]
    body = [[name, _pct(m.get("sc_iou")), _pct(m.get("ssc_miou")), *([_pct(m.get("rayiou"))] if ray else []),
             *(_class_cell(m, c) for c in labels.scored_names)] for name, m in rows.items()]
    return "\n".join(markdown_table(head, body, center=True))
