"""Where each family's official checkpoints live (:data:`SOURCES`), by ``(family, variant)``; :mod:`vg3s.vfm.hub`
downloads, caches and verifies them (torch-free)."""

from __future__ import annotations

from dataclasses import dataclass, fields

from vg3s.errors import ConfigError

__all__ = ["Source", "SOURCES", "sources", "source_for", "default_variant"]


@dataclass(frozen=True)
class Source:
    """Where the official checkpoint of one family / variant lives.

    Attributes:
        family / variant: the plugin name (``vfm=...``) and ``vfm.variant``.
        uri: ``hf://...`` or ``https://...``; ``None`` where no public file exists (DINOv3: gated).
        licence: the weights' licence, in words.
        page: where the licence / access form is.
        approx_bytes: the file size where known in advance (approximate: parameters x 4 bytes), else ``None``.
        note: how to get it when ``uri`` is ``None`` or gated, shown by ``weights list`` and in errors.
    """

    family: str
    variant: str
    uri: str | None
    licence: str
    page: str
    approx_bytes: int | None = None
    note: str = ""

    @property
    def name(self) -> str:
        """``FAMILY/VARIANT``, what ``python -m vg3s weights download`` takes."""
        return f"{self.family}/{self.variant}"


def _dinov2(arch: str, reg: bool, params_m: float) -> Source:
    full = f"dinov2_{arch}14" + ("_reg4" if reg else "")
    return Source("dinov2", f"{arch}14" + ("_reg" if reg else ""),
                  f"https://dl.fbaipublicfiles.com/dinov2/dinov2_{arch}14/{full}_pretrain.pth",
                  "Apache-2.0", "https://github.com/facebookresearch/dinov2", int(params_m * 4e6))


#: the DINOv3 file names (the sha256 prefix is part of each name) and their gated Hugging Face repositories
_DINOV3 = {"vits16": "08c60483", "vits16plus": "4057cbaa", "vitb16": "73cec8be", "vitl16": "8aa4cbdd",
           "vitl16plus": "46503df0", "vith16plus": "7c1da9a5", "vit7b16": "a955f4ea"}
_DINOV3_PAGE = "https://ai.meta.com/resources/models-and-libraries/dinov3-downloads/"


def _dinov3(variant: str) -> Source:
    file = f"dinov3_{variant}_pretrain_lvd1689m-{_DINOV3[variant]}.pth"
    repo = f"facebook/dinov3-{variant}-pretrain-lvd1689m"
    note = (f"gated (DINOv3 License): accept it at {_DINOV3_PAGE} and pass the URL of {file} that Meta e-mails "
            f"(vfm.weights='https://...{file}?...'), or accept it at https://huggingface.co/{repo}, set HF_TOKEN "
            f"and use vfm.weights=hf://{repo}/model.safetensors")
    return Source("dinov3", variant, None, "DINOv3 License (gated)", _DINOV3_PAGE, note=note)


def _resnet(variant: str, file: str, params_m: float) -> Source:
    return Source("resnet101", variant, f"https://download.pytorch.org/models/{file}",
                  "BSD-3-Clause (torchvision, ImageNet-1k)", "https://pytorch.org/vision/stable/models.html",
                  int(params_m * 4e6))


_VGGT_PAGE = "https://huggingface.co/facebook/VGGT-1B"
#: every official checkpoint vg3s knows, by ``(family, variant)``
SOURCES: dict[tuple[str, str], Source] = {(s.family, s.variant): s for s in [
    Source("vggt", "vggt-1b", "hf://facebook/VGGT-1B/model.pt", "CC BY-NC 4.0 (non-commercial)", _VGGT_PAGE,
           int(1256.5e6 * 4),
           note="commercial use: the gated hf://facebook/VGGT-1B-Commercial/model.pt (VGGT License; accept it at "
                "https://huggingface.co/facebook/VGGT-1B-Commercial and set HF_TOKEN)"),
    Source("dggt", "dggt", "hf://xiaomi-research/dggt/model_latest_waymo.pt",
           "not stated for the weights (code: Apache-2.0)", "https://huggingface.co/xiaomi-research/dggt"),
    # the file name the official code loads (README: ckpt/dvgt1.pt); another name: hf://RainyNight/DVGT-1/NAME
    Source("dvgt", "dvgt-1", "hf://RainyNight/DVGT-1/dvgt1.pt",
           "not stated for DVGT-1's weights (code: Apache-2.0; built on DINOv3 and VGGT-1B)",
           "https://huggingface.co/RainyNight/DVGT-1", int(1.7e9 * 4)),
    *(_dinov2(arch, reg, p) for reg in (False, True)
      for arch, p in (("vits", 21), ("vitb", 86), ("vitl", 300), ("vitg", 1100))),
    *(_dinov3(v) for v in _DINOV3),
    _resnet("resnet18", "resnet18-f37072fd.pth", 11.7), _resnet("resnet34", "resnet34-b627a593.pth", 21.8),
    _resnet("resnet50", "resnet50-0676ba61.pth", 25.6), _resnet("resnet101", "resnet101-63fe2227.pth", 44.5),
    _resnet("resnet152", "resnet152-394f9c45.pth", 60.2),
]}


def sources(family: str | None = None) -> list[Source]:
    """The official sources, of one family or all."""
    return [s for s in SOURCES.values() if family is None or s.family == family]


def default_variant(family: str) -> str:
    """The config default ``vfm.variant`` of a built-in family (``vg3s.vfm.configs``)."""
    from vg3s.vfm import configs

    classes = {"vggt": configs.VGGTConfig, "dggt": configs.DGGTConfig, "dvgt": configs.DVGTConfig,
               "dinov2": configs.DINOv2Config, "dinov3": configs.DINOv3Config, "resnet101": configs.ResNetConfig}
    if family not in classes:
        raise ConfigError(f"no official weights for {family!r}; the families are: {', '.join(classes)}")
    return next(f.default for f in fields(classes[family]) if f.name == "variant")


def source_for(family: str, variant: str) -> Source:
    """The official source of ``family`` / ``variant``.

    Raises:
        ConfigError: no official checkpoint for that variant (lists those that exist), or none is public
            (DINOv3: says how to get it, with the licence page).
    """
    src = SOURCES.get((family, variant))
    if src is None:
        known = ", ".join(s.variant for s in sources(family)) or "none"
        raise ConfigError(f"vfm.weights=official: {family} variant {variant!r} has no official checkpoint (official "
                          f"variants: {known}); pick one with vfm.variant=..., or use vfm.weights=demo / a path")
    if src.uri is None:
        raise ConfigError(f"vfm.weights=official: the {family} {variant!r} weights are {src.note}")
    return src
