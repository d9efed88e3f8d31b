"""Atomic file writes: nothing half-written is ever left under the final name."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "fsync_dir", "remove_temporaries", "TEMP_SUFFIX"]

#: suffix of the temporary files made by :func:`atomic_path` (``.<name>.<random>.tmp`` beside the target)
TEMP_SUFFIX = ".tmp"

# the process's umask, read once (setting it to read it is not thread-safe): mkstemp makes 0600 files, and a
# finished file should get the mode a plain open() would give it
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def fsync_dir(path: str | Path) -> None:
    """Flush a directory's entries (a rename or a new link in it) to disk; a no-op where unsupported."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # e.g. Windows cannot open directories
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on directories; the rename itself is still atomic
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path, *, durable: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``, on error removed.

    Usage: ``with atomic_path(out) as tmp: torch.save(obj, tmp)``. With ``durable=True`` the file is
    fsynced before the rename and the directory after it, so the new content survives a power loss or a
    node crash once the ``with`` block has returned (checkpoints: an older one may then be deleted).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMP_SUFFIX)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_UMASK)
    try:
        yield Path(tmp)
        if durable:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
        if durable:
            fsync_dir(path.parent)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes, *, durable: bool = False) -> None:
    with atomic_path(path, durable=durable) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str, *, durable: bool = False) -> None:
    atomic_write_bytes(path, text.encode(), durable=durable)


def remove_temporaries(directory: str | Path) -> list[Path]:
    """Delete the temporary files that writers killed inside :func:`atomic_path` left in ``directory``.

    Only for a directory this process owns (a run directory being resumed): a live writer's file would go too.
    Returns the files removed.
    """
    directory = Path(directory)
    if not directory.is_dir():
        return []
    stale = [p for p in directory.iterdir() if p.name.startswith(".") and p.name.endswith(TEMP_SUFFIX) and p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale
