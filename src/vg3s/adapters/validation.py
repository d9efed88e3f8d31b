"""Config validation shared by the adapters: collect every problem, then raise once.

Each problem names the config key (``adapter.<field>``) and the fix, so a user who got three
things wrong sees all three in one run (the torchtune style) instead of fixing them one by one.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from vg3s.errors import ConfigError
from vg3s.suggest import close_matches

__all__ = ["Problems"]

C = TypeVar("C")


class Problems:
    """Accumulates ``adapter.<key>: <what is wrong>; <fix>`` messages for one adapter."""

    def __init__(self, adapter: str) -> None:
        self.adapter = adapter
        self.items: list[str] = []

    def add(self, key: str | None, message: str) -> None:
        """Record a problem with config key ``adapter.<key>`` (``None``: not a config key, e.g. the VFM)."""
        self.items.append(message if key is None else f"adapter.{key}: {message}")

    def require(self, cond: bool, key: str | None, message: str) -> bool:
        """Record ``message`` under ``key`` unless ``cond``; returns ``cond``."""
        if not cond:
            self.add(key, message)
        return cond

    def raise_if_any(self) -> None:
        """Raise a :class:`~vg3s.errors.ConfigError` listing every recorded problem."""
        if self.items:
            raise ConfigError(self.items, what=f"{self.adapter} adapter config")

    def config(self, cls: type[C], fields: dict[str, Any]) -> C:
        """``cls(**fields)`` with unknown keys recorded as problems (and dropped); ``_target_`` is ignored."""
        known = {f.name for f in dataclasses.fields(cls)} - {"_target_"}  # type: ignore[arg-type]
        for key in sorted(set(fields) - known - {"_target_"}):
            close = close_matches(key, known, n=1, cutoff=0.6)
            self.add(key, f"is not a {self.adapter} option; " + (f"did you mean adapter.{close[0]}?" if close
                                                                 else f"options are {', '.join(sorted(known))}"))
        return cls(**{k: v for k, v in fields.items() if k in known})
