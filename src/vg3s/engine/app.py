"""The Hydra task: ``python -m vg3s +vfm=NAME +adapter=NAME``."""

from __future__ import annotations

import logging

from omegaconf import DictConfig, OmegaConf

from vg3s.registry import GROUPS, list_plugins

log = logging.getLogger("vg3s")

__all__ = ["run", "missing_selection_message"]


def missing_selection_message(cfg: DictConfig) -> str | None:
    """A how-to message when ``+vfm=`` or ``+adapter=`` is missing, else ``None``."""
    missing = [g for g in GROUPS if OmegaConf.select(cfg, g) is None]
    if not missing:
        return None
    lines = [f"choose {' and '.join('+' + g + '=NAME' for g in missing)}; for example:",
             "  python -m vg3s +vfm=vggt +adapter=hgfa", ""]
    for g in missing:
        names = sorted({p.name for p in list_plugins(g)})
        lines.append(f"available {g} plugins: {', '.join(names) or '(none)'}")
    lines.append("(`python -m vg3s plugins` shows their distributions and status)")
    return "\n".join(lines)


def run(cfg: DictConfig) -> float | None:
    """Entry point of the Hydra app."""
    msg = missing_selection_message(cfg)
    if msg is not None:
        print(msg)
        return None
    from vg3s.engine.build import build_adapter, build_vfm

    vfm = build_vfm(cfg.vfm)
    spec = vfm.spec(tuple(cfg.data.image_size))
    adapter = build_adapter(cfg.adapter, spec, cfg.model.dim)
    log.info("built %s (%d layers) -> %s", type(vfm).__name__, spec.num_layers, type(adapter).__name__)
    return None
