"""Lovasz-softmax loss (Berman et al., CVPR 2018) on class probabilities.

Same result as the ``lovasz_softmax_flat`` the reference uses (GaussianFormer's copy of Berman's code via
Cylinder3D, ``per_image=False``): for each class ``c`` the errors ``|[y == c] - p_c|`` are sorted in
decreasing order and dotted with the gradient of the Lovasz extension of the Jaccard loss; the loss is the
mean over classes (``classes='present'``: only classes that occur in the labels; an empty mean is 0).
Here all classes are sorted in one batched ``sort`` instead of a Python loop.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from vg3s.interfaces import ContractError
from vg3s.ops import checks

__all__ = ["lovasz_softmax"]


def lovasz_softmax(probs: Tensor, labels: Tensor, ignore: int | None = None, classes: str = "present") -> Tensor:
    """Lovasz-softmax loss of probabilities.

    Args:
        probs: ``[N, C]`` class probabilities (no softmax is applied).
        labels: ``[N]`` int labels in ``[0, C)`` (plus ``ignore``).
        ignore: label whose entries are dropped (the reference passes the empty class, 17).
        classes: ``"present"`` (classes that occur in ``labels``) or ``"all"``.

    Returns:
        A scalar; 0 (still attached to ``probs``) when nothing is left to average.
    """
    if probs.dim() != 2 or labels.shape != probs.shape[:1]:
        raise ContractError(f"lovasz_softmax expects probs [N, C] and labels [N], got {tuple(probs.shape)} and "
                            f"{tuple(labels.shape)}")
    if classes not in ("present", "all"):
        raise ContractError(f"lovasz_softmax: classes must be 'present' or 'all', got {classes!r}")
    if ignore is not None:
        keep = labels != ignore
        probs, labels = probs[keep], labels[keep]
    zero = probs.sum() * 0.0
    if probs.numel() == 0:
        return zero
    n_cls = probs.shape[1]
    if checks.enabled() and (int(labels.min()) < 0 or int(labels.max()) >= n_cls):  # a host read: when due
        raise ContractError(f"lovasz_softmax: labels must lie in [0, {n_cls}) apart from ignore={ignore}, got "
                            f"[{int(labels.min())}, {int(labels.max())}]")
    fg = F.one_hot(labels, n_cls).to(probs.dtype)
    if classes == "present":
        cols = torch.nonzero(fg.sum(0) > 0).squeeze(1)
        fg, probs = fg[:, cols], probs[:, cols]
        if cols.numel() == 0:
            return zero
    errors = (fg - probs).abs()
    errors_sorted, perm = torch.sort(errors, dim=0, descending=True)
    fg_sorted = fg.gather(0, perm)
    return (errors_sorted * _lovasz_grad(fg_sorted)).sum(0).mean()


def _lovasz_grad(fg_sorted: Tensor) -> Tensor:
    """Gradient of the Lovasz extension w.r.t. sorted errors, per column of ``fg_sorted [N, K]``."""
    gts = fg_sorted.sum(0, keepdim=True)
    intersection = gts - fg_sorted.cumsum(0)
    union = gts + (1.0 - fg_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    return torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]], dim=0)
