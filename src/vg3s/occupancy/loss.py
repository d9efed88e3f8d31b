"""Occupancy loss of GaussianFormer-2: weighted CE on the splatted probabilities plus Lovasz-softmax.

Follows the reference ``OccupancyLoss`` with the GaussianFormer-2 config (``lovasz_use_softmax=False``,
``balance_cls_weight=True`` with the manual class weights, ``lovasz_ignore=17``, sem/geo-scal off):

The label set comes from the dataset's :class:`~vg3s.data.labels.LabelSpec`; with nuScenes-SurroundOcc's:

* voxels labelled 0 (noise) are removed from both terms (the reference ``occ_mask``), and so are voxels labelled
  255 (outside a sample's evaluation mask, or a dataset's invalid voxels);
* CE: ``nll_loss(log(clamp(p, 1e-6, 1 - 1e-6)), y, class_weights)``, a weight-normalised mean
  (so a uniform rescaling of the class weights does not change it), times ``ce_weight = 10``; the
  class weights are the reference's exactly: ``num_classes * F.normalize(torch.tensor(manual), p=1)``
  in float32 (``loss/occupancy_loss.py``) of the config's ``manual_class_weight``
  (``config/prob/nuscenes_gs25600.py``, 8 decimals; a dataset without weights gets uniform ones);
* Lovasz-softmax on the same probabilities with the empty class ignored and ``classes='present'``,
  times ``lovasz_weight = 1``.

:class:`Criterion` is the training loss: this occupancy loss plus the lifter's pixel depth loss.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.data.labels import IGNORE_INDEX, LabelSpec
from vg3s.interfaces import ContractError, MultiViewBatch, VoxelGrid
from vg3s.occupancy.configs import DecoderConfig
from vg3s.occupancy.lifter import pixel_distribution_loss
from vg3s.occupancy.lovasz import lovasz_softmax
from vg3s.ops import checks

__all__ = ["OccupancyLoss", "Criterion", "Prediction", "reference_class_weights"]

_CLAMP = 1e-6


def reference_class_weights(weights: Sequence[float]) -> Tensor:
    """``[K]`` float32 CE class weights as the reference computes them from a ``manual_class_weight`` list:
    ``K * F.normalize(torch.tensor(weights), p=1, dim=-1)`` (``balance_cls_weight=True``)."""
    w = torch.tensor([float(x) for x in weights], dtype=torch.float32)
    return len(w) * F.normalize(w, p=1, dim=-1)


class OccupancyLoss(nn.Module):
    """``ce_weight * CE + lovasz_weight * Lovasz`` on occupancy probabilities.

    Args:
        labels: the dataset's label set: its CE class weights (``ce_weights``, L1-normalised to sum to the
            number of labels, as the reference does; uniform if it has none), the label removed from both
            terms (``ignore_label``; 255 is always removed too) and the empty label the Lovasz term ignores.
        ce_weight: weight of the CE term (paper / reference: 10).
        lovasz_weight: weight of the Lovasz term (reference: 1).
    """

    def __init__(self, labels: LabelSpec, ce_weight: float = 10.0, lovasz_weight: float = 1.0) -> None:
        super().__init__()
        for name, v in (("ce_weight", ce_weight), ("lovasz_weight", lovasz_weight)):
            if not v >= 0:
                raise ContractError(f"OccupancyLoss.{name} must be >= 0, got {v}")
        weights = labels.ce_weights or (1.0,) * labels.num_labels
        self.ce_weight, self.lovasz_weight = float(ce_weight), float(lovasz_weight)
        self.num_labels, self.ignore_label = labels.num_labels, labels.ignore_label
        self.empty_label = labels.empty_label
        self.register_buffer("class_weights", reference_class_weights(weights), persistent=False)

    def check_labels(self, labels: Tensor) -> None:
        """Raise a :class:`ContractError` unless every label lies in ``[0, K)`` or is ignored (``ignore_label``,
        255). On a CPU tensor (the trainer checks each batch before it moves to the device) this is free of
        device synchronisation; an out-of-range label would otherwise be a device-side assert on CUDA."""
        flat = labels.reshape(-1)
        if not flat.numel():
            return
        keep = (flat != self.ignore_label) & (flat != IGNORE_INDEX)
        if int(flat.min()) < 0 or bool(((flat >= self.num_labels) & keep).any()):
            raise ContractError(f"OccupancyLoss: labels must lie in [0, {self.num_labels}) or be ignored "
                                f"({self.ignore_label}, {IGNORE_INDEX}), got [{int(flat.min())}, {int(flat.max())}]")

    def forward(self, probs: Tensor, labels: Tensor) -> dict[str, Tensor]:
        """``probs [B, X, Y, Z, K]`` probabilities (``K`` = the spec's labels), ``labels [B, X, Y, Z]`` int in
        ``[0, K)`` or ignored (``ignore_label``, 255).

        Returns ``{"loss", "ce", "lovasz"}``: ``ce`` and ``lovasz`` already multiplied by their weights,
        ``loss`` their sum (as the reference's loss dict).
        """
        n_cls = probs.shape[-1]
        if probs.shape[:-1] != labels.shape:
            raise ContractError(f"OccupancyLoss: probs {tuple(probs.shape)} and labels {tuple(labels.shape)} "
                                "must agree except for the class axis")
        if n_cls != self.num_labels:
            raise ContractError(f"OccupancyLoss: probs have {n_cls} classes but the label set has {self.num_labels}; "
                                "build the decoder for the dataset's labels (decoder.num_classes: null)")
        flat = labels.reshape(-1)
        keep = (flat != self.ignore_label) & (flat != IGNORE_INDEX)
        if checks.enabled():  # the range check reads the labels back (a host synchronisation): when due
            self.check_labels(labels)
        p = probs.reshape(-1, n_cls)[keep]
        y = labels.reshape(-1)[keep].long()
        if y.numel() == 0:  # nothing supervised: a zero that still backpropagates
            ce = probs.sum() * 0.0
        else:
            log_p = torch.log(p.clamp(_CLAMP, 1.0 - _CLAMP))
            ce = F.nll_loss(log_p, y, weight=self.class_weights.to(log_p.dtype))
        lov = lovasz_softmax(p, y, ignore=self.empty_label)
        ce, lov = self.ce_weight * ce, self.lovasz_weight * lov
        return {"loss": ce + lov, "ce": ce, "lovasz": lov}


class Prediction(Protocol):
    """What :class:`Criterion` reads of a model's output (``vg3s.engine.model.ModelOutput``)."""

    probs: Tensor  # [B, X, Y, Z, K] occupancy probabilities
    depth_logits: Tensor | None  # the lifter's per-pixel depth distribution, with a depth head


class Criterion(nn.Module):
    """Total loss = occupancy loss (lambda_CE * CE + lambda_Lov * Lovasz) + depth_weight * pixel depth loss.

    Occupancy loss: :class:`OccupancyLoss` on the splatted probabilities (reference GaussianFormer-2
    OccupancyLoss: CE weight 10, Lovasz weight 1). Depth loss: the lifter's ``pixel_distribution_loss``
    (reference PixelDistributionLoss, weight 1), only with a depth head.

    Args:
        cfg: the ``model.loss`` node (``ce_weight``, ``lovasz_weight``).
        decoder_cfg: the ``decoder`` node (``depth_loss_weight``, ``depth_range``).
        grid / labels: the dataset's voxel grid and label set.
    """

    def __init__(self, cfg: Any, decoder_cfg: DecoderConfig, grid: VoxelGrid, labels: LabelSpec) -> None:
        super().__init__()
        self.occ = OccupancyLoss(labels, ce_weight=float(cfg.ce_weight), lovasz_weight=float(cfg.lovasz_weight))
        self.depth_weight = float(decoder_cfg.depth_loss_weight)
        self.decoder_cfg = decoder_cfg
        self.grid, self.labels = grid, labels

    def forward(self, out: Prediction, batch: MultiViewBatch) -> dict[str, Tensor]:
        """The loss terms; the occupancy loss sees only the voxels inside ``batch.mask`` (when there is one)."""
        terms = dict(self.occ(out.probs, batch.scored_occupancy()))
        if out.depth_logits is not None and self.depth_weight > 0:
            depth = pixel_distribution_loss(out.depth_logits, batch.occupancy, batch.lidar2img[:, -1], self.grid,
                                            batch.image_size, self.labels, tuple(self.decoder_cfg.depth_range))
            terms["depth"] = depth
            terms["loss"] = terms["loss"] + self.depth_weight * depth
        return terms
