"""Build pipeline components from composed configs."""

from __future__ import annotations

from typing import Any

from hydra.utils import instantiate
from omegaconf import DictConfig

from vg3s.interfaces import VFM, Adapter, ContractError, VFMSpec

__all__ = ["build_vfm", "build_adapter"]


def _instantiate(node: DictConfig | dict, **kwargs: Any) -> Any:
    # _convert_="all": torch modules want plain lists / dicts, not ListConfig
    return instantiate(node, _convert_="all", **kwargs)


def build_vfm(cfg: DictConfig | dict) -> VFM:
    """Instantiate the VFM plugin described by ``cfg`` (a ``vfm`` node)."""
    vfm = _instantiate(cfg)
    if not isinstance(vfm, VFM):
        raise ContractError(f"vfm builder {cfg['_target_']} returned {type(vfm).__name__}, not a vg3s.interfaces.VFM")
    return vfm


def build_adapter(cfg: DictConfig | dict, spec: VFMSpec, out_dim: int) -> Adapter:
    """Instantiate the adapter plugin described by ``cfg`` for a VFM with ``spec``."""
    adapter = _instantiate(cfg, spec=spec, out_dim=out_dim)
    if not isinstance(adapter, Adapter):
        raise ContractError(f"adapter builder {cfg['_target_']} returned {type(adapter).__name__}, "
                            "not a vg3s.interfaces.Adapter")
    return adapter
