"""Checkpoint files: durable writes, checked reads without running code, the checkpoint folder, RNG states.

A checkpoint is a ``torch.save`` dict made only of tensors, numbers, strings, lists and dicts, tagged with its
``format`` (``vg3s-checkpoint`` for occupancy training, :mod:`vg3s.engine.checkpoint` describes its layout;
pretraining writes its own tag) and a ``version``; it is read back with ``torch.load(weights_only=True)``, so a
crafted file cannot run code.

Files are written durably (temporary file, fsync, rename, directory fsync) and checked on reading:
``torch.save`` stores a CRC-32 per record, which ``torch.load`` does not verify, so :func:`load_checkpoint`
verifies them first and a truncated or bit-flipped file is reported instead of loaded.
"""

from __future__ import annotations

import logging
import os
import pickle
import random
import re
import shutil
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vg3s.errors import CheckpointError
from vg3s.fileio import atomic_path

__all__ = ["FORMAT", "VERSION", "PAUSE_ENV", "CONVERT_HINT", "CheckpointDir", "save_checkpoint", "load_checkpoint",
           "resolve_checkpoint_path", "torch_load_weights_only", "rng_state", "set_rng_state"]

log = logging.getLogger(__name__)

FORMAT = "vg3s-checkpoint"
VERSION = 1
#: test hook: seconds to sleep between writing a checkpoint's temporary file and renaming it (crash tests)
PAUSE_ENV = "VG3S_TEST_CHECKPOINT_PAUSE_S"


# --------------------------------------------------------------------------- files
#: what to do with a weights file (a VFM checkpoint) that holds pickled objects besides tensors
CONVERT_HINT = ("To use the file, convert it once in an environment where you trust it: load it with "
                "torch.load(path, weights_only=False), keep only its state dict of tensors (e.g. obj['model'] or "
                "obj['state_dict']) and save that with torch.save(state_dict, 'NAME.pt') or "
                "safetensors.torch.save_file(state_dict, 'NAME.safetensors'); then point vfm.weights at the new file.")


def torch_load_weights_only(path: Path, remedy: str = CONVERT_HINT, mmap: bool = True) -> object:
    """``torch.load(path, weights_only=True)`` on the CPU (memory-mapped when ``mmap`` and the file allows it).

    Raises:
        CheckpointError: vg3s's own one-paragraph message. A file that pickles Python objects other than
            tensors and plain data is *refused*: the message names the object, says why (unpickling it can
            run arbitrary code) and ends with ``remedy`` (how to convert the file safely). torch's own text
            is not forwarded: it advises setting ``weights_only=False``, which vg3s never does. A damaged
            file gets "corrupt or truncated".
    """
    try:
        if mmap:
            try:
                return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
            except RuntimeError as e:  # legacy (non-zip) files cannot be memory-mapped
                if "mmap" not in str(e):
                    raise
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for damaged files
        text = str(e)
        unsafe = re.search(r"GLOBAL ([\w.]+)", text)
        if isinstance(e, pickle.UnpicklingError) and unsafe:
            raise CheckpointError(
                f"refusing to load {path}: it is not a weights-only file -- it pickles the Python object "
                f"{unsafe.group(1)}, and unpickling objects can run arbitrary code, so vg3s reads checkpoints only "
                f"with torch.load(weights_only=True) (tensors, numbers, strings, lists, dicts) or safetensors. "
                f"{remedy}") from e
        detail = re.search(r"Unsupported operand \d+|PytorchStreamReader failed[^.:]*", text)
        reason = detail.group(0) if detail else (text.strip().splitlines() or [""])[0][:160]
        raise CheckpointError(f"could not read checkpoint {path} ({type(e).__name__}: {reason}); the file is corrupt, "
                              "truncated or not a torch checkpoint -- download or copy it again") from e


def save_checkpoint(path: str | Path, payload: dict[str, Any], *, fmt: str = FORMAT, durable: bool = True) -> Path:
    """Atomically ``torch.save`` ``payload`` (the format tag ``fmt`` is added) to ``path``; fsynced unless
    ``durable=False``.

    With ``VG3S_TEST_CHECKPOINT_PAUSE_S=SECONDS`` in the environment the writer logs a line and sleeps after
    the temporary file is complete and before the rename, so a crash test can kill the process inside that
    window deterministically (``tests/engine/test_crash.py``).
    """
    path = Path(path)
    with atomic_path(path, durable=durable) as tmp:
        torch.save({"format": fmt, "version": VERSION, **payload}, tmp)
        pause = os.environ.get(PAUSE_ENV)
        if pause:
            log.warning("%s=%s: %s written, pausing before renaming it to %s", PAUSE_ENV, pause, tmp.name, path)
            time.sleep(float(pause))
    return path


def resolve_checkpoint_path(path: str | Path) -> Path:
    """A checkpoint file from a file path or a run directory (its ``checkpoints/last.pt``)."""
    p = Path(os.path.expanduser(str(path)))
    if p.is_dir():
        for cand in (p / "checkpoints" / "last.pt", p / "last.pt"):
            if cand.is_file():
                return cand
        raise CheckpointError(f"no checkpoint in run directory {p}: expected {p / 'checkpoints' / 'last.pt'}")
    if not p.is_file():
        raise CheckpointError(f"checkpoint {p} does not exist; pass a .pt file written by vg3s or its run "
                              "directory (ckpt=PATH / resume=PATH)")
    return p


def _verify_archive(p: Path) -> None:
    """Check every record's CRC-32 (``torch.load`` does not): catches truncated and bit-flipped files."""
    try:
        with zipfile.ZipFile(p) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise CheckpointError(f"cannot read checkpoint {p}: {type(e).__name__}: {e}. It is truncated, corrupt "
                              "or not a vg3s checkpoint (vg3s writes torch zip archives)") from e
    if bad is not None:
        raise CheckpointError(f"checkpoint {p} is corrupt: its record {bad!r} fails the CRC-32 check (a disk or "
                              "copy error); use an earlier checkpoint")


#: why a vg3s checkpoint that pickles objects cannot be one, and what to use instead
_NOT_OURS = ("vg3s writes its checkpoints from tensors, numbers, strings, lists and dicts only, so this file was "
             "not written by vg3s or was modified after; use checkpoints/last.pt of a vg3s training run.")


def load_checkpoint(path: str | Path, *, fmt: str = FORMAT) -> dict[str, Any]:
    """Read a vg3s checkpoint tagged ``fmt`` with ``torch.load(weights_only=True)`` on the CPU, after checking its
    CRCs.

    :class:`CheckpointError` for a missing, damaged or refused file, or one of another format.
    """
    p = resolve_checkpoint_path(path)
    _verify_archive(p)
    ckpt = torch_load_weights_only(p, remedy=_NOT_OURS, mmap=False)
    if not isinstance(ckpt, dict) or ckpt.get("format") != fmt or "model" not in ckpt:
        raise CheckpointError(f"{p} is not a vg3s checkpoint (no '{fmt}' tag / 'model' entry)")
    return ckpt


def _link_or_copy(src: Path, dst: Path) -> None:
    """Make ``dst`` the same file as ``src`` atomically and durably: a hard link, or a copy where links fail."""
    with atomic_path(dst, durable=True) as tmp:
        tmp.unlink()
        try:
            os.link(src, tmp)
        except OSError:  # file systems without hard links (some FUSE / object stores)
            shutil.copyfile(src, tmp)


class CheckpointDir:
    """The ``checkpoints/`` folder of a training run and its retention policy.

    * ``step_00000042.pt``: one file per checkpoint; the ``keep_last`` newest are kept (``None``: all).
      An older one is deleted only after the new one is durable (fsynced file and directory).
    * ``last.pt``: the newest checkpoint (a hard link to its step file), the name ``ckpt=RUN_DIR`` reads.
    * ``best.pt``: the checkpoint with the best validation SSC mIoU so far.

    Hard links fall back to copies on file systems without them. Only rank 0 calls the writing methods.
    """

    PATTERN = re.compile(r"step_(\d+)\.pt")

    def __init__(self, path: str | Path, keep_last: int | None = 1) -> None:
        if keep_last is not None and (int(keep_last) != keep_last or int(keep_last) < 1):
            raise ValueError(f"train.keep_last must be a whole number >= 1 or null (keep every checkpoint), "
                             f"got {keep_last!r}")
        self.path = Path(path)
        self.keep_last = None if keep_last is None else int(keep_last)

    @property
    def last(self) -> Path:
        return self.path / "last.pt"

    @property
    def best(self) -> Path:
        return self.path / "best.pt"

    def step_path(self, step: int) -> Path:
        return self.path / f"step_{int(step):08d}.pt"

    def steps(self) -> list[tuple[int, Path]]:
        """``(step, file)`` of every step checkpoint, newest first."""
        if not self.path.is_dir():
            return []
        found = [(int(m.group(1)), p) for p in self.path.iterdir() if (m := self.PATTERN.fullmatch(p.name))]
        return sorted(found, reverse=True)

    def save(self, step: int, payload: dict[str, Any]) -> Path:
        """Write the checkpoint of ``step``, point ``last.pt`` at it, then delete those beyond ``keep_last``."""
        path = save_checkpoint(self.step_path(step), payload)
        _link_or_copy(path, self.last)
        if self.keep_last is not None:
            for _, old in self.steps()[self.keep_last:]:
                old.unlink(missing_ok=True)
        return path

    def save_best(self, step: int, payload: dict[str, Any] | None) -> Path:
        """``best.pt``: a link to the step file of ``step`` when ``payload`` is ``None``, else a new file."""
        if payload is None:
            _link_or_copy(self.step_path(step), self.best)
        else:
            save_checkpoint(self.best, payload)
        return self.best

    def relink_last(self, *, stale: bool = False) -> None:
        """Point ``last.pt`` at the newest step file, after step files were set aside.

        Without step files ``last.pt`` is kept (a checkpoint of an older vg3s) unless ``stale``: it was a
        link to a file that has been set aside.
        """
        newest = self.steps()
        if newest:
            _link_or_copy(newest[0][1], self.last)
        elif stale:
            self.last.unlink(missing_ok=True)

    def set_aside(self, path: Path, reason: str) -> Path:
        """Rename ``path`` to ``<name>.<reason>`` so that no search finds it again (the file is kept)."""
        target = path.with_name(f"{path.name}.{reason}")
        os.replace(path, target)
        return target


# --------------------------------------------------------------------------- RNG
def rng_state() -> dict[str, Any]:
    """Every RNG the training step touches (torch CPU + CUDA, numpy, Python), as weights-only types."""
    np_state = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "gauss": float(np_state[4])},
    }
    version, internal, gauss_next = random.getstate()
    state["python"] = {"version": version, "state": list(internal), "gauss_next": gauss_next}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore :func:`rng_state`'s output."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    py = state["python"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
