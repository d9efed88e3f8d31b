"""The base class of VFM plugins: input checks, the frozen contract and the runtime compute-dtype policy."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from vg3s.errors import ContractError
from vg3s.system.precision import PRECISIONS, resolve_compute_dtype

from .tokens import VFMSpec, VFMTokens

__all__ = ["VFM"]


class VFM(nn.Module):
    """Base class for vision-foundation-model plugins.

    A subclass sets ``num_layers``, ``token_dims``, ``patch_size`` and implements
    :meth:`forward_tokens`; this class supplies the frozen behaviour and input checks.

    Frozen (the default): parameters have ``requires_grad=False``, the module stays in
    eval mode whatever ``.train()`` is called with, and the forward runs under
    ``torch.no_grad()`` so no autograd graph is built. ``frozen=False`` makes every
    parameter trainable (full fine-tuning; costly).

    ``compute_dtype``: ``"auto"`` (default: bf16 where the device computes it natively, float32 elsewhere;
    :mod:`vg3s.system.precision`), ``"bfloat16"`` or ``"float32"``; bf16 means autocast for the forward (frozen
    or not) and, for a frozen VFM, ``nn.Linear`` / ``nn.Conv2d`` weights stored in bf16 (:meth:`apply_compute_dtype`).
    ``auto`` is resolved for the CPU at construction and again for the images' device when the VFM first sees
    another device type. The returned tokens are always float32 so adapters see one dtype.
    """

    num_layers: int
    token_dims: tuple[int, ...]
    patch_size: int
    #: input width the official model was trained at (518 for VGGT / DINOv2, 512 for DVGT / DINOv3)
    default_width: int = 518

    def __init__(self, frozen: bool = True, compute_dtype: str = "auto") -> None:
        super().__init__()
        if compute_dtype not in PRECISIONS:
            raise ContractError(f"vfm.compute_dtype must be one of {', '.join(PRECISIONS)}, got {compute_dtype!r}")
        self.frozen = frozen
        #: the setting as given (``auto`` / ``bfloat16`` / ``float32``); :attr:`compute_dtype` is what it resolved to
        self.requested_dtype = compute_dtype
        self._dtype_device = "cpu"
        self.compute_dtype = resolve_compute_dtype(compute_dtype, "cpu", "vfm.compute_dtype")

    def apply_compute_dtype(self) -> VFM:
        """Store a frozen VFM's ``nn.Linear`` / ``nn.Conv2d`` weights in :attr:`compute_dtype`.

        Autocast would otherwise re-cast every weight on every forward; norms, LayerScale, special tokens and
        position tables stay float32, so the numerics are those of autocast over float32 weights. Trainable VFMs
        keep float32 master weights (autocast casts per forward).
        """
        if self.frozen:
            dtype = torch.bfloat16 if self.compute_dtype == "bfloat16" else torch.float32
            for m in self.modules():
                if isinstance(m, (nn.Linear, nn.Conv2d)):
                    for p in (m.weight, m.bias):
                        if p is not None:
                            p.data = p.data.to(dtype)
        return self

    def _follow_device(self, device: torch.device) -> None:
        """Re-resolve ``compute_dtype: auto`` when the VFM first runs on another device type (e.g. moved to CUDA)."""
        if self.requested_dtype != "auto" or device.type == self._dtype_device:
            return
        self._dtype_device = device.type
        resolved = resolve_compute_dtype("auto", device, "vfm.compute_dtype")
        if resolved != self.compute_dtype:
            self.compute_dtype = resolved
            self.apply_compute_dtype()

    # -- frozen handling ------------------------------------------------------------
    def freeze_(self) -> VFM:
        """Apply the frozen contract; subclasses call this at the end of ``__init__``."""
        if self.frozen:
            self.requires_grad_(False)
            super().train(False)
        return self

    def train(self, mode: bool = True) -> VFM:
        return super().train(False if self.frozen else mode)

    # -- geometry -------------------------------------------------------------------
    def spec(self, image_size: tuple[int, int]) -> VFMSpec:
        """The token layout for images of ``image_size = (H, W)`` (patch-multiple sizes only).

        ViT-style default: every layer has the patch grid and the same stride; CNN
        backbones override this.
        """
        h, w = self.check_image_size(image_size)
        grid = (h // self.patch_size, w // self.patch_size)
        n = self.num_layers
        return VFMSpec(n, tuple(self.token_dims), (grid,) * n, (self.patch_size,) * n, (h, w))

    def preferred_image_size(self, native_size: tuple[int, int]) -> tuple[int, int]:
        """``(H, W)`` to resize-and-crop images of ``native_size`` to, as the official "crop" mode.

        Width becomes :attr:`default_width`; height keeps the aspect ratio, rounded to a patch
        multiple (nuScenes 900 x 1600 -> 294 x 518 for VGGT, 288 x 512 for DVGT).
        """
        p, w = self.patch_size, self.default_width
        h = max(p, round(native_size[0] * w / native_size[1] / p) * p)
        return h, w

    def check_image_size(self, image_size: tuple[int, int]) -> tuple[int, int]:
        h, w = (int(v) for v in image_size)
        p = self.patch_size
        if h % p or w % p or h < p or w < p:
            fix_h, fix_w = max(p, round(h / p) * p), max(p, round(w / p) * p)
            raise ContractError(
                f"{type(self).__name__}: image size {h}x{w} is not a multiple of the patch size {p}; "
                f"resize or crop to {fix_h}x{fix_w} (data.image_size=[{fix_h},{fix_w}])")
        return h, w

    # -- forward --------------------------------------------------------------------
    def forward(self, images: Tensor) -> VFMTokens:
        """``images [B, T, S, 3, H, W]`` in [0, 1] -> tokens of the current frame."""
        if images.dim() != 6 or images.shape[3] != 3:
            raise ContractError(f"{type(self).__name__} expects images [B, T, S, 3, H, W], "
                                f"got {tuple(images.shape)}")
        self.check_image_size(images.shape[-2:])
        self._follow_device(images.device)
        use_bf16 = self.compute_dtype == "bfloat16"
        grad = torch.is_grad_enabled() and not self.frozen
        with torch.set_grad_enabled(grad), torch.autocast(images.device.type, torch.bfloat16, enabled=use_bf16):
            tokens = self.forward_tokens(images)
        tokens.layers = [x.float() for x in tokens.layers]
        return tokens

    def forward_tokens(self, images: Tensor) -> VFMTokens:  # pragma: no cover - abstract
        raise NotImplementedError
