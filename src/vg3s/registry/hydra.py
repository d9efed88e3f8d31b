"""Hydra side of the registry: every config node in the ConfigStore, presets, composition.

Presets. A config dataclass may declare ``presets: ClassVar[dict]``, e.g. ``{"demo": {"variant": "tiny"}}``:
the values that preset (``preset=demo``, the default run) substitutes for the dataclass defaults (which are the
paper's settings: ``preset=paper`` keeps them). This is the one place each preset value is defined -- for the
plugins, the decoder, the datasets and the app nodes (:mod:`vg3s.engine.configs`) alike; ``conf/preset/*.yaml``
only name the preset and choose its dataset. When a dataclass is stored, each field some preset names becomes
the interpolation ``${vg3s_preset:pkg.module.Class,field}``, which returns the active preset's value
(``preset.name``) or the default. Because this is an ordinary interpolation, a value given on the command line
(``vfm.variant=vggt-1b``) or in an experiment YAML replaces it, whatever the order of the defaults list -- which
a preset YAML alone cannot achieve for the ``+vfm=...`` groups Hydra appends last.

Stored nodes: ``vg3s_app`` (the root schema, :class:`vg3s.engine.configs.AppConfig`, which ``conf/config.yaml``
starts from), the built-in ``decoder`` node, and every loadable plugin under its Hydra group (datasets under
``data``).
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import re
import warnings
from pathlib import Path
from typing import Any

from hydra import compose as _compose
from hydra import initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from vg3s.errors import ConfigError

from . import GROUPS, HYDRA_GROUPS, BrokenPluginError, DuplicatePluginError, _load, get_plugin, list_plugins
from .schema import RUN_NAME_PATTERN

__all__ = ["conf_dir", "register_configs", "preset_node", "compose_raw", "plugin_problem", "import_path",
           "PRESET_RESOLVER", "RUN_DIR_RESOLVER", "ROOT_SCHEMA", "BUILTIN_NODES", "root_settings"]

log = logging.getLogger(__name__)
PRESET_RESOLVER = "vg3s_preset"
RUN_DIR_RESOLVER = "vg3s_run_dir"


def conf_dir() -> Path:
    """The directory holding vg3s's Hydra configs.

    Wheels carry them as ``vg3s/conf``; an editable / source checkout reads the top-level ``conf/``.
    """
    packaged = Path(__file__).resolve().parent.parent / "conf"
    if (packaged / "config.yaml").is_file():
        return packaged
    source = Path(__file__).resolve().parents[3] / "conf"
    if (source / "config.yaml").is_file():
        return source
    raise FileNotFoundError(f"vg3s configs not found in {packaged} or {source}; reinstall vg3s")


def import_path(path: str) -> Any:
    """The object a dotted path ``pkg.module.Name`` names."""
    mod, _, name = path.rpartition(".")
    return getattr(importlib.import_module(mod), name)


def _preset_value(class_path: str, key: str, *, _root_: DictConfig) -> Any:
    cls = import_path(class_path)
    presets = getattr(cls, "presets", {})
    name = OmegaConf.select(_root_, "preset.name", default=None)
    schedule = OmegaConf.select(_root_, "preset.schedule", default=None)
    # a named schedule's values first (preset.schedule=table: presets["demo/table"]), then the preset's own
    for preset in (presets.get(f"{name}/{schedule}", {}) if schedule else {}, presets.get(name, {})):
        if key in preset:
            return preset[key]
    f = {f.name: f for f in dataclasses.fields(cls)}[key]
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return f.default


def _run_dir(name: Any, default: str) -> str:
    """``hydra.run.dir``: ``outputs/runs/<run_name>`` when ``run_name`` is set, else ``default`` (timestamped).

    A name is one path component, so ``run_name='${oc.env:SLURM_JOB_ID}'`` or ``run_name=exp1`` work and a
    typo cannot write outside ``outputs/runs``; ``run_dir=PATH`` takes any directory.
    """
    if name is None or str(name) == "":
        return default
    name = str(name)
    if not re.fullmatch(RUN_NAME_PATTERN, name):
        raise ConfigError(f"run_name: must be a plain name (letters, digits, '.', '_', '-'), got {name!r}; "
                          "use run_dir=PATH for a directory elsewhere")
    return f"outputs/runs/{name}"


def _register_resolvers() -> None:
    for name, fn in ((PRESET_RESOLVER, _preset_value), (RUN_DIR_RESOLVER, _run_dir)):
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn)


def preset_node(cls: type) -> DictConfig:
    """``OmegaConf.structured(cls)`` with every field a preset names (in nested dataclasses too) turned into a
    :data:`PRESET_RESOLVER` call."""
    node = OmegaConf.structured(cls)
    _interpolate_presets(node, cls)
    return node


def _interpolate_presets(node: DictConfig, cls: type) -> None:
    path = f"{cls.__module__}.{cls.__qualname__}"
    for key in sorted({k for preset in getattr(cls, "presets", {}).values() for k in preset}):
        node[key] = f"${{{PRESET_RESOLVER}:{path},{key}}}"
    for f in dataclasses.fields(cls):
        sub = node._get_node(f.name)  # noqa: SLF001 - the raw node, not its resolved value
        sub_cls = OmegaConf.get_type(sub) if isinstance(sub, DictConfig) else None
        if isinstance(sub_cls, type) and dataclasses.is_dataclass(sub_cls):
            _interpolate_presets(sub, sub_cls)


#: the root schema: named by its path, like a plugin's config class, as the registry sits below the app
ROOT_SCHEMA = "vg3s.engine.configs.AppConfig"
#: vg3s's own nodes, stored like plugins so presets apply: (group or None for a root schema, name, class)
BUILTIN_NODES = (
    (None, "vg3s_app", ROOT_SCHEMA),
    ("decoder", "gaussianformer2", "vg3s.occupancy.configs.DecoderConfig"),
)


#: why a plugin was left out of the ConfigStore by the last register_configs()
_problems: dict[tuple[str, str], str] = {}


def register_configs(cs: ConfigStore | None = None) -> dict[tuple[str, str], str]:
    """Store every loadable plugin's config under its group; returns ``{(group, name): problem}``.

    Broken and ambiguous plugins are skipped (and reported) so the others keep working.
    """
    _register_resolvers()
    cs = cs or ConfigStore.instance()
    problems: dict[tuple[str, str], str] = {}
    for group, name, target in BUILTIN_NODES:
        cs.store(group=group, name=name, node=preset_node(import_path(target)), provider="vg3s")
    for group in GROUPS:
        for name in sorted({p.name for p in list_plugins(group)}):
            try:
                info = get_plugin(group, name)
                cls = _load(info)
                cs.store(group=HYDRA_GROUPS[group], name=name, node=preset_node(cls), provider=info.dist)
            except (DuplicatePluginError, BrokenPluginError) as e:
                problems[(group, name)] = str(e)
            except Exception as e:  # noqa: BLE001 - e.g. a dataclass OmegaConf cannot type
                problems[(group, name)] = f"{group} plugin {name!r} has an invalid config class: {e}"
    _problems.clear()
    _problems.update(problems)
    for msg in problems.values():
        log.warning(msg)
    return problems


def root_settings() -> set[str]:
    """The top-level keys of the root schema (``task``, ``seed``, ``train``, ...)."""
    return {f.name for f in dataclasses.fields(import_path(ROOT_SCHEMA))}


def plugin_problem(group: str, name: str) -> str | None:
    """Why plugin ``group/name`` was left out of the ConfigStore by the last :func:`register_configs`, if it was."""
    return _problems.get((group, name))


def compose_raw(overrides: list[str] | None = None, config_name: str = "config") -> DictConfig:
    """Hydra's composition of the app config (no vg3s checks); ``${hydra:...}`` interpolations resolve."""
    register_configs()
    GlobalHydra.instance().clear()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        with initialize_config_dir(version_base="1.3", config_dir=str(conf_dir())):
            cfg = _compose(config_name=config_name, overrides=list(overrides or []), return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    return cfg
