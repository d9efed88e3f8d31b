"""Config dataclasses of the built-in VFM plugins (torch-free; named by entry points).

Defaults are the paper's settings (official model sizes); ``presets["demo"]`` holds the
CPU-sized settings that ``preset=demo`` substitutes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from vg3s.registry.schema import Node
from vg3s.suggest import close_matches, did_you_mean

# Every family (VGGT, the demo's default, DGGT, DVGT, DINOv2, DINOv3): the N = 12 `deep` variants with their
# shipped weights (3D-supervised, over frames, self-supervised), so that HGFA's K = 4 groups fuse 3 layers each
# (at N = 4 GATF has nothing to fuse); the VGGT demo training step is within 15 % of the `tiny` one
# (docs/pretraining.md)
_DEMO_DEEP_PRETRAINED: dict[str, dict[str, Any]] = {"demo": {"variant": "deep", "weights": "demo"}}


@dataclass
class VFMConfigBase(Node):
    """Fields every built-in VFM shares, and the check of ``variant`` against :attr:`variants` (so a typo is one of
    the problems the command line reports together, before anything is built).

    Attributes:
        weights: path of an official checkpoint (``.pt``, ``.pth`` or ``.safetensors``; for DINOv2 / DINOv3 also a
            transformers ``save_pretrained`` folder); ``"official"`` the variant's official file, downloaded once,
            cached and sha256-verified (``vg3s.vfm.hub``); ``"hf://ORG/REPO[@REV]/FILE"`` or ``"https://..."`` any
            such file, fetched the same way; ``"demo"`` the small weights vg3s ships for the variant with the
            family's own objective (the demo scale's default; ``vg3s/weights/manifest.json``), ``"demo:<objective>"``
            another shipped objective (the ``supervised-2d`` control); ``None``
            keeps the random initialisation and logs a loud warning.
        frozen: keep the VFM frozen (eval mode, no gradients, not in the optimizer). ``False`` fine-tunes it.
        compute_dtype: ``auto`` (default: bf16 on CUDA and on CPUs with native bf16 matrix instructions,
            float32 elsewhere; :mod:`vg3s.system.precision`), ``bfloat16`` or ``float32``.
        grad_checkpoint: with ``frozen=false``, recompute each transformer block's activations in the backward
            pass instead of storing them (VGGT trains its aggregator this way): about one more forward of compute
            for a fraction of the activation memory; the results are the same.
    """

    weights: str | None = None
    frozen: bool = True
    compute_dtype: str = "auto"
    grad_checkpoint: bool = False
    #: the ``variant`` names the builder knows (its module's ``VARIANTS``, in that order); ``()`` leaves the check
    #: to the builder
    variants: ClassVar[tuple[str, ...]] = ()

    def problems(self) -> list[str]:
        variant = getattr(self, "variant", None)
        if not self.variants or variant in self.variants:
            return []
        hint = did_you_mean(close_matches(str(variant), self.variants))
        return [f"variant: unknown variant {variant!r}.{hint} Choose one of: {', '.join(self.variants)}"]


@dataclass
class VGGTConfig(VFMConfigBase):
    """VGGT aggregator (DINOv2 ViT-L/14-reg4 patch embed + 24 frame/global AA blocks).

    Variants: ``vggt-1b`` (official), ``tiny`` / ``deep`` / ``small`` (CPU sizes; ``deep`` with its shipped weights
    is the demo preset's). ``weights``: VGGT-1B ``model.pt`` / ``model.safetensors``.
    """

    _target_: str = "vg3s.vfm.vggt.build_vggt"
    variant: str = "vggt-1b"
    variants: ClassVar[tuple[str, ...]] = ("tiny", "deep", "small", "vggt-1b")
    presets: ClassVar[dict[str, dict[str, Any]]] = _DEMO_DEEP_PRETRAINED


@dataclass
class DGGTConfig(VFMConfigBase):
    """DGGT: VGGT's architecture with DGGT's checkpoint layout.

    Variants: ``dggt`` (official), ``tiny`` / ``deep`` / ``small``. ``weights``: ``model_latest_waymo.pt``.
    """

    _target_: str = "vg3s.vfm.dggt.build_dggt"
    variant: str = "dggt"
    variants: ClassVar[tuple[str, ...]] = ("tiny", "deep", "small", "dggt")
    presets: ClassVar[dict[str, dict[str, Any]]] = _DEMO_DEEP_PRETRAINED


@dataclass
class DVGTConfig(VFMConfigBase):
    """DVGT-1 aggregator (DINOv3 ViT-L/16 + intra-view / cross-view / cross-frame blocks).

    Variants: ``dvgt-1`` (official), ``tiny`` / ``deep`` / ``small``. ``weights``: ``dvgt1.pt``.
    """

    _target_: str = "vg3s.vfm.dvgt.build_dvgt"
    variant: str = "dvgt-1"
    variants: ClassVar[tuple[str, ...]] = ("tiny", "deep", "small", "dvgt-1")
    presets: ClassVar[dict[str, dict[str, Any]]] = _DEMO_DEEP_PRETRAINED


@dataclass
class DINOv2Config(VFMConfigBase):
    """DINOv2 ViT with registers; one token layer per block.

    Variants: ``vits14``, ``vitb14``, ``vitl14``, ``vitg14``, each also ``..._reg`` (4 registers),
    and ``tiny`` / ``deep`` / ``small``. ``weights``: ``dinov2_<arch>14[_reg4]_pretrain.pth``.
    """

    _target_: str = "vg3s.vfm.dinov2.build_dinov2"
    variant: str = "vitl14_reg"
    variants: ClassVar[tuple[str, ...]] = (
        "tiny", "deep", "small", "vits14", "vitb14", "vitl14", "vitg14", "vits14_reg", "vitb14_reg", "vitl14_reg",
        "vitg14_reg",
    )
    presets: ClassVar[dict[str, dict[str, Any]]] = _DEMO_DEEP_PRETRAINED


@dataclass
class DINOv3Config(VFMConfigBase):
    """DINOv3 ViT (RoPE, storage tokens, masked K bias); one token layer per block.

    Variants: ``vits16``, ``vits16plus``, ``vitb16``, ``vitl16``, ``vitl16plus``, ``vith16plus``,
    ``vit7b16`` and ``tiny`` / ``deep`` / ``small``. ``weights``: ``dinov3_<arch>_pretrain_lvd1689m-<hash>.pth``.
    """

    _target_: str = "vg3s.vfm.dinov3.build_dinov3"
    variant: str = "vitl16"
    variants: ClassVar[tuple[str, ...]] = (
        "tiny", "deep", "small", "vits16", "vits16plus", "vitb16", "vitl16", "vitl16plus", "vith16plus", "vit7b16",
    )
    presets: ClassVar[dict[str, dict[str, Any]]] = _DEMO_DEEP_PRETRAINED


@dataclass
class ResNetConfig(VFMConfigBase):
    """Trainable ResNet backbone of the GaussianFormer-2 baseline row (four stage outputs C2..C5).

    Variants: ``resnet18/34/50/101/152`` (torchvision layouts; ``weights`` takes a torchvision ImageNet
    checkpoint) and ``tiny`` (CPU demo). Defaults follow GaussianFormer-2's ``img_backbone``.

    Attributes:
        frozen_stages: ``-1`` none, ``0`` the stem, ``k`` the stem and ``layer1..k`` (reference: 1).
        norm_eval: BatchNorm layers stay in eval mode while training (reference: True).
        norm_requires_grad: BatchNorm affine parameters are trained (reference: False).
        grad_checkpoint: recompute each residual block in backward to save memory (reference ``with_cp``).
        memory_format: ``auto`` (channels-last on CUDA, NCHW on the CPU), ``channels_last`` or ``contiguous``.

    The demo preset starts from a random initialisation, so it trains every stage and BatchNorm
    (frozen random features would be useless) and skips the recomputation.
    """

    _target_: str = "vg3s.vfm.resnet.build_resnet"
    variant: str = "resnet101"
    variants: ClassVar[tuple[str, ...]] = ("resnet18", "resnet34", "resnet50", "resnet101", "resnet152", "tiny")
    frozen: bool = False
    compute_dtype: str = "float32"
    frozen_stages: int = 1
    norm_eval: bool = True
    norm_requires_grad: bool = False
    grad_checkpoint: bool = True
    memory_format: str = "auto"
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        "demo": {"variant": "tiny", "frozen_stages": -1, "norm_eval": False, "norm_requires_grad": True,
                 "grad_checkpoint": False}}
