"""The VFM wrapper every built-in family uses, and the builder steps they share.

A family module (``dinov2.py``, ``vggt.py``, ...) defines an *encoder*: an ``nn.Module`` whose
attribute names are the official ones, mapping ImageNet-normalised images
``[B, T, S, 3, H, W]`` to the per-layer patch tokens of frame ``T - 1`` (``N`` tensors
``[B, S, h*w, D_j]``). :class:`EncoderVFM` adds what the :class:`~vg3s.interfaces.VFM` contract
asks for: the ImageNet normalisation (mean / std as in the official code, non-persistent so
that the state dict stays the official one), the frame selection and the token layout.

:func:`finish_build` loads the official weights (or warns loudly) and, for a frozen bf16 VFM,
casts the matmul weights to bf16 once (:meth:`vg3s.interfaces.VFM.apply_compute_dtype`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import ClassVar, TypeVar

import torch
from torch import Tensor, nn

from vg3s.errors import ConfigError
from vg3s.interfaces import VFM, VFMTokens
from vg3s.ops.checks import check_finite
from vg3s.suggest import close_matches, did_you_mean
from vg3s.vfm.hub import resolve_weights
from vg3s.vfm.loading import CheckpointLayout, load_weights, warn_random_init
from vg3s.weights import DEMO, RANDOM, default_weights, demo_objective

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "EncoderVFM", "pick_variant", "finish_build", "build_variant"]

V = TypeVar("V", bound="EncoderVFM")
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class EncoderVFM(VFM):
    """A frozen-by-default VFM around one official-layout ``encoder``.

    The encoder provides ``patch_size``, ``num_layers``, ``token_dims``, ``temporal`` (whether
    it attends across the ``T`` frames; otherwise only frame ``T - 1`` is passed) and
    ``forward(images [B, T', S, 3, H, W]) -> list of [B, S, h*w, D_j]``.
    Subclasses set :attr:`layout` and :attr:`default_width`.
    """

    layout: ClassVar[CheckpointLayout]

    def __init__(self, encoder: nn.Module, *, variant: str, frozen: bool = True,
                 compute_dtype: str = "auto") -> None:
        super().__init__(frozen=frozen, compute_dtype=compute_dtype)
        self.encoder = encoder
        self.variant = variant
        self.patch_size = int(encoder.patch_size)
        self.num_layers = int(encoder.num_layers)
        self.token_dims = tuple(encoder.token_dims)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(3, 1, 1), persistent=False)
        self.freeze_()

    def forward_tokens(self, images: Tensor) -> VFMTokens:
        """``images [B, T, S, 3, H, W]`` in [0, 1] -> ``N`` layers ``[B, S, h*w, D_j]`` of frame ``T - 1``."""
        check_finite(images, f"{type(self).__name__}: the image batch", "check the data loader and augmentations")
        if not self.encoder.temporal:
            images = images[:, -1:]
        x = (images.float() - self.pixel_mean) / self.pixel_std
        layers = self.encoder(x)
        h, w = images.shape[-2] // self.patch_size, images.shape[-1] // self.patch_size
        n = len(layers)
        return VFMTokens(layers, [(h, w)] * n, [self.patch_size] * n, (images.shape[-2], images.shape[-1]))

    def extra_repr(self) -> str:
        return (f"variant={self.variant!r}, layers={self.num_layers}, dims={self.token_dims[0]}, "
                f"patch={self.patch_size}, frozen={self.frozen}, compute_dtype={self.compute_dtype}")


def pick_variant(family: str, variant: str, table: Mapping[str, Callable[..., V]]) -> Callable[..., V]:
    """``table[variant]`` or a :class:`ValueError` naming the valid variants and close matches."""
    if variant in table:
        return table[variant]
    hint = did_you_mean(close_matches(variant, table))
    raise ValueError(f"unknown {family} variant {variant!r}.{hint} Choose vfm.variant from: {', '.join(table)}")


def finish_build(vfm: V, weights: str | None) -> V:
    """Load ``weights`` (a path, ``official``, ``hf://...`` or ``https://...``: :mod:`vg3s.vfm.hub`) into
    ``vfm.encoder`` (strict) or warn that it is random (not for ``"random"``, random on
    purpose); cast for frozen bf16."""
    layout = vfm.layout
    is_demo, objective = demo_objective(weights)
    if is_demo:  # the small weights vg3s ships (vg3s/weights/manifest.json): demo = the family's own objective,
        # demo:<objective> another one (the supervised-2d control); None: nothing shipped -> random init
        weights = default_weights(layout.family.lower(), vfm.variant, objective=objective)
        if weights is None and objective is not None:
            raise ConfigError(f"vfm.weights={DEMO}:{objective}: vg3s ships no {layout.family} {vfm.variant!r} weights "
                              f"trained with {objective!r}; see vg3s/weights/manifest.json")
    if weights == RANDOM:
        pass  # random on purpose: no warning
    elif weights:  # official / hf:// / https:// are downloaded (once) and verified first
        load_weights(vfm.encoder, resolve_weights(weights, layout.family.lower(), vfm.variant), layout, vfm.variant)
    else:
        warn_random_init(layout.family, vfm.variant, layout.files)
    return vfm.apply_compute_dtype()


def build_variant(family: str, table: Mapping[str, Callable[..., V]], variant: str, weights: str | None,
                  frozen: bool, compute_dtype: str, grad_checkpoint: bool = False) -> V:
    """What every ``build_<family>`` does: look the variant up, build it, then :func:`finish_build`.

    ``grad_checkpoint`` recomputes each transformer block in the backward pass of a trained VFM (``frozen=False``;
    a frozen VFM keeps no activations, so asking for it there is a :class:`~vg3s.errors.ConfigError`).
    """
    if grad_checkpoint and frozen:
        raise ConfigError("vfm.grad_checkpoint=true needs vfm.frozen=false: a frozen VFM runs without autograd and "
                          "stores no activations to recompute")
    vfm = pick_variant(family, variant, table)(frozen=frozen, compute_dtype=compute_dtype)
    vfm.encoder.grad_checkpointing = bool(grad_checkpoint)
    return finish_build(vfm, weights)
