"""The typed config: value rules, and every problem of a command line reported at once.

Every node of the composed config is a dataclass (the app nodes in :mod:`vg3s.engine.configs`, the plugins'
config classes, the decoder's and the dataset's), so OmegaConf checks types and unknown keys. This module adds
what OmegaConf does not do, torchtune-style: collect *all* problems before anything is built
(:mod:`vg3s.registry.compose` applies it to whole command lines).

* :class:`Node`: base of vg3s's config dataclasses; :meth:`Node.problems` lists broken value rules
  (``"lr: must be > 0, got -1"``, keys relative to the node).
* :func:`validate`: the problems of every node of a composed config, with full dotted keys.
* :func:`structured`: a config given as a mapping (Python paths) as its checked dataclass, with the same
  unknown-key, type and value-rule checks (:func:`unknown_key_problems` is its unknown-key part).

Torch-free.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from vg3s.errors import ConfigError
from vg3s.suggest import close_matches

__all__ = ["Node", "validate", "check", "structured", "unknown_key_problems", "close_match", "first_line",
           "RUN_NAME_PATTERN"]

#: a ``run_name`` is one path component (it becomes ``outputs/runs/NAME``)
RUN_NAME_PATTERN = r"[A-Za-z0-9_][A-Za-z0-9._-]*"


N = TypeVar("N", bound="Node")


class Node:
    """Mixin of vg3s's config dataclasses: :meth:`problems` lists the broken value rules (none by default)."""

    def problems(self) -> list[str]:
        """One ``"<field>: <what is wrong>, got <value>"`` message per broken rule (keys relative to this node)."""
        return []

    def check(self: N, prefix: str) -> N:
        """Raise one :class:`~vg3s.errors.ConfigError` with the problems of this node and of the :class:`Node`
        fields inside it (keys prefixed with ``prefix``, the node's dotted key); else return ``self``."""
        problems = _nested_problems(self, prefix)
        if problems:
            raise ConfigError(problems, what=f"{prefix} config")
        return self


def _nested_problems(node: Node, prefix: str) -> list[str]:
    out = [f"{prefix}.{m}" for m in node.problems()]
    for f in dataclasses.fields(node):  # type: ignore[arg-type]
        value = getattr(node, f.name)
        if isinstance(value, Node):
            out += _nested_problems(value, f"{prefix}.{f.name}")
    return out


def close_match(key: str, options: Iterable[str]) -> str:
    match = close_matches(key, options, n=1, cutoff=0.6)
    return f"; did you mean {match[0]}?" if match else ""


def unknown_key_problems(cls: type, mapping: Mapping[str, Any], prefix: str) -> list[str]:
    """``"<prefix>.<key>: not a setting of <cls>..."`` for every key of ``mapping`` that ``cls`` has no field for.

    ``_target_`` (Hydra's builder key) is always accepted.
    """
    known = {f.name for f in dataclasses.fields(cls)} - {"_target_"}
    out = []
    for key in sorted(set(mapping) - known - {"_target_"}):
        out.append(f"{prefix}.{key}: not a setting of {cls.__name__}{close_match(str(key), known)} "
                   f"(settings: {', '.join(sorted(known))})")
    return out


def structured(cls: type[N], values: Any, prefix: str) -> N:
    """``values`` (a mapping, a ``DictConfig`` or a ``cls``) as a checked ``cls``: unknown keys (with close
    matches, at every level), values of the wrong type and broken value rules raise one
    :class:`~vg3s.errors.ConfigError` with full dotted keys (``prefix`` is the node's key, e.g. ``"data"``)."""
    if isinstance(values, cls):
        return values.check(prefix)
    if OmegaConf.is_config(values):
        values = OmegaConf.to_container(values, resolve=True)
    if not isinstance(values, Mapping):
        raise ConfigError(f"{prefix}: must be a {cls.__name__} or a mapping, got {type(values).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    values = {k: v for k, v in values.items() if k != "_target_" or k in names}
    problems = _unknown_nested(cls, values, prefix)
    if problems:
        raise ConfigError(problems, what=f"{prefix} config")
    try:
        node = OmegaConf.merge(OmegaConf.structured(cls), values)
    except OmegaConfBaseException as e:
        raise ConfigError(f"{prefix}.{getattr(e, 'full_key', '')}: {first_line(e)}", what=f"{prefix} config") from None
    return OmegaConf.to_object(node).check(prefix)


def _unknown_nested(cls: type, values: Mapping[str, Any], prefix: str) -> list[str]:
    out = unknown_key_problems(cls, values, prefix)
    for f in dataclasses.fields(cls):
        sub = values.get(f.name)
        sub_cls = _dataclass_of(f)
        if sub_cls is not None and isinstance(sub, Mapping):
            out += _unknown_nested(sub_cls, sub, f"{prefix}.{f.name}")
    return out


def _dataclass_of(f: dataclasses.Field) -> type | None:
    """The dataclass a field holds, from its default factory (vg3s's nested nodes all have one)."""
    factory = f.default_factory  # type: ignore[misc]
    return factory if isinstance(factory, type) and dataclasses.is_dataclass(factory) else None


def _walk(node: DictConfig, path: str) -> Iterable[tuple[str, DictConfig]]:
    yield path, node
    for key in node:
        child = node._get_node(key)  # noqa: SLF001 - the raw node: no interpolation is resolved here
        if isinstance(child, DictConfig) and not child._is_none() and not child._is_missing():  # noqa: SLF001
            yield from _walk(child, f"{path}.{key}" if path else str(key))


def validate(cfg: DictConfig, exclude: tuple[str, ...] = ("hydra",)) -> list[str]:
    """The value-rule problems of every :class:`Node` in ``cfg`` (full dotted keys), and bad values met on the way.

    Each typed node's own values are read (interpolations and preset values resolve; one that does not fit
    its type is reported) into an instance of its dataclass, which is asked for :meth:`Node.problems`; nested
    nodes are visited on their own, so each problem is reported once, under its node's key.
    """
    out: list[str] = []
    for path, node in _walk(cfg, ""):
        if path.split(".")[0] in exclude:
            continue
        cls = OmegaConf.get_type(node)
        if not (isinstance(cls, type) and issubclass(cls, Node)):
            continue
        obj = _values_of(node, cls, path, out)
        if obj is not None:
            out.extend(f"{path}.{m}" if path else m for m in obj.problems())
    return out


def _values_of(node: DictConfig, cls: type[Node], path: str, problems: list[str]) -> Node | None:
    """An instance of ``cls`` holding ``node``'s resolved values (nested nodes stay as they are), without
    running ``__init__`` (its checks are what :meth:`Node.problems` reports, all at once)."""
    obj = cls.__new__(cls)
    ok = True
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name not in node:
            continue
        try:
            value = node[f.name]
        except OmegaConfBaseException as e:
            problems.append(f"{path + '.' if path else ''}{f.name}: {first_line(e)}")
            ok = False
            continue
        setattr(obj, f.name, OmegaConf.to_container(value, resolve=True) if isinstance(value, ListConfig)
                else value)
    return obj if ok else None


def check(cfg: DictConfig, what: str = "config") -> DictConfig:
    """Raise one :class:`~vg3s.errors.ConfigError` with every problem :func:`validate` finds; else return ``cfg``."""
    problems = validate(cfg)
    if problems:
        raise ConfigError(problems, what=what)
    return cfg


def first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__
