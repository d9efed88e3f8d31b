"""Entry-point plugin registry.

Every VFM, adapter and dataset, built-in or third-party, is an entry point in the group
``vg3s.vfm``, ``vg3s.adapter`` or ``vg3s.dataset`` whose value names a *light* config dataclass
(a module that does not import torch). The dataclass has a ``_target_`` string
naming the heavy builder, which is imported only when the plugin is built::

    [project.entry-points."vg3s.vfm"]
    myvfm = "my_pkg.config:MyVFMConfig"

    [project.entry-points."vg3s.dataset"]
    mydata = "my_pkg.config:MyDataConfig"      # a vg3s.data.configs.DataConfig subclass

Datasets are the Hydra group ``data`` (``data=mydata``; :data:`HYDRA_GROUPS`), VFMs and adapters ``+vfm=`` /
``+adapter=``.

* :func:`list_plugins` reads distribution metadata only.
* :func:`load_config_class` imports one plugin's config module (and nothing else).
* :func:`register_configs` puts every loadable plugin into Hydra's ConfigStore under its
  group, so ``python -m vg3s +vfm=NAME`` composes it (see :mod:`vg3s.registry.hydra`).

Errors name the plugin and its distribution: :class:`UnknownPluginError` lists close
matches, :class:`DuplicatePluginError` names both distributions (pick one with
``VG3S_PLUGIN_PREFER="vfm.NAME=dist-name"``), :class:`BrokenPluginError` wraps the
import error. ``VG3S_DISABLE_PLUGIN_AUTOLOAD=1`` keeps only vg3s's own plugins.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from functools import cache
from importlib.metadata import EntryPoint, entry_points

from vg3s.errors import PluginError
from vg3s.suggest import close_matches, did_you_mean

__all__ = [
    "GROUPS",
    "HYDRA_GROUPS",
    "plugin_group",
    "BUILTIN_DIST",
    "PluginInfo",
    "PluginError",
    "UnknownPluginError",
    "DuplicatePluginError",
    "BrokenPluginError",
    "list_plugins",
    "get_plugin",
    "load_config_class",
    "check_all",
    "preferences",
    "clear_cache",
    "entry_points",
]

GROUPS = ("vfm", "adapter", "dataset")
#: plugin group -> the Hydra config group its plugins are chosen in
HYDRA_GROUPS = {"vfm": "vfm", "adapter": "adapter", "dataset": "data"}


def plugin_group(hydra_group: str) -> str | None:
    """The plugin group whose plugins fill Hydra group ``hydra_group`` (``data`` -> ``dataset``), if any."""
    return next((g for g, h in HYDRA_GROUPS.items() if h == hydra_group), None)
BUILTIN_DIST = "vg3s"
_EP_PREFIX = "vg3s."


class UnknownPluginError(PluginError, KeyError):
    def __init__(self, group: str, name: str, available: list[str]) -> None:
        close = close_matches(name, available)
        msg = (f"no {group} plugin named {name!r}.{did_you_mean(close)} "
               f"Available: {', '.join(sorted(available)) or '(none)'}. "
               f"Run `python -m vg3s plugins` to list plugins with their distributions.")
        super().__init__(msg)
        self.group, self.name, self.available, self.close_matches = group, name, available, close

    def __str__(self) -> str:  # KeyError would repr() the message
        return self.args[0]


class DuplicatePluginError(PluginError):
    def __init__(self, group: str, name: str, plugins: list[PluginInfo]) -> None:
        dists = ", ".join(f"{p.dist} {p.version} ({p.value})" for p in plugins)
        msg = (f"{group} plugin {name!r} is registered by several distributions: {dists}. "
               f"Uninstall one, or pick one with the environment variable "
               f"VG3S_PLUGIN_PREFER=\"{group}.{name}={plugins[0].dist}\".")
        super().__init__(msg)
        self.group, self.name, self.plugins = group, name, plugins


class BrokenPluginError(PluginError):
    def __init__(self, info: PluginInfo, cause: BaseException) -> None:
        msg = (f"{info.group} plugin {info.name!r} from distribution {info.dist} {info.version} failed to load "
               f"({info.value}): {type(cause).__name__}: {cause}. Reinstall or fix that distribution; "
               f"other plugins are unaffected.")
        super().__init__(msg)
        self.info, self.cause = info, cause


@dataclass(frozen=True)
class PluginInfo:
    """One entry point, described from metadata alone."""

    group: str
    name: str
    value: str
    dist: str
    version: str
    entry_point: EntryPoint

    @property
    def builtin(self) -> bool:
        return self.dist == BUILTIN_DIST


def _dist_of(ep: EntryPoint) -> tuple[str, str]:
    d = getattr(ep, "dist", None)
    if d is None:  # hand-made EntryPoint objects (tests) carry no distribution
        return "<unknown>", "?"
    return d.metadata["Name"] or d.name, d.version


def _all_entries(group: str) -> list[PluginInfo]:
    if group not in GROUPS:
        raise ValueError(f"unknown plugin group {group!r}; groups are {GROUPS}")
    out, seen = [], set()
    for ep in entry_points(group=_EP_PREFIX + group):
        dist, version = _dist_of(ep)
        key = (ep.name, dist, ep.value)
        if key in seen:  # the same distribution found twice on sys.path
            continue
        seen.add(key)
        out.append(PluginInfo(group, ep.name, ep.value, dist, version, ep))
    if os.environ.get("VG3S_DISABLE_PLUGIN_AUTOLOAD") == "1":
        out = [p for p in out if p.builtin]
    return sorted(out, key=lambda p: (p.name, p.dist))


def preferences() -> dict[tuple[str, str], str]:
    """Parse ``VG3S_PLUGIN_PREFER="vfm.dvgt=dist-a,adapter.hgfa=dist-b"``."""
    prefs: dict[tuple[str, str], str] = {}
    raw = os.environ.get("VG3S_PLUGIN_PREFER", "").strip()
    for item in filter(None, (s.strip() for s in raw.split(","))):
        key, sep, dist = item.partition("=")
        group, dot, name = key.partition(".")
        if not (sep and dot and group in GROUPS and name and dist):
            raise PluginError(f"VG3S_PLUGIN_PREFER entry {item!r} is not of the form GROUP.NAME=DISTRIBUTION "
                              f"(GROUP one of {GROUPS})")
        prefs[(group, name)] = dist
    return prefs


def list_plugins(group: str | None = None) -> list[PluginInfo]:
    """Every plugin entry point (duplicates included), from metadata only; nothing is imported."""
    groups = GROUPS if group is None else (group,)
    return [p for g in groups for p in _all_entries(g)]


def get_plugin(group: str, name: str) -> PluginInfo:
    """The one entry point for ``group``/``name``, honouring ``VG3S_PLUGIN_PREFER``."""
    entries = _all_entries(group)
    matches = [p for p in entries if p.name == name]
    if not matches:
        raise UnknownPluginError(group, name, sorted({p.name for p in entries}))
    if len(matches) > 1:
        wanted = preferences().get((group, name))
        chosen = [p for p in matches if p.dist == wanted]
        if not chosen:
            raise DuplicatePluginError(group, name, matches)
        return chosen[0]
    return matches[0]


@cache
def _load(info: PluginInfo) -> type:
    try:
        obj = info.entry_point.load()
    except Exception as e:  # noqa: BLE001 - any import failure becomes a named plugin error
        raise BrokenPluginError(info, e) from e
    if not (isinstance(obj, type) and dataclasses.is_dataclass(obj)):
        raise BrokenPluginError(info, TypeError(f"{info.value} is not a dataclass type"))
    names = {f.name for f in dataclasses.fields(obj)}
    if "_target_" not in names:
        raise BrokenPluginError(info, TypeError(f"{obj.__name__} has no `_target_` field naming its builder"))
    for scale, values in getattr(obj, "presets", {}).items():
        unknown = set(values) - names
        if unknown:
            raise BrokenPluginError(info, TypeError(f"{obj.__name__}.presets[{scale!r}] sets unknown fields "
                                                    f"{sorted(unknown)}"))
    return obj


def load_config_class(group: str, name: str) -> type:
    """Import and return the config dataclass of one plugin (its module only)."""
    return _load(get_plugin(group, name))


def check_all() -> list[tuple[PluginInfo, str, str]]:
    """``(info, status, target)`` for every entry point.

    ``status`` is ``ok``, ``duplicate`` (ambiguous: see :class:`DuplicatePluginError`),
    ``preferred`` / ``shadowed`` (resolved by ``VG3S_PLUGIN_PREFER``) or ``broken: ...``;
    ``target`` is the builder the config names. Loads each plugin's light config module;
    used by ``python -m vg3s plugins``.
    """
    rows = []
    for group in GROUPS:
        entries = _all_entries(group)
        for info in entries:
            dupes = [p for p in entries if p.name == info.name]
            status = "ok"
            if len(dupes) > 1:
                pref = preferences().get((group, info.name))
                status = "preferred" if pref == info.dist else ("shadowed" if pref else "duplicate")
            target = info.value
            try:
                target = _load(info)._target_
            except BrokenPluginError as e:
                status = f"broken: {type(e.cause).__name__}: {e.cause}"
            rows.append((info, status, target))
    return rows


def clear_cache() -> None:
    """Forget loaded config classes (tests that fake entry points call this)."""
    _load.cache_clear()
