"""The full network: frozen VFM -> adapter -> GaussianFormer-2 decoder -> Gaussian-to-voxel splatting.

    images [B, T, S, 3, H, W] --vfm--> VFMTokens --adapter--> FeaturePyramid
        --decoder(lidar2img of the current frame)--> GaussianSet per block
        --splat(last block)--> occupancy probabilities [B, X, Y, Z, 18]

As in the reference GaussianFormer-2 head (``apply_loss_type='random_1'`` with one supervised layer),
only the last block's Gaussians are splatted and supervised.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from vg3s.data.labels import LabelSpec
from vg3s.interfaces import VFM, Adapter, GaussianSet, VFMTokens, VoxelGrid
from vg3s.occupancy.metrics import predict_labels
from vg3s.occupancy.splatting import splat_occupancy

__all__ = ["ModelOutput", "OccupancyModel", "count_parameters", "trainable_parameters"]


@dataclass
class ModelOutput:
    """What :meth:`OccupancyModel.forward` returns.

    Attributes:
        probs: ``[B, X, Y, Z, 18]`` occupancy probabilities (noise, 16 classes, empty), float32.
        gaussians: one :class:`GaussianSet` per decoder block, the last one splatted.
        depth_logits: the lifter's per-pixel depth-bin logits (``None`` without a depth head).
    """

    probs: Tensor
    gaussians: list[GaussianSet]
    depth_logits: Tensor | None

    def prediction(self) -> Tensor:
        """``[B, X, Y, Z]`` labels 0..17 by argmax over the 18 channels (reference: no threshold)."""
        return predict_labels(self.probs)


class OccupancyModel(nn.Module):
    """VFM + adapter + decoder + splatting in one module.

    Args:
        vfm: a :class:`vg3s.interfaces.VFM` (frozen by default).
        adapter: built for ``vfm.spec(image_size)``.
        decoder: a ``vg3s.occupancy.decoder.GaussianDecoder`` (``forward(pyramid, lidar2img, image_size)``).
        grid: the label voxel grid the Gaussians are splatted into.
        labels: the dataset's :class:`~vg3s.data.labels.LabelSpec` (the decoder predicts its ``num_logits``
            semantic logits; the output has ``num_labels`` channels, empty last).
        scale_multiplier: splatting neighbourhood in Gaussian scales (reference k = 4).
    """

    def __init__(self, vfm: VFM, adapter: Adapter, decoder: nn.Module, grid: VoxelGrid, labels: LabelSpec,
                 scale_multiplier: float = 4.0) -> None:
        super().__init__()
        self.vfm = vfm
        self.adapter = adapter
        self.decoder = decoder
        self.grid = grid
        self.labels = labels
        self.scale_multiplier = float(scale_multiplier)

    def forward(self, images: Tensor, lidar2img: Tensor, tokens: VFMTokens | None = None) -> ModelOutput:
        """``images [B, T, S, 3, H, W]``, ``lidar2img [B, T, S, 4, 4]`` -> :class:`ModelOutput`.

        ``tokens``: this model's frozen VFM's tokens of ``images``, computed ahead by the data-loader workers
        (``train.vfm_in_workers``, :mod:`vg3s.engine.data`); ``None`` runs the VFM here.
        """
        if tokens is None:
            tokens = self.vfm(images)
        pyramid = self.adapter(tokens)
        out = self.decoder(pyramid, lidar2img[:, -1], tuple(images.shape[-2:]))
        # splatting runs in float32 whatever autocast the rest used: covariance inverses, exp and the
        # product over many (1 - E_i) terms lose too much in bf16
        with torch.autocast(images.device.type, enabled=False):
            probs = splat_occupancy(_float_gaussians(out.gaussians[-1]), self.grid, self.scale_multiplier)
        return ModelOutput(probs.float(), out.gaussians, out.depth_logits)


def _float_gaussians(g: GaussianSet) -> GaussianSet:
    return GaussianSet(g.means.float(), g.scales.float(), g.rotations.float(), g.opacities.float(),
                       g.semantics.float())


def count_parameters(model: nn.Module) -> dict[str, int]:
    """``{"trainable": n, "frozen": n}`` parameter counts (``requires_grad`` split)."""
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    total = sum(p.numel() for p in model.parameters())
    return {"trainable": int(trainable), "frozen": int(total - trainable)}


def adamw(groups: list[dict] | list[nn.Parameter], lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW with PyTorch's fused kernel (one pass over all parameters; CPU and CUDA), else the foreach one.

    The default per-tensor loop costs one small kernel launch per op per parameter: on the demo's ~600
    parameter tensors it measured ~30x slower than the fused kernel on a 2-core CPU (same update rule).
    """
    try:
        return torch.optim.AdamW(groups, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, ValueError):  # a device / dtype without the fused kernel
        return torch.optim.AdamW(groups, lr=lr, weight_decay=weight_decay, foreach=True)


def trainable_parameters(model: OccupancyModel, vfm_lr_mult: float = 1.0) -> list[dict]:
    """AdamW parameter groups over ``requires_grad`` parameters only; a trainable VFM gets ``lr * vfm_lr_mult``.

    The reference GaussianFormer-2 trains its ResNet backbone at 0.1 x the base lr; frozen VFMs
    contribute nothing (their parameters never enter the optimizer).
    """
    vfm_params = [p for p in model.vfm.parameters() if p.requires_grad]
    vfm_ids = {id(p) for p in vfm_params}
    rest = [p for p in model.parameters() if p.requires_grad and id(p) not in vfm_ids]
    groups = [{"params": rest, "lr_mult": 1.0}]
    if vfm_params:
        groups.append({"params": vfm_params, "lr_mult": float(vfm_lr_mult)})
    return groups

