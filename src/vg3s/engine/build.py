"""Build pipeline components from composed configs."""

from __future__ import annotations

import logging
import time
from typing import Any

from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torch import nn

from vg3s.data import build_datasets as _build_datasets
from vg3s.data.configs import to_data_config
from vg3s.data.labels import LabelSpec
from vg3s.engine.model import OccupancyModel
from vg3s.errors import VG3SError
from vg3s.interfaces import VFM, Adapter, ContractError, PyramidSpec, VFMSpec, VoxelGrid
from vg3s.vfm.token_cache import CachedVFM, TokenCache

__all__ = ["build_vfm", "build_adapter", "build_grid", "resolve_image_size", "build_head", "build_model",
           "build_datasets", "config_diff", "resolved_yaml", "MODEL_KEYS"]

log = logging.getLogger("vg3s")

#: config nodes that determine the checkpoint's tensors (compared when a checkpoint does not fit)
MODEL_KEYS = ("vfm", "adapter", "decoder", "model", "data.grid", "data.image_size")


def _instantiate(node: DictConfig | dict, **kwargs: Any) -> Any:
    """Hydra's ``instantiate`` that lets vg3s's own errors through as they are.

    Hydra wraps an exception raised inside the target in an ``InstantiationException`` whose text is the
    ``repr`` of the original (one line with literal ``\\n``); the user should see vg3s's message, so a
    :class:`~vg3s.errors.VG3SError` cause is re-raised itself.
    """
    try:
        # _convert_="all": torch modules want plain lists / dicts, not ListConfig
        return instantiate(node, _convert_="all", **kwargs)
    except InstantiationException as e:
        if isinstance(e.__cause__, VG3SError):
            raise e.__cause__ from None
        raise


def build_vfm(cfg: DictConfig | dict) -> VFM:
    """Instantiate the VFM plugin described by ``cfg`` (a ``vfm`` node)."""
    vfm = _instantiate(cfg)
    if not isinstance(vfm, VFM):
        raise ContractError(f"vfm builder {cfg['_target_']} returned {type(vfm).__name__}, not a vg3s.interfaces.VFM")
    return vfm


def build_adapter(cfg: DictConfig | dict, spec: VFMSpec, out_dim: int) -> Adapter:
    """Instantiate the adapter plugin described by ``cfg`` for a VFM with ``spec``."""
    # partial first: instantiate() would turn the VFMSpec kwarg into an OmegaConf node (it cannot hold tuples)
    adapter = _instantiate(cfg, _partial_=True)(spec=spec, out_dim=out_dim)
    if not isinstance(adapter, Adapter):
        raise ContractError(f"adapter builder {cfg['_target_']} returned {type(adapter).__name__}, "
                            "not a vg3s.interfaces.Adapter")
    return adapter


def build_grid(cfg: DictConfig) -> VoxelGrid:
    """The label grid of ``cfg.data.grid``."""
    g = cfg.data.grid
    return VoxelGrid(tuple(float(v) for v in g.pc_range), float(g.voxel_size))


def resolve_image_size(cfg: DictConfig, vfm: VFM) -> tuple[int, int]:
    """``data.image_size`` when set, else the VFM's preferred size for the dataset's native image size."""
    if cfg.data.image_size is not None:
        h, w = (int(v) for v in cfg.data.image_size)
        return vfm.check_image_size((h, w))
    return tuple(vfm.preferred_image_size(to_data_config(cfg.data).native_size))  # type: ignore[return-value]


def build_head(cfg: DictConfig | dict, pyramid: PyramidSpec, grid: VoxelGrid, labels: LabelSpec) -> nn.Module:
    """Instantiate the occupancy head (the ``decoder`` node, GaussianFormer-2 by default) for ``pyramid``.

    Its builder (``_target_``) is called with ``pyramid=`` (what the adapter declares it returns), ``grid=`` and
    ``num_classes=`` (the semantic logits of the dataset's labels, ``labels.num_logits``); the module maps
    ``(FeaturePyramid, lidar2img, image_size)`` to a :class:`~vg3s.occupancy.decoder.DecoderOutput`.
    """
    head = _instantiate(cfg, _partial_=True)(pyramid=pyramid, grid=grid, num_classes=labels.num_logits)
    if not isinstance(head, nn.Module):
        raise ContractError(f"decoder builder {cfg['_target_']} returned {type(head).__name__}, not an nn.Module")
    return head


def build_model(cfg: DictConfig) -> tuple[OccupancyModel, tuple[int, int]]:
    """VFM, adapter, occupancy head, grid and labels of ``cfg`` as an :class:`~vg3s.engine.model.OccupancyModel`
    (CPU).

    The adapter is built for the VFM's token layout at the image size and declares its pyramid
    (``Adapter.pyramid``: HGFA gives one level per group, so ``adapter.groups`` changes it); the head is built
    for that pyramid and the dataset's labels (``data``'s :class:`~vg3s.data.labels.LabelSpec`). The adapter's
    width is ``model.dim``.

    Returns:
        ``(model, image_size)``.
    """
    vfm = build_vfm(cfg.vfm)
    if cfg.vfm_cache.enabled and not vfm.frozen:
        # a sweep sets the cache for every row, Table 2's trainable ResNet baseline included: that row runs uncached
        log.warning("vfm_cache.enabled=true: the VFM %s is trainable (vfm.frozen=false), so its tokens change at "
                    "every step and are not cached", type(vfm).__name__)
    elif cfg.vfm_cache.enabled:
        vfm = CachedVFM(vfm, TokenCache(cfg.vfm_cache.dir, int(float(cfg.vfm_cache.max_gb) * 2**30)))
    image_size = resolve_image_size(cfg, vfm)
    adapter = build_adapter(cfg.adapter, vfm.spec(image_size), int(cfg.model.dim))
    grid, labels = build_grid(cfg), to_data_config(cfg.data).label_spec()
    head = build_head(cfg.decoder, adapter.pyramid, grid, labels)
    return OccupancyModel(vfm, adapter, head, grid, labels, float(cfg.model.splat.scale_multiplier)), image_size


def build_datasets(cfg: DictConfig, image_size: tuple[int, int]) -> tuple[Any, Any, float]:
    """``(train_ds, val_ds, seconds)`` with ``data.num_frames`` frames per sample; synthetic data is generated
    on first use (timed here)."""
    t0 = time.perf_counter()
    train_ds, val_ds = _build_datasets(cfg.data, image_size, int(cfg.seed))
    return train_ds, val_ds, time.perf_counter() - t0


def resolved_yaml(cfg: DictConfig) -> str:
    """The resolved config as YAML, without the ``hydra`` node that ``compose(return_hydra_config=True)`` adds."""
    node = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"]) if "hydra" in cfg else cfg
    return OmegaConf.to_yaml(node, resolve=True)


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def config_diff(saved_yaml: str | None, cfg: DictConfig) -> list[str]:
    """``key: saved -> now`` for every model-defining key (:data:`MODEL_KEYS`) that differs."""
    if not saved_yaml:
        return []
    saved = OmegaConf.create(saved_yaml)
    out = []
    for key in MODEL_KEYS:
        a = OmegaConf.select(saved, key, default=None)
        b = OmegaConf.select(cfg, key, default=None)
        fa = _flatten(OmegaConf.to_container(a, resolve=True) if OmegaConf.is_config(a) else a, key + ".")
        fb = _flatten(OmegaConf.to_container(b, resolve=True) if OmegaConf.is_config(b) else b, key + ".")
        for k in sorted(set(fa) | set(fb)):
            if fa.get(k, "<unset>") != fb.get(k, "<unset>"):
                out.append(f"{k}: {fa.get(k, '<unset>')} -> {fb.get(k, '<unset>')}")
    return out
