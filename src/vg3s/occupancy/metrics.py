"""SC IoU and SSC mIoU, accumulated over a data set (GaussianFormer ``MeanIoU``).

Follows the reference ``misc/metric_util.py`` ``MeanIoU(class_indices=1..16, empty_label=17, use_mask=True)``:

* voxels whose ground truth is 0 (noise) are left out;
* per class ``c`` in 1..16: ``seen = #(gt == c)``, ``correct = #(gt == c and pred == c)``,
  ``positive = #(pred == c)``, summed over every sample (and every process) before dividing:
  ``IoU = correct / (seen + positive - correct)``; a class never seen in the ground truth scores 1, as in
  the reference; ``mIoU`` is the mean over the 16 classes;
* geometry (SC IoU): the same with "occupied" = label != 17, so a predicted 0 counts as occupied;
  it is NaN when nothing is occupied in either.

All values are returned in percent, as the reference and the paper's tables.
"""

from __future__ import annotations

import math

import torch
import torch.distributed as dist
from torch import Tensor

from vg3s.interfaces import CLASS_NAMES, EMPTY_LABEL, NOISE_LABEL, NUM_SEMANTIC_CLASSES, ContractError

__all__ = ["OccupancyMetrics", "predict_labels"]


def predict_labels(probs: Tensor) -> Tensor:
    """``probs [..., 18]`` -> labels ``[...]`` by argmax over all 18 channels (reference: no threshold)."""
    return probs.argmax(-1)


class OccupancyMetrics:
    """Streaming confusion sums for SC IoU / SSC mIoU.

    ``state()`` is an int64 tensor ``[3, 17]`` (rows seen / correct / positive; columns the 16 classes then
    geometry) that can be summed across processes with :meth:`all_reduce`, or saved and restored with
    :meth:`load_state` / combined with :meth:`merge`.
    """

    def __init__(self) -> None:
        self._counts = torch.zeros(3, NUM_SEMANTIC_CLASSES + 1, dtype=torch.int64)

    def reset(self) -> None:
        self._counts.zero_()

    @torch.no_grad()
    def update(self, pred: Tensor, gt: Tensor) -> None:
        """Add a batch: ``pred`` and ``gt`` int labels ``[B, X, Y, Z]`` (0..17)."""
        if pred.shape != gt.shape:
            raise ContractError(f"OccupancyMetrics.update: pred {tuple(pred.shape)} and gt {tuple(gt.shape)} "
                                "must have the same shape (pass labels, e.g. predict_labels(probs))")
        if pred.is_floating_point() or gt.is_floating_point():
            raise ContractError("OccupancyMetrics.update expects integer labels; use predict_labels(probs)")
        n_lab = EMPTY_LABEL + 1
        for name, t in (("pred", pred), ("gt", gt)):
            if t.numel() and (int(t.min()) < 0 or int(t.max()) >= n_lab):
                raise ContractError(f"OccupancyMetrics.update: {name} labels must lie in [0, {n_lab}), got "
                                    f"[{int(t.min())}, {int(t.max())}]")
        keep = gt != NOISE_LABEL
        p, g = pred[keep].long(), gt[keep].long()
        cls = slice(1, NUM_SEMANTIC_CLASSES + 1)
        seen = torch.bincount(g, minlength=n_lab)[cls]
        positive = torch.bincount(p, minlength=n_lab)[cls]
        correct = torch.bincount(g[g == p], minlength=n_lab)[cls]
        occ_g, occ_p = g != EMPTY_LABEL, p != EMPTY_LABEL
        geo = torch.stack([occ_g.sum(), (occ_g & occ_p).sum(), occ_p.sum()])
        self._counts += torch.cat([torch.stack([seen, correct, positive]), geo[:, None]], dim=1).cpu()

    def state(self) -> Tensor:
        """A copy of the sums ``[3, 17]`` (int64)."""
        return self._counts.clone()

    def load_state(self, state: Tensor) -> None:
        if tuple(state.shape) != tuple(self._counts.shape):
            raise ContractError(f"OccupancyMetrics.load_state: expected a {list(self._counts.shape)} tensor, "
                                f"got {list(state.shape)}")
        self._counts = state.detach().to("cpu", torch.int64).clone()

    def merge(self, other: OccupancyMetrics) -> None:
        """Add another accumulator's sums to this one."""
        self._counts += other._counts

    def all_reduce(self) -> None:
        """Sum the counts over all processes of the default group (no-op without ``torch.distributed``)."""
        if not (dist.is_available() and dist.is_initialized()):
            return
        t = self._counts
        if dist.get_backend() == "nccl":
            t = t.cuda()
        dist.all_reduce(t)
        self._counts = t.cpu()

    def compute(self) -> dict:
        """``{"sc_iou": float, "ssc_miou": float, "per_class_iou": {name: float}}`` in percent."""
        seen, correct, positive = self._counts.double()
        union = seen + positive - correct
        ious = [1.0 if seen[i] == 0 else float(correct[i] / union[i]) for i in range(NUM_SEMANTIC_CLASSES)]
        g = NUM_SEMANTIC_CLASSES
        sc = float(correct[g] / union[g]) if union[g] > 0 else math.nan
        return {
            "sc_iou": 100.0 * sc,
            "ssc_miou": 100.0 * sum(ious) / len(ious),
            "per_class_iou": {name: 100.0 * v for name, v in zip(CLASS_NAMES, ious)},
        }
