"""RayIoU, the ray-based occupancy metric of SparseOcc (torch).

Follows SparseOcc (MCG-NJU/SparseOcc) ``loaders/ray_metrics.py``; the rays and the voxel ray marcher it casts
them with (``loaders/ego_pose_dataset.py``, ``lib/dvr/dvr.cu``) are :mod:`vg3s.data.rays`, re-exported here.

* **Metric.** Prediction and ground truth are marched with the same rays; only rays whose ground-truth
  label is not free count. Per class ``c`` (free included), summed over all samples: ``gt[c]`` rays with
  ground-truth label ``c``, ``pred[c]`` rays with predicted label ``c``, and per threshold
  ``t in (1, 2, 4)`` m ``tp[t, c]`` rays with both labels ``c`` and ``|d_pred - d_gt| < t``.
  ``IoU[t, c] = tp / (gt + pred - tp)`` for every class but free (NaN when the class never occurs);
  ``RayIoU@t`` is the NaN-mean over classes and ``RayIoU`` the NaN-mean over all ``(t, c)``.

Deviations: none in the computation. Values are returned in percent (the reference returns fractions),
as :class:`vg3s.occupancy.metrics.OccupancyMetrics` does; the free label and the grid are parameters
(the reference hard-codes Occ3D's ``free = 17``, ``[-40, -40, -1, 40, 40, 5.4]`` m and 0.4 m voxels, the
defaults here); labels outside ``[0, num_labels)`` are rejected rather than treated as occupied.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from vg3s.data.rays import (
    MAX_STEPS,
    OCC3D_PC_RANGE,
    OCC3D_VOXEL_SIZE,
    cast_rays,
    lidar_ray_directions,
    scene_ray_origins,
    visible_voxels,
)
from vg3s.errors import ContractError

from .counts import CountAccumulator

__all__ = [
    "RAYIOU_THRESHOLDS", "OCC3D_PC_RANGE", "OCC3D_VOXEL_SIZE", "MAX_STEPS", "lidar_ray_directions",
    "scene_ray_origins", "cast_rays", "visible_voxels", "RayIoU",
]

#: L1 depth thresholds of RayIoU (metres)
RAYIOU_THRESHOLDS = (1.0, 2.0, 4.0)


def _check_grid(labels: Tensor, num_labels: int, name: str) -> None:
    if labels.is_floating_point() or labels.dtype == torch.bool:
        raise ContractError(f"{name} must hold integer labels, got {labels.dtype}")
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= num_labels):
        raise ContractError(f"{name} labels must lie in [0, {num_labels}), got [{int(labels.min())}, "
                            f"{int(labels.max())}]")


# --------------------------------------------------------------------------- the metric
class RayIoU(CountAccumulator):
    """Streaming RayIoU (SparseOcc) over a data set.

    Args:
        class_names: names of the labels ``0 .. num_labels - 1`` (Occ3D: ``'others' .. 'vegetation', 'free'``).
        free_label: the empty-space label (Occ3D: 17); it is marched through and gets no IoU.
        pc_range / voxel_size: the label grid (defaults: Occ3D-nuScenes).
        thresholds: L1 depth thresholds in metres.
        directions: ``[N, 3]`` ray directions; default :func:`lidar_ray_directions`.

    ``state()`` is an int64 tensor ``[2 + len(thresholds), num_labels]`` (rows: ground-truth rays, predicted
    rays, true positives per threshold) that sums across processes (:meth:`all_reduce`) and data splits.
    """

    def __init__(self, class_names: Sequence[str], free_label: int,
                 pc_range: Sequence[float] = OCC3D_PC_RANGE, voxel_size: float = OCC3D_VOXEL_SIZE,
                 thresholds: Sequence[float] = RAYIOU_THRESHOLDS, directions: Tensor | None = None) -> None:
        self.class_names = tuple(class_names)
        self.num_labels = len(self.class_names)
        if not 0 <= free_label < self.num_labels:
            raise ContractError(f"RayIoU: free_label {free_label} is not one of the {self.num_labels} labels")
        if not thresholds or any(float(x) <= 0 for x in thresholds):
            raise ContractError(f"RayIoU: thresholds must be positive metres, got {list(thresholds)}")
        self.free_label = int(free_label)
        self.pc_range, self.voxel_size = tuple(float(x) for x in pc_range), float(voxel_size)
        self.thresholds = tuple(float(x) for x in thresholds)
        self.directions = lidar_ray_directions() if directions is None else directions.detach().float().cpu()
        self._counts = torch.zeros(2 + len(self.thresholds), self.num_labels, dtype=torch.int64)

    def reset(self) -> None:
        self._counts.zero_()

    @torch.no_grad()
    def update(self, pred: Tensor, gt: Tensor, origins: Tensor | Sequence[Tensor]) -> None:
        """Add a batch: ``pred`` / ``gt`` labels ``[B, X, Y, Z]``; ``origins`` ``[B, T, 3]`` metres or a list of
        ``[T_b, 3]`` (samples may have different numbers of origins, e.g. from :func:`scene_ray_origins`)."""
        if pred.shape != gt.shape or pred.dim() != 4:
            raise ContractError(f"RayIoU.update: pred {list(pred.shape)} and gt {list(gt.shape)} must both be "
                                "[B, X, Y, Z] label grids")
        _check_grid(pred, self.num_labels, "RayIoU.update: pred")
        _check_grid(gt, self.num_labels, "RayIoU.update: gt")
        per_sample = list(origins) if not isinstance(origins, Tensor) else list(origins.unbind(0))
        if len(per_sample) != pred.shape[0]:
            raise ContractError(f"RayIoU.update: {len(per_sample)} origin sets for {pred.shape[0]} samples")
        thr = torch.tensor(self.thresholds, dtype=torch.float32, device=pred.device)
        for i, o in enumerate(per_sample):
            o = torch.as_tensor(o, dtype=torch.float64).reshape(-1, 3).to(pred.device)
            if len(o) == 0:
                continue
            grids = torch.stack([pred[i], gt[i]])[None]
            lab, dist = cast_rays(grids, o[None], self.directions, self.free_label, self.pc_range, self.voxel_size)
            lp, lg = lab[0, 0].reshape(-1), lab[0, 1].reshape(-1)
            dp, dg = dist[0, 0].reshape(-1), dist[0, 1].reshape(-1)
            valid = lg != self.free_label  # evaluate rays that hit something in the ground truth
            lp, lg, dp, dg = lp[valid], lg[valid], dp[valid], dg[valid]
            n = self.num_labels
            rows = [torch.bincount(lg, minlength=n), torch.bincount(lp, minlength=n)]
            close = (dp - dg).abs()[None, :] < thr[:, None]  # [n_thr, R]
            same = lp == lg
            rows += [torch.bincount(lg[same & c], minlength=n) for c in close]
            self._counts += torch.stack(rows).cpu()

    def compute(self) -> dict:
        """``{"rayiou", "rayiou@<t>" per threshold, "per_class": {name: {"@<t>": iou}}}`` in percent (NaN-means
        over the classes that occur; NaN when none does)."""
        gt, pr, tp = self._counts[0].double(), self._counts[1].double(), self._counts[2:].double()
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = (tp / (gt + pr - tp)).numpy()  # [n_thr, L], NaN where 0 / 0
        keep = [c for c in range(self.num_labels) if c != self.free_label]
        iou = iou[:, keep]
        out: dict = {}
        out["rayiou"] = 100.0 * _nanmean(iou)
        for j, t in enumerate(self.thresholds):
            out[f"rayiou@{t:g}"] = 100.0 * _nanmean(iou[j])
        out["per_class"] = {self.class_names[c]: {f"@{t:g}": 100.0 * float(iou[j, i])
                                                  for j, t in enumerate(self.thresholds)}
                            for i, c in enumerate(keep)}
        return out


def _nanmean(a: np.ndarray) -> float:
    """Mean of the non-NaN entries (NaN if there are none), as ``np.nanmean`` without its empty-slice warning."""
    ok = ~np.isnan(a)
    return float(a[ok].mean()) if ok.any() else math.nan
