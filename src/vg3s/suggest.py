"""The "did you mean" hint of vg3s's error messages (a plugin, a setting, a variant): one matcher for all.

Standard library only, so torch-free modules and plugin configs can use it.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Sequence

__all__ = ["close_matches", "did_you_mean"]


def close_matches(word: str, options: Iterable[str], n: int = 3, cutoff: float = 0.5) -> list[str]:
    """The ``options`` most like ``word``, best first: at most ``n``, each with a similarity ratio of at least
    ``cutoff`` (difflib's)."""
    return difflib.get_close_matches(str(word), sorted(options), n=n, cutoff=cutoff)


def did_you_mean(close: Sequence[str]) -> str:
    """``" Did you mean 'a', 'b'?"`` naming the ``close`` matches, or ``""`` when there is none."""
    return f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
