"""ResNet backbone of the GaussianFormer-2 baseline (Table 2, first row): a trainable VFM plugin.

GaussianFormer-2 (``config/prob/nuscenes_gs25600.py`` of huang-yh/GaussianFormer) feeds the four
ResNet-101 stage outputs C2..C5 (strides 4 / 8 / 16 / 32, widths 256 / 512 / 1024 / 2048) to an FPN
neck (:mod:`vg3s.adapters.fpn`). Here each stage output is one token layer ``[B, S, h_j * w_j, C_j]``
with its own grid and stride, so the FPN adapter sees the same four maps the reference neck does.

Followed from the reference: stem + stage 1 frozen (``frozen_stages=1``), BatchNorm kept in eval mode
(``norm_eval=True``) with its affine parameters frozen (``norm_cfg.requires_grad=False``), gradient
checkpointing per residual block (``with_cp=True``), RGB input normalised with the ImageNet mean / std
(the reference's ``[123.675, 116.28, 103.53] / [58.395, 57.12, 57.375]`` on 0..255 pixels is the same
map on [0, 1] pixels).

Deliberate differences, so that the usual torchvision ImageNet checkpoints load strictly:
torchvision ("pytorch") style blocks, i.e. the stride-2 sits on the 3x3 conv of a bottleneck (the
reference uses caffe style, stride on the first 1x1), and plain 3x3 convs in stages 3-4 (the reference
uses DCNv2 there and starts from the FCOS3D ``r101_dcn`` checkpoint, which needs mmcv's CUDA op).

Module names follow torchvision (``conv1``, ``bn1``, ``layer1..4.N.{conv1,bn1,conv2,bn2,conv3,bn3,
downsample.0,downsample.1}``); the classifier ``fc.*`` of a checkpoint is dropped on load.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from vg3s.interfaces import VFM, ContractError, VFMSpec, VFMTokens
from vg3s.vfm.base import IMAGENET_MEAN, IMAGENET_STD
from vg3s.vfm.hub import resolve_weights
from vg3s.vfm.loading import CheckpointLayout, check_strict, read_state_dict, select_state, warn_random_init
from vg3s.weights import RANDOM

__all__ = ["VARIANTS", "ResNetVariant", "BasicBlock", "Bottleneck", "ResNet", "build_resnet", "load_resnet_weights",
           "LAYOUT", "MEMORY_FORMATS"]

log = logging.getLogger(__name__)

#: norm layers that ``norm_eval`` / ``norm_requires_grad`` act on (SyncBN after a DDP conversion)
_NORMS = (nn.BatchNorm2d, nn.SyncBatchNorm)
#: ``vfm.memory_format`` values
MEMORY_FORMATS = ("auto", "channels_last", "contiguous")


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual (ResNet-18/34): ``[n, c_in, h, w] -> [n, width, h/s, w/s]``."""

    expansion = 1

    def __init__(self, in_ch: int, width: int, stride: int) -> None:
        super().__init__()
        out_ch = width * self.expansion
        self.conv1 = nn.Conv2d(in_ch, width, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_ch, out_ch, stride)

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (stride, torchvision style) -> 1x1 x4 with a residual (ResNet-50/101/152)."""

    expansion = 4

    def __init__(self, in_ch: int, width: int, stride: int) -> None:
        super().__init__()
        out_ch = width * self.expansion
        self.conv1 = nn.Conv2d(in_ch, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_ch, out_ch, stride)

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


def _shortcut(in_ch: int, out_ch: int, stride: int) -> nn.Sequential | None:
    """Projection shortcut (1x1 conv + BN, keys ``downsample.0`` / ``downsample.1``) when the shape changes."""
    if stride == 1 and in_ch == out_ch:
        return None
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))


@dataclass(frozen=True)
class ResNetVariant:
    """Block type, blocks per stage and stem width (stage ``i`` has ``width * 2**i`` block width)."""

    block: type[BasicBlock] | type[Bottleneck]
    depths: tuple[int, int, int, int]
    width: int = 64

    @property
    def stage_dims(self) -> tuple[int, int, int, int]:
        """Output channels of the four stages, e.g. ``(256, 512, 1024, 2048)`` for ResNet-101."""
        return tuple(self.width * 2**i * self.block.expansion for i in range(4))


VARIANTS: dict[str, ResNetVariant] = {
    "resnet18": ResNetVariant(BasicBlock, (2, 2, 2, 2)),
    "resnet34": ResNetVariant(BasicBlock, (3, 4, 6, 3)),
    "resnet50": ResNetVariant(Bottleneck, (3, 4, 6, 3)),
    "resnet101": ResNetVariant(Bottleneck, (3, 4, 23, 3)),
    "resnet152": ResNetVariant(Bottleneck, (3, 8, 36, 3)),
    # CPU demo: one basic block per stage, 16..128 channels
    "tiny": ResNetVariant(BasicBlock, (1, 1, 1, 1), width=16),
}


class ResNet(VFM):
    """ResNet returning its four stage outputs as token layers.

    ``images [B, T, S, 3, H, W]`` in [0, 1] -> :class:`VFMTokens` of the current frame with layers
    ``[B, S, (H/4)*(W/4), C_1] ... [B, S, (H/32)*(W/32), C_4]`` and strides ``(4, 8, 16, 32)``.

    Args:
        variant: a key of :data:`VARIANTS`.
        frozen: freeze the whole backbone (the base-class contract). Default ``False``: trainable.
        compute_dtype: ``float32`` (default) or ``bfloat16`` autocast.
        frozen_stages: ``-1`` trains everything; ``0`` freezes the stem (conv1, bn1); ``k >= 1`` also
            freezes ``layer1..layerk`` (no gradients, kept in eval mode). Reference: ``1``.
        norm_eval: keep every BatchNorm in eval mode during training, i.e. use the loaded running
            statistics (the reference trains one sample, i.e. 6 images, per GPU: too few for stable
            batch statistics).
        norm_requires_grad: train the BatchNorm affine weights / biases. Reference: ``False``.
        grad_checkpoint: recompute each residual block in the backward pass instead of storing its
            activations (the reference's ``with_cp``): less memory, about one extra forward of compute.
            With ``norm_eval=False`` the recomputation updates the BN running statistics a second time,
            as the reference does.
        memory_format: the convolutions' layout, ``channels_last`` (NHWC), ``contiguous`` (NCHW) or ``auto``:
            channels-last on CUDA (cuDNN's tensor-core convolutions are NHWC kernels; ``bench_gpu.py`` measures
            both), NCHW on the CPU, where neither wins everywhere (benchmarks/RESULTS.md, "VFMs"). Resolved
            for the CPU at construction and again when the model first runs on another device type; the
            results are the same either way (up to float rounding).
    """

    # Every conv / pool ceil-divides, so any size works (spec() uses the same ceil grids); multiples of 16
    # keep the sizes the ViT VFMs use (e.g. the demo's 112 x 224, where C5 is 4 x 7).
    patch_size = 16
    default_width = 1600
    stage_strides = (4, 8, 16, 32)

    def __init__(self, variant: str = "resnet101", frozen: bool = False, compute_dtype: str = "float32",
                 frozen_stages: int = 1, norm_eval: bool = True, norm_requires_grad: bool = False,
                 grad_checkpoint: bool = True, memory_format: str = "auto") -> None:
        super().__init__(frozen=frozen, compute_dtype=compute_dtype)
        if memory_format not in MEMORY_FORMATS:
            raise ContractError(f"vfm.memory_format must be one of {', '.join(MEMORY_FORMATS)}, got {memory_format!r}")
        if variant not in VARIANTS:
            raise ContractError(f"vfm.variant={variant!r} is not a ResNet variant; choose one of {sorted(VARIANTS)}")
        if not -1 <= frozen_stages <= 4:
            raise ContractError(f"vfm.frozen_stages must be in -1..4 (-1: none, 0: stem, k: stem + layer1..k), "
                                f"got {frozen_stages}")
        cfg = VARIANTS[variant]
        self.variant = variant
        self.num_layers = 4
        self.token_dims = cfg.stage_dims
        self.frozen_stages = frozen_stages
        self.norm_eval = norm_eval
        self.grad_checkpoint = grad_checkpoint
        self.requested_format = memory_format
        self._format_device: str | None = None
        self.memory_format = "contiguous"  # resolved by _follow_format

        self.conv1 = nn.Conv2d(3, cfg.width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(cfg.width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_ch = cfg.width
        for i, depth in enumerate(cfg.depths):
            width = cfg.width * 2**i
            blocks = [cfg.block(in_ch if b == 0 else width * cfg.block.expansion, width,
                                2 if (b == 0 and i > 0) else 1) for b in range(depth)]
            self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
            in_ch = width * cfg.block.expansion
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self._init_weights()

        for m in self._frozen_modules():
            m.requires_grad_(False)
        if not norm_requires_grad:
            for m in self.modules():
                if isinstance(m, _NORMS):
                    m.requires_grad_(False)
        self.train()  # puts frozen stages / BN into eval mode
        self.freeze_()
        self._follow_format(torch.device("cpu"))

    def _init_weights(self) -> None:
        # torchvision / mmseg initialisation: He (fan_out) convs, unit BN
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _follow_format(self, device: torch.device) -> None:
        """Resolve :attr:`memory_format` for ``device`` (once per device type) and lay the conv weights out in it.

        ``p.data`` is replaced in place, so an optimizer built before keeps the same parameters.
        """
        if device.type == self._format_device:
            return
        self._format_device = device.type
        fmt = self.requested_format
        if fmt == "auto":
            fmt = "channels_last" if device.type == "cuda" else "contiguous"
        self.memory_format = fmt
        layout = torch.channels_last if fmt == "channels_last" else torch.contiguous_format
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                m.weight.data = m.weight.data.contiguous(memory_format=layout)

    @property
    def stages(self) -> list[nn.Sequential]:
        return [self.layer1, self.layer2, self.layer3, self.layer4]

    def _frozen_modules(self) -> list[nn.Module]:
        if self.frozen_stages < 0:
            return []
        return [self.conv1, self.bn1, *self.stages[: self.frozen_stages]]

    def train(self, mode: bool = True) -> ResNet:
        super().train(mode)
        if self.training:
            for m in self._frozen_modules():
                m.eval()
            if self.norm_eval:
                for m in self.modules():
                    if isinstance(m, _NORMS):
                        m.eval()
        return self

    # -- geometry -------------------------------------------------------------------
    def preferred_image_size(self, native_size: tuple[int, int]) -> tuple[int, int]:
        """GaussianFormer-2's input: native width (resize 1.0), the top 4 % of rows cropped, a multiple of 32.

        nuScenes 900 x 1600 -> 864 x 1600, as the reference's ``ResizeCropFlipImage`` (36 rows cropped).
        """
        h, w = native_size
        return max(32, int(h * 0.96) // 32 * 32), max(32, w // 32 * 32)

    def spec(self, image_size: tuple[int, int]) -> VFMSpec:
        """Per-stage grids ``(H / s, W / s)`` for ``s = 4, 8, 16, 32`` (every conv is ceil-dividing)."""
        h, w = self.check_image_size(image_size)
        grids = tuple((-(-h // s), -(-w // s)) for s in self.stage_strides)
        return VFMSpec(4, tuple(self.token_dims), grids, self.stage_strides, (h, w))

    # -- forward --------------------------------------------------------------------
    def forward_tokens(self, images: Tensor) -> VFMTokens:
        """``images [B, T, S, 3, H, W]`` -> stage outputs of frame ``T - 1`` as ``[B, S, h_j * w_j, C_j]``."""
        b, _, s = images.shape[:3]
        x = images[:, -1].flatten(0, 1)  # [B*S, 3, H, W]
        self._follow_format(x.device)
        if self.memory_format == "channels_last":  # the stage outputs stay NHWC: [N, h*w, C] tokens without a copy
            x = x.contiguous(memory_format=torch.channels_last)
        x = (x - self.mean) / self.std
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        layers, grids = [], []
        for stage in self.stages:
            x = self._run_stage(stage, x)
            c, h, w = x.shape[1:]
            layers.append(x.flatten(2).transpose(1, 2).reshape(b, s, h * w, c))
            grids.append((h, w))
        return VFMTokens(layers, grids, list(self.stage_strides), tuple(images.shape[-2:]))

    def _run_stage(self, stage: nn.Sequential, x: Tensor) -> Tensor:
        for block in stage:
            trainable = any(p.requires_grad for p in block.parameters())
            if self.grad_checkpoint and trainable and torch.is_grad_enabled():
                x = checkpoint(block, x, use_reentrant=False)
            else:
                x = block(x)
        return x


# --------------------------------------------------------------------------- checkpoints
#: torchvision ImageNet files hold the backbone at top level plus the classifier ``fc.*`` we drop
LAYOUT = CheckpointLayout("ResNet", prefix="", dropped=("fc.",), files="torchvision resnetXX-*.pth")


def load_resnet_weights(model: ResNet, path: str | Path) -> dict[str, int]:
    """Load a torchvision-layout ResNet checkpoint into ``model`` with strict key and shape matching.

    The classifier (``fc.*``) is dropped on purpose and counted in the log. BatchNorm
    ``num_batches_tracked`` counters may be absent (torchvision's older files predate them; they do not
    affect the forward) and are then kept at the model's value. Any other missing key, unexpected key or
    shape mismatch raises a :class:`~vg3s.vfm.loading.CheckpointMismatchError` listing them.

    Returns:
        the dropped-key counts per prefix, e.g. ``{"fc.": 2}``.
    """
    state, dropped, names = select_state(read_state_dict(path), LAYOUT)
    for k, v in model.state_dict().items():
        if k.endswith("num_batches_tracked"):
            state.setdefault(k, v)
    where = f"ResNet checkpoint {path} for variant {model.variant!r}"
    # the strict check of load_weights, which we cannot call directly: it reads the file and has no
    # notion of optional keys
    check_strict(model, state, where, names)
    model.load_state_dict(state, strict=True)
    log.info("%s: loaded %d tensors; dropped %d classifier tensors (fc.*)", where, len(state), sum(dropped.values()))
    return dropped


def build_resnet(variant: str = "resnet101", weights: str | None = None, frozen: bool = False,
                 compute_dtype: str = "float32", frozen_stages: int = 1, norm_eval: bool = True,
                 norm_requires_grad: bool = False, grad_checkpoint: bool = True,
                 memory_format: str = "auto") -> ResNet:
    """Builder named by :class:`vg3s.vfm.configs.ResNetConfig`; see :class:`ResNet` for the arguments."""
    model = ResNet(variant, frozen=frozen, compute_dtype=compute_dtype, frozen_stages=frozen_stages,
                   norm_eval=norm_eval, norm_requires_grad=norm_requires_grad, grad_checkpoint=grad_checkpoint,
                   memory_format=memory_format)
    if weights is None:
        warn_random_init(LAYOUT.family, variant, LAYOUT.files)
    elif weights != RANDOM:  # official / hf:// / https:// are downloaded (once) and verified first
        load_resnet_weights(model, resolve_weights(weights, "resnet101", variant))
    return model
