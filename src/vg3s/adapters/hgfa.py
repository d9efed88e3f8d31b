"""HGFA, the Hierarchical Geometric Feature Adapter (paper section III-D): GATF -> TATR -> LSFP.

The ``N`` VFM layers are split into ``K`` groups of ``M = N / K`` consecutive layers. Group ``k``
is fused into one token map (GATF, :mod:`~vg3s.adapters.gatf`), refined (TATR,
:mod:`~vg3s.adapters.tatr`) and restructured into pyramid level ``k`` at scale ``tau_k`` and width
``D`` (LSFP, :mod:`~vg3s.adapters.lsfp`). Shallow groups give the fine levels, so the pyramid is
finest first. Per-group settings for any ``K`` come from :mod:`~vg3s.adapters.plan`.

Ablations (Table 4) are switches on the same module, each replacing exactly one submodule list:
``gatf=False`` -> uniform layer weights in ``self.gatf``; ``tatr=False`` -> identities in
``self.tatr``; ``lsfp=False`` -> bilinear resampling + a linear projection in ``self.lsfp``.

Config: :class:`vg3s.adapters.configs.HGFAConfig`.
"""

from __future__ import annotations

import warnings
from typing import Any

from torch import Tensor, nn

from vg3s.interfaces import Adapter, FeaturePyramid, PyramidSpec, VFMSpec, VFMTokens

from .gatf import GroupFusion
from .lsfp import InterpolatedProjection, LSFPLevel
from .plan import HGFAPlan, plan_hgfa
from .tatr import TokenRefiner

__all__ = ["HGFA", "build_hgfa"]


class HGFA(Adapter):
    """``VFMTokens`` (``N`` layers ``[B, S, L, D_V]``) -> ``K``-level :class:`FeaturePyramid` ``[B, S, D, h_k, w_k]``.

    Built by :func:`build_hgfa` from a validated :class:`~vg3s.adapters.plan.HGFAPlan`.
    """

    def __init__(self, spec: VFMSpec, out_dim: int, plan: HGFAPlan) -> None:
        super().__init__(spec, out_dim)
        self.plan = plan
        k_range = range(plan.groups)
        self.gatf = nn.ModuleList(GroupFusion(plan.dim, plan.gatf_hidden, adaptive=plan.gatf) for _ in k_range)
        self.tatr = nn.ModuleList(TokenRefiner(plan.dim, plan.tatr_hidden[k], plan.dropout) if plan.tatr
                                  else nn.Identity() for k in k_range)
        self.lsfp = nn.ModuleList(
            LSFPLevel(plan.dim, plan.hidden_dims[k], out_dim, plan.taus[k], plan.grid, plan.aspect,
                      plan.dw_kernel, plan.se_hidden) if plan.lsfp
            else InterpolatedProjection(plan.dim, out_dim, plan.taus[k], plan.grid) for k in k_range)

    @property
    def pyramid(self) -> PyramidSpec:
        return PyramidSpec(tuple(self.plan.level_strides), self.out_dim)

    def _group(self, tokens: VFMTokens, k: int) -> list[Tensor]:
        """The ``M`` layers of group ``k`` (eq. 3's ``G_k``), each ``[B, S, L, D_V]``."""
        m = self.plan.layers_per_group
        return list(tokens.layers[k * m:(k + 1) * m])

    def forward(self, tokens: VFMTokens) -> FeaturePyramid:
        b, s = tokens.layers[0].shape[:2]
        h, w = self.plan.grid
        levels = []
        for k in range(self.plan.groups):
            t = self.tatr[k](self.gatf[k](self._group(tokens, k)))  # [B, S, L, D_V]
            # [B*S, D_V, h, w] as a channels-last view (no copy): the 1x1 convs run on it directly
            f = self.lsfp[k](t.reshape(b * s, h, w, -1).permute(0, 3, 1, 2))
            # [B, S, D, h_k, w_k], left in the convs' channels-last memory: the decoder's sampling kernel reads
            # channels-last maps, so making it contiguous here cost a transpose each way per level and pass
            levels.append(f.unflatten(0, (b, s)))
        return FeaturePyramid(levels, list(self.plan.level_strides))

    def fusion_weights(self, tokens: VFMTokens) -> list[Tensor]:
        """GATF layer weights per group, ``K`` tensors ``[B, S, M, L]`` (for analysis; sum 1 over ``M``)."""
        self.check_tokens(tokens)
        return [self.gatf[k].weights(self._group(tokens, k)) for k in range(self.plan.groups)]


def build_hgfa(spec: VFMSpec, out_dim: int, **fields: Any) -> HGFA:
    """Build HGFA for ``spec`` with decoder width ``out_dim``; ``fields`` are ``HGFAConfig`` fields.

    Missing fields take the ``HGFAConfig`` defaults (the paper's settings). Raises
    :class:`~vg3s.errors.ConfigError` listing every invalid or unknown field.
    """
    plan = plan_hgfa(spec, out_dim, fields)
    if plan.gatf and plan.layers_per_group == 1:
        warnings.warn(f"hgfa: adapter.groups={plan.groups} on a {spec.num_layers}-layer VFM leaves one layer per "
                      "group, so GATF has nothing to fuse (its softmax weight is always 1 and its MLP gets no "
                      "gradient); use fewer groups or a deeper VFM variant", UserWarning, stacklevel=2)
    return HGFA(spec, out_dim, plan)
