"""HGFA's per-group settings: the schedule rule for any ``K`` and the validated build plan.

The schedule rule
-----------------
The paper gives ``rho``, ``D^H`` and ``tau`` only for ``K = 4`` (Implementation Details) but
Table 5 also trains ``K = 1, 3, 6``. We read each ``P``-entry list as a step function of depth:
entry ``p`` covers the ``p``-th ``1/P`` of the VFM layers. Group ``k`` (0-based) of ``K`` covers
layers ``[k N/K, (k+1) N/K)``, with centre at depth fraction ``(2k + 1) / (2K)``, and takes the
entry whose share contains that centre::

    derive(schedule, K)[k] = schedule[floor(P * (2k + 1) / (2K))]

At ``K = P`` this is the identity, so the paper's lists come back unchanged at ``K = 4``.
With the paper's lists (``P = 4``)::

    K = 1: rho [2]                 D^H [384]                    tau [1]
    K = 2: rho [3, 1.5]            D^H [512, 256]               tau [2, 0.5]
    K = 3: rho [4, 2, 1.5]         D^H [768, 384, 256]          tau [4, 1, 0.5]
    K = 4: rho [4, 3, 2, 1.5]      D^H [768, 512, 384, 256]     tau [4, 2, 1, 0.5]
    K = 6: rho [4, 3, 3, 2, 1.5, 1.5]  D^H [768, 512, 512, 384, 256, 256]  tau [4, 2, 2, 1, 0.5, 0.5]

One rule serves all three lists, keeps every derived ``tau`` a valid resampling factor (it is
always one of the schedule's entries) and keeps shallow groups wide and fine, deep groups
narrow and coarse, as the paper motivates. The same rule maps the demo scale's
``hidden_dims_schedule`` to any ``K``. An explicit per-group list (``adapter.rho=[...]``) must
have ``K`` entries and is used as given.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from .configs import HGFAConfig
from .resample import scaled_size, tau_error
from .validation import Problems

if TYPE_CHECKING:
    from vg3s.interfaces import VFMSpec

__all__ = ["derive", "HGFAPlan", "plan_hgfa"]


def derive(schedule: list[Any], groups: int) -> list[Any]:
    """The per-group values for ``groups`` groups from a schedule (see the module docstring)."""
    p = len(schedule)
    return [schedule[(p * (2 * k + 1)) // (2 * groups)] for k in range(groups)]


@dataclass(frozen=True)
class HGFAPlan:
    """Everything an :class:`~vg3s.adapters.hgfa.HGFA` is built from, validated and resolved.

    Attributes:
        groups / layers_per_group: ``K`` and ``M = N / K``.
        dim: ``D_V``, the VFM token width; grid: the patch grid ``(h, w)``; stride: pixels per token;
        aspect: image ``W / H`` (for the position embedding).
        out_dim: ``D``.
        rho / tatr_hidden: TATR ratios and hidden widths ``round(rho_k * D_V)``.
        hidden_dims / taus: LSFP widths ``D^H_k`` and scale factors ``tau_k``.
        level_grids / level_strides: output grid and stride (input pixels) of each pyramid level.
        gatf_hidden / se_hidden: GATF score-MLP and SE bottleneck widths.
    """

    groups: int
    layers_per_group: int
    dim: int
    grid: tuple[int, int]
    stride: float
    aspect: float
    out_dim: int
    rho: tuple[float, ...]
    tatr_hidden: tuple[int, ...]
    hidden_dims: tuple[int, ...]
    taus: tuple[float, ...]
    level_grids: tuple[tuple[int, int], ...]
    level_strides: tuple[float, ...]
    gatf: bool
    tatr: bool
    lsfp: bool
    gatf_hidden: int
    se_hidden: int
    dw_kernel: int
    dropout: float


def _per_group(p: Problems, name: str, explicit: list[Any] | None, schedule: list[Any], groups: int,
               value_error: Any) -> list[Any] | None:
    """Resolve one per-group list (explicit, or derived from its schedule), recording every problem."""
    if explicit is not None:
        values, key = list(explicit), name
        if not p.require(len(values) == groups, name,
                         f"has {len(values)} entries {values} but adapter.groups={groups}; give {groups} "
                         f"entries (one per group) or null to derive them from adapter.{name}_schedule"):
            return None
    else:
        values, key = list(schedule), f"{name}_schedule"
        paper = getattr(HGFAConfig(), key)
        if not p.require(len(values) > 0, key, f"is empty; give at least one entry (the paper's: {paper})"):
            return None
    ok = True
    for i, v in enumerate(values):
        err = value_error(v)
        if err:
            p.add(f"{key}[{i}]", err)
            ok = False
    if not ok or groups < 1:
        return None
    return values if explicit is not None else derive(values, groups)


def plan_hgfa(spec: VFMSpec, out_dim: int, fields: dict[str, Any]) -> HGFAPlan:
    """Validate HGFA config ``fields`` (``HGFAConfig`` field names; missing ones take the defaults)
    against a VFM spec, and resolve the per-group lists.

    Raises:
        vg3s.errors.ConfigError: one line per problem (unknown keys included), each naming ``adapter.<key>``
            and the fix.
    """
    p = Problems("hgfa")
    cfg = p.config(HGFAConfig, fields)
    groups = cfg.groups
    n = spec.num_layers
    dims, grids = set(spec.token_dims), set(map(tuple, spec.grids))
    p.require(len(dims) == 1 and len(grids) == 1 and len(set(spec.strides)) == 1, None,
              f"hgfa needs every VFM layer to share one width and patch grid (ViT-style), got widths "
              f"{sorted(dims)} and grids {sorted(grids)}; use adapter=fpn for CNN backbones")
    dim = spec.token_dims[0]
    grid = tuple(spec.grids[0])

    if p.require(isinstance(groups, int) and groups >= 1, "groups", f"must be a positive integer, got {groups!r}"):
        divisors = [d for d in range(1, n + 1) if n % d == 0]
        p.require(n % groups == 0, "groups",
                  f"groups={groups} does not divide the VFM's {n} layers into equal groups of M = N / K "
                  f"consecutive layers; use one of {divisors}")
    k = groups if isinstance(groups, int) and groups >= 1 else 0

    def rho_error(v: Any) -> str | None:
        if not (isinstance(v, (int, float)) and v > 0 and round(v * dim) >= 1):
            return f"expansion ratio {v!r} must be > 0 (hidden width rho * D_V = rho * {dim} >= 1)"
        return None

    def hidden_error(v: Any) -> str | None:
        if not (isinstance(v, int) and v > 0 and v % 4 == 0):
            return (f"width {v!r} must be a positive multiple of 4 (the 2D sin-cos embedding splits it in "
                    f"sin / cos halves per axis); e.g. {max(4, 4 * round(v / 4)) if isinstance(v, int) else 256}")
        return None

    rho_v = _per_group(p, "rho", cfg.rho, cfg.rho_schedule, k, rho_error)
    hid_v = _per_group(p, "hidden_dims", cfg.hidden_dims, cfg.hidden_dims_schedule, k, hidden_error)
    tau_v = _per_group(p, "taus", cfg.taus, cfg.taus_schedule, k, lambda v: tau_error(v, grid))
    if tau_v is not None:
        p.require(all(a >= b for a, b in zip(tau_v, tau_v[1:])), "taus" if cfg.taus is not None else "taus_schedule",
                  f"scale factors {tau_v} must be non-increasing (the pyramid runs finest first, shallow "
                  f"groups at the finest scale); sort them, e.g. {sorted(tau_v, reverse=True)}")

    for problem in cfg.problems():  # the rules that need no VFM (composition checks them too)
        p.add(None, f"adapter.{problem}")
    p.require(isinstance(out_dim, int) and out_dim >= 1, None,
              f"the decoder width D (model.dim) must be a positive integer, got {out_dim!r}")
    p.raise_if_any()
    assert rho_v is not None and hid_v is not None and tau_v is not None  # guaranteed once no problems

    stride = float(spec.strides[0])
    return HGFAPlan(
        groups=k, layers_per_group=n // k, dim=dim, grid=grid, stride=stride,
        aspect=spec.image_size[1] / spec.image_size[0], out_dim=out_dim,
        rho=tuple(float(r) for r in rho_v), tatr_hidden=tuple(int(round(r * dim)) for r in rho_v),
        hidden_dims=tuple(int(h) for h in hid_v), taus=tuple(float(t) for t in tau_v),
        level_grids=tuple(scaled_size(grid, t) for t in tau_v), level_strides=tuple(stride / t for t in tau_v),
        gatf=cfg.gatf, tatr=cfg.tatr, lsfp=cfg.lsfp, gatf_hidden=max(1, round(cfg.gatf_hidden_ratio * dim)),
        se_hidden=max(1, dim // cfg.se_reduction), dw_kernel=cfg.dw_kernel, dropout=float(cfg.dropout))
