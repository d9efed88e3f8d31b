"""SC IoU and SSC mIoU, accumulated over a data set (GaussianFormer ``MeanIoU``).

Follows the reference ``misc/metric_util.py`` ``MeanIoU(class_indices=1..16, empty_label=17, use_mask=True)``, with
the classes, the empty label and the ignored label of the dataset's :class:`~vg3s.data.labels.LabelSpec`
(nuScenes-SurroundOcc: classes 1..16, empty 17, noise 0 ignored):

* voxels whose ground truth is the ignored label (or 255: outside the evaluation mask, e.g. Occ3D's camera mask)
  are left out;
* per scored class ``c`` (``LabelSpec.scored_labels``): ``seen = #(gt == c)``, ``correct = #(gt == c and
  pred == c)``, ``positive = #(pred == c)``, summed over every sample (and every process) before dividing:
  ``IoU = correct / (seen + positive - correct)``; ``mIoU`` is the mean over the scored classes;
* a class never seen in the ground truth (absent) scores as the dataset's benchmark scores it
  (``LabelSpec.absent_iou``): 1 for nuScenes / SurroundOcc, as the reference ``MeanIoU``; NaN, left out of the
  mean, for Occ3D (SparseOcc ``loaders/old_metrics.py:107,153``: ``result[hist.sum(1) == 0] = nan``, then
  ``nanmean``); 0 for SSCBench (``method/MonoScene/monoscene/loss/sscMetrics.py:102,108``:
  ``tps / (tps + fps + fns + 1e-5)``, whose ``1e-5`` is not reproduced: it moves an IoU by less than
  ``1e-5 / union``). ``compute()`` names the absent classes, so tables can show them as "–";
* geometry (SC IoU): the same with "occupied" = label != empty, so a predicted ignored label counts as occupied;
  it is NaN when nothing is occupied in either.

All values are returned in percent, as the reference and the paper's tables.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from vg3s.data.labels import ABSENT_IOU, IGNORE_INDEX, LabelSpec
from vg3s.interfaces import ContractError

from .counts import CountAccumulator

__all__ = ["OccupancyMetrics", "predict_labels"]


def predict_labels(probs: Tensor) -> Tensor:
    """``probs [..., K]`` -> labels ``[...]`` by argmax over all ``K`` channels (reference: no threshold)."""
    return probs.argmax(-1)


class OccupancyMetrics(CountAccumulator):
    """Streaming confusion sums for SC IoU / SSC mIoU.

    ``state()`` is an int64 tensor ``[3, C + 1]`` (rows seen / correct / positive; columns the ``C`` scored
    classes then geometry) that can be summed across processes with :meth:`all_reduce`, or saved and restored
    with :meth:`load_state` / combined with :meth:`merge`.
    """

    def __init__(self, labels: LabelSpec) -> None:
        self.labels = labels
        self._scored = torch.tensor(labels.scored_labels, dtype=torch.long)
        self._counts = torch.zeros(3, len(labels.scored_labels) + 1, dtype=torch.int64)

    def reset(self) -> None:
        self._counts.zero_()

    @torch.no_grad()
    def update(self, pred: Tensor, gt: Tensor) -> None:
        """Add a batch: ``pred`` and ``gt`` int labels ``[B, X, Y, Z]`` (``gt`` may hold the ignored labels)."""
        if pred.shape != gt.shape:
            raise ContractError(f"OccupancyMetrics.update: pred {tuple(pred.shape)} and gt {tuple(gt.shape)} "
                                "must have the same shape (pass labels, e.g. predict_labels(probs))")
        if pred.is_floating_point() or gt.is_floating_point():
            raise ContractError("OccupancyMetrics.update expects integer labels; use predict_labels(probs)")
        n_lab, spec = self.labels.num_labels, self.labels
        keep = (gt != spec.ignore_label) & (gt != IGNORE_INDEX)
        p, g = pred[keep].long(), gt[keep].long()
        for name, t in (("pred", pred), ("gt", g)):
            if t.numel() and (int(t.min()) < 0 or int(t.max()) >= n_lab):
                raise ContractError(f"OccupancyMetrics.update: {name} labels must lie in [0, {n_lab}) ({spec.name}), "
                                    f"got [{int(t.min())}, {int(t.max())}]")
        cls = self._scored.to(g.device)
        seen = torch.bincount(g, minlength=n_lab)[cls]
        positive = torch.bincount(p, minlength=n_lab)[cls]
        correct = torch.bincount(g[g == p], minlength=n_lab)[cls]
        occ_g, occ_p = g != spec.empty_label, p != spec.empty_label
        geo = torch.stack([occ_g.sum(), (occ_g & occ_p).sum(), occ_p.sum()])
        self._counts += torch.cat([torch.stack([seen, correct, positive]), geo[:, None]], dim=1).cpu()

    def compute(self) -> dict:
        """``{"sc_iou": float, "ssc_miou": float, "per_class_iou": {name: float}, "absent_classes": [name]}``,
        IoUs in percent; an absent class's IoU follows ``LabelSpec.absent_iou`` (NaN ones are left out of
        ``ssc_miou``, which is NaN if every class is)."""
        seen, correct, positive = self._counts.double()
        union = seen + positive - correct
        g = len(self.labels.scored_labels)
        absent = ABSENT_IOU[self.labels.absent_iou]
        ious = [absent if seen[i] == 0 else float(correct[i] / union[i]) for i in range(g)]
        counted = [v for v in ious if not math.isnan(v)]
        sc = float(correct[g] / union[g]) if union[g] > 0 else math.nan
        return {
            "sc_iou": 100.0 * sc,
            "ssc_miou": 100.0 * sum(counted) / len(counted) if counted else math.nan,
            "per_class_iou": {name: 100.0 * v for name, v in zip(self.labels.scored_names, ious)},
            "absent_classes": [name for i, name in enumerate(self.labels.scored_names) if seen[i] == 0],
        }
