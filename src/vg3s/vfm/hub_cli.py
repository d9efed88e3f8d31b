"""``python -m vg3s weights list|download``: the official checkpoints, fetched ahead of a job (torch-free).

::

    python -m vg3s weights list [--verify]       # per family / variant: source, size, licence, cache state
    python -m vg3s weights download vggt         # FAMILY (its default variant) or FAMILY/VARIANT ...
    python -m vg3s weights download dinov2/vitl14 hf://facebook/VGGT-1B-Commercial/model.pt https://...

Compute nodes often have no network: download on a login node (same ``VG3S_CACHE_DIR`` / ``HF_HOME``), then
run with ``VG3S_OFFLINE=1``.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from vg3s.errors import ConfigError
from vg3s.vfm import hub

__all__ = ["main", "list_table", "resolve_name"]


def resolve_name(name: str) -> tuple[str, str]:
    """``FAMILY[/VARIANT]`` or an address -> ``(uri, licence page)``."""
    if name.startswith(("hf://", "https://", "http://")):
        return name, ""
    family, _, variant = name.partition("/")
    src = hub.source_for(family, variant or hub.default_variant(family))
    assert src.uri is not None  # source_for raised otherwise
    return src.uri, src.page


def _size(n: int | None, approx: bool = False) -> str:
    if n is None:
        return "?"
    return ("~" if approx else "") + (f"{n / 1e9:.1f} GB" if n >= 1e9 else f"{n / 1e6:.0f} MB")


def _state(src: hub.Source, entries: dict, verify: bool) -> tuple[str, int | None]:
    """(cache state, cached size) of one source."""
    if src.uri is None:
        return "gated: see below", None
    path = hub.cached_path(src.uri)
    if path is None:
        return "not cached", None
    size = path.stat().st_size
    if verify:
        hub.fetch(src.uri, name=src.name, official=True, page=src.page)  # raises on a mismatch (and moves it aside)
        return "cached, verified now", size
    rec = next((e for e in entries.values() if e.get("path") == str(path)), None)
    if rec is not None and rec.get("size") == size:
        return f"cached, verified {rec.get('verified', '')[:10]}", size
    return "cached, not verified yet", size


def list_table(verify: bool = False) -> str:
    """The ``weights list`` table (plus the notes of gated / alternative sources)."""
    entries = hub.lock_entries()
    rows = [("name", "source", "size", "licence", "cache")]
    notes = []
    for src in hub.sources():
        state, size = _state(src, entries, verify)
        rows.append((src.name, src.uri or "(gated)", _size(size) if size else _size(src.approx_bytes, True),
                     src.licence, state))
        if src.note and (src.uri is not None or src.variant == hub.default_variant(src.family)):
            notes.append(f"  {src.name}: {src.note}")
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    gated = [s.variant for s in hub.sources("dinov3")]
    lines += ["", "notes:", *notes, f"  (the same holds for every dinov3 variant: {', '.join(gated)})",
              f"cache: {hub.weights_dir()} (plain URLs, {hub.LOCK_NAME}); Hugging Face files: the HF cache (HF_HOME)",
              "use one with vfm.weights=official (the configured variant), hf://ORG/REPO[@REV]/FILE or https://..."]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m vg3s weights", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    ls = sub.add_parser("list", help="the official checkpoints and whether each is cached and verified")
    ls.add_argument("--verify", action="store_true", help="hash every cached file again now")
    dl = sub.add_parser("download", help="download (once) and verify checkpoints into the cache")
    dl.add_argument("names", nargs="+", metavar="NAME",
                    help="FAMILY or FAMILY/VARIANT (see `weights list`), hf://ORG/REPO[@REV]/FILE or a URL")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.cmd == "list":
        print(list_table(args.verify))
        return 0
    for name in args.names:
        try:
            uri, page = resolve_name(name)
        except ConfigError as e:
            raise ConfigError(f"weights download {name}: {e.errors[0]}") from None
        path: Path = hub.fetch(uri, name=name, official=not name.startswith(("hf://", "http")), page=page)
        print(f"{name}: {path} (sha256 verified)")
    return 0
