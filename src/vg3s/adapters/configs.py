"""Config dataclasses of the built-in adapter plugins (torch-free; named by entry points).

Defaults are the paper's settings; ``presets["demo"]`` holds the CPU-sized settings that
``preset=demo`` substitutes. Builders are called as ``build(spec=VFMSpec, out_dim=D, **fields)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from vg3s.registry.schema import Node


@dataclass
class HGFAConfig(Node):
    """Hierarchical Geometric Feature Adapter (GATF -> TATR -> LSFP), paper section III-D.

    Per-group lists (``rho``, ``hidden_dims``, ``taus``) are ``None`` by default: they are then
    derived from the ``*_schedule`` lists by the depth rule of :mod:`vg3s.adapters.plan` --
    group ``k`` of ``K`` takes entry ``floor(P * (2k + 1) / (2K))`` of a ``P``-entry schedule, the
    schedule entry whose share of the VFM depth contains the group's centre. The schedules are
    the paper's K = 4 lists, so ``groups=4`` gives exactly the paper's settings and
    ``adapter.groups=3`` works without further overrides. An explicit list must have ``groups``
    entries and wins over the schedule.

    Attributes:
        groups: ``K``; must divide the VFM depth ``N`` (``M = N / K`` layers per group).
        rho / rho_schedule: TATR expansion ratios (hidden width ``rho_k * D_V``).
        hidden_dims / hidden_dims_schedule: LSFP widths ``D^H_k`` (multiples of 4, for the 2D sin-cos embedding).
        taus / taus_schedule: LSFP scale factors, each a whole number ``n`` or ``1/n``, non-increasing.
        gatf / tatr / lsfp: ablation switches (Table 4): ``False`` gives uniform layer weights,
            an identity, or bilinear resampling plus a linear projection respectively.
        gatf_hidden_ratio: GATF score-MLP hidden width as a fraction of ``D_V`` (paper silent).
        se_reduction: squeeze-and-excitation reduction ``r`` (SENet's 16; paper silent).
        dw_kernel: LSFP depth-wise kernel size (paper silent; 3 as in MobileNet / EfficientNet blocks).
        dropout: TATR FFN dropout.
    """

    _target_: str = "vg3s.adapters.hgfa.build_hgfa"
    groups: int = 4
    rho: list[float] | None = None
    hidden_dims: list[int] | None = None
    taus: list[float] | None = None
    rho_schedule: list[float] = field(default_factory=lambda: [4.0, 3.0, 2.0, 1.5])
    hidden_dims_schedule: list[int] = field(default_factory=lambda: [768, 512, 384, 256])
    taus_schedule: list[float] = field(default_factory=lambda: [4.0, 2.0, 1.0, 0.5])
    gatf: bool = True
    tatr: bool = True
    lsfp: bool = True
    gatf_hidden_ratio: float = 0.25
    se_reduction: int = 16
    dw_kernel: int = 3
    dropout: float = 0.1
    presets: ClassVar[dict[str, dict[str, Any]]] = {"demo": {"hidden_dims_schedule": [96, 64, 48, 32]}}

    def problems(self) -> list[str]:
        """The rules that need no VFM spec (those that do, e.g. ``groups`` dividing its depth, are
        :func:`vg3s.adapters.plan.plan_hgfa`'s)."""
        out = [f"{name}: must be true or false, got {flag!r}"
               for name, flag in (("gatf", self.gatf), ("tatr", self.tatr), ("lsfp", self.lsfp))
               if not isinstance(flag, bool)]
        if not (isinstance(self.dropout, (int, float)) and 0.0 <= self.dropout < 1.0):
            out.append(f"dropout: must be in [0, 1), got {self.dropout!r}")
        if not (isinstance(self.gatf_hidden_ratio, (int, float)) and self.gatf_hidden_ratio > 0):
            out.append(f"gatf_hidden_ratio: must be > 0 (GATF MLP hidden width = ratio * D_V), got "
                       f"{self.gatf_hidden_ratio!r}")
        if not (isinstance(self.se_reduction, int) and self.se_reduction >= 1):
            out.append(f"se_reduction: must be a positive integer (SENet uses 16), got {self.se_reduction!r}")
        if not (isinstance(self.dw_kernel, int) and self.dw_kernel >= 1 and self.dw_kernel % 2 == 1):
            out.append("dw_kernel: must be a positive odd integer so the depth-wise conv keeps the grid size, got "
                       f"{self.dw_kernel!r}")
        return out


@dataclass
class DPTConfig(Node):
    """VGGT-style DPT reassembly + RefineNet fusion (the paper's "w/o HGFA" row, Table 3).

    Attributes:
        features: RefineNet width (VGGT: 256).
        out_channels: per-layer projection widths before the x4 / x2 / x1 / x0.5 resize layers
            (4 entries, multiples of 4 for the sin-cos embedding).
        layers: the 4 VFM layers read (0-based); ``None`` scales VGGT's ``[4, 11, 17, 23]`` to the
            VFM depth ``N`` as ``round(i * (N - 1) / 23)``.
    """

    _target_: str = "vg3s.adapters.dpt.build_dpt"
    features: int = 256
    out_channels: list[int] = field(default_factory=lambda: [256, 512, 1024, 1024])
    layers: list[int] | None = None
    presets: ClassVar[dict[str, dict[str, Any]]] = {"demo": {"features": 32, "out_channels": [32, 64, 96, 96]}}


@dataclass
class FPNConfig(Node):
    """GaussianFormer-2's FPN neck for the ResNet baseline (last three stages, 4 outputs, strides 8..64).

    Attributes:
        start_level: first VFM layer used (1 skips the stride-4 C2 map).
        num_outs: pyramid levels; those beyond the used layers are extra stride-2 levels.
        add_extra_convs: source of the first extra level: ``on_output`` (reference), ``on_input``,
            ``on_lateral``, or ``none`` (stride-2 subsampling instead of convs).
        relu_before_extra_convs: ReLU before the second and later extra convs (reference: True).
    """

    _target_: str = "vg3s.adapters.fpn.build_fpn"
    start_level: int = 1
    num_outs: int = 4
    add_extra_convs: str = "on_output"
    relu_before_extra_convs: bool = True
    presets: ClassVar[dict[str, dict[str, Any]]] = {}
