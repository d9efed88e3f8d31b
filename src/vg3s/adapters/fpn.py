"""FPN neck of GaussianFormer-2's image path, as an adapter: ResNet stage maps -> feature pyramid.

Semantics of mmdet / mmseg ``FPN`` with GaussianFormer-2's settings (``config/_base_/model.py`` +
``config/prob/nuscenes_gs25600.py`` of huang-yh/GaussianFormer): ``in_channels=[256, 512, 1024, 2048]``,
``start_level=1``, ``out_channels=128`` (our ``out_dim``), ``num_outs=4``, ``add_extra_convs='on_output'``,
``relu_before_extra_convs=True``, no norm / activation in the convs, nearest-neighbour top-down
upsampling, Xavier-uniform conv init. With a ResNet the pyramid has strides 8 / 16 / 32 / 64.

Computation, for the used layers ``i = start_level .. N-1`` (finest first):

* lateral ``l_i = conv1x1(C_i)``; top-down ``l_{i-1} += nearest_resize(l_i, size of l_{i-1})``;
* output ``P_i = conv3x3(l_i)``;
* ``num_outs - (N - start_level)`` extra levels by stride-2 3x3 convs, the first one on ``P_last``
  (``on_output``), the last backbone map (``on_input``) or the last lateral (``on_lateral``), the next ones
  on the previous extra level (after a ReLU when ``relu_before_extra_convs``); with ``"none"`` the extra
  levels are stride-2 subsamplings of the previous level (mmdet's ``max_pool2d(x, 1, stride=2)``).

Module names follow mmdet (``lateral_convs.N.conv``, ``fpn_convs.N.conv``; the extra convs continue the
``fpn_convs`` list) so an mmdet neck checkpoint maps key-for-key.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.interfaces import Adapter, ContractError, FeaturePyramid, PyramidSpec, VFMSpec, VFMTokens

__all__ = ["EXTRA_SOURCES", "ConvModule", "FPN", "build_fpn"]

#: where the first extra level comes from; "none" subsamples instead of convolving
EXTRA_SOURCES = ("on_input", "on_lateral", "on_output", "none")


class ConvModule(nn.Module):
    """A bare conv wrapped as ``.conv`` so parameter names match mmcv's ``ConvModule`` (no norm / act)."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, kernel, stride, kernel // 2)
        nn.init.xavier_uniform_(self.conv.weight)
        nn.init.zeros_(self.conv.bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


class FPN(Adapter):
    """Feature pyramid over VFM layers ``start_level .. N-1``: ``VFMTokens -> K = num_outs`` levels.

    Input layers ``[B, S, h_j * w_j, D_j]`` (finest first), output levels ``[B, S, out_dim, h_k, w_k]``.

    Args:
        spec: the VFM's token layout (needs strides that do not decrease with the layer index).
        out_dim: channels of every level (GaussianFormer-2: 128).
        start_level: first VFM layer used (GaussianFormer-2: 1, i.e. skip C2).
        num_outs: pyramid levels, at least ``N - start_level``; the surplus are extra levels.
        add_extra_convs: one of :data:`EXTRA_SOURCES`.
        relu_before_extra_convs: ReLU before the second and later extra convs.
    """

    def __init__(self, spec: VFMSpec, out_dim: int, start_level: int = 1, num_outs: int = 4,
                 add_extra_convs: str = "on_output", relu_before_extra_convs: bool = True) -> None:
        super().__init__(spec, out_dim)
        n = spec.num_layers
        if out_dim < 1:
            raise ContractError(f"fpn: out_dim must be >= 1, got {out_dim}")
        if not 0 <= start_level < n:
            raise ContractError(f"adapter.start_level={start_level} is out of range for a VFM with {n} layers; "
                                f"use 0..{n - 1}")
        used = n - start_level
        if num_outs < used:
            raise ContractError(f"adapter.num_outs={num_outs} is smaller than the {used} VFM layers used from "
                                f"start_level={start_level}; set adapter.num_outs>={used} or raise adapter.start_level")
        if add_extra_convs not in EXTRA_SOURCES:
            raise ContractError(f"adapter.add_extra_convs={add_extra_convs!r} is not one of {EXTRA_SOURCES}")
        strides = spec.strides[start_level:]
        if any(a > b for a, b in zip(strides, strides[1:])):
            raise ContractError(f"fpn needs VFM layers ordered finest first, but layers {start_level}..{n - 1} "
                                f"have strides {strides}; use a multi-scale (CNN) VFM such as resnet101")
        self.start_level = start_level
        self.num_outs = num_outs
        self.add_extra_convs = add_extra_convs
        self.relu_before_extra_convs = relu_before_extra_convs

        dims = spec.token_dims
        self.lateral_convs = nn.ModuleList(ConvModule(dims[j], out_dim, 1) for j in range(start_level, n))
        self.fpn_convs = nn.ModuleList(ConvModule(out_dim, out_dim, 3) for _ in range(used))
        if add_extra_convs != "none":
            for k in range(num_outs - used):
                in_ch = dims[-1] if (k == 0 and add_extra_convs == "on_input") else out_dim
                self.fpn_convs.append(ConvModule(in_ch, out_dim, 3, stride=2))
        # extra levels are stride-2 steps above the coarsest used layer
        self.strides = [float(s) for s in strides] + [float(strides[-1] * 2 ** (k + 1)) for k in range(num_outs - used)]

    @property
    def pyramid(self) -> PyramidSpec:
        return PyramidSpec(tuple(self.strides), self.out_dim)

    def forward(self, tokens: VFMTokens) -> FeaturePyramid:
        """``tokens.layers[j] [B, S, h_j * w_j, D_j]`` -> levels ``[B, S, out_dim, h_k, w_k]``, finest first."""
        b, s = tokens.layers[0].shape[:2]
        inputs = [tokens.grid_maps(j).flatten(0, 1) for j in range(self.start_level, self.in_spec.num_layers)]
        laterals = [conv(x) for conv, x in zip(self.lateral_convs, inputs)]
        for i in range(len(laterals) - 1, 0, -1):
            # resize to the finer map's size (not a fixed x2) so odd grids line up, as mmdet does
            laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:],
                                                              mode="nearest")
        outs = [conv(x) for conv, x in zip(self.fpn_convs, laterals)]
        used = len(outs)
        if self.add_extra_convs == "none":
            for _ in range(self.num_outs - used):
                outs.append(outs[-1][..., ::2, ::2])
        elif self.num_outs > used:
            source = {"on_input": inputs[-1], "on_lateral": laterals[-1], "on_output": outs[-1]}[self.add_extra_convs]
            outs.append(self.fpn_convs[used](source))
            for k in range(used + 1, self.num_outs):
                x = F.relu(outs[-1]) if self.relu_before_extra_convs else outs[-1]
                outs.append(self.fpn_convs[k](x))
        return FeaturePyramid([x.unflatten(0, (b, s)) for x in outs], list(self.strides))


def build_fpn(spec: VFMSpec, out_dim: int, start_level: int = 1, num_outs: int = 4,
              add_extra_convs: str = "on_output", relu_before_extra_convs: bool = True) -> FPN:
    """Builder named by :class:`vg3s.adapters.configs.FPNConfig`; see :class:`FPN` for the arguments."""
    return FPN(spec, out_dim, start_level=start_level, num_outs=num_outs, add_extra_convs=add_extra_convs,
               relu_before_extra_convs=relu_before_extra_convs)
