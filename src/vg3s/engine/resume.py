"""Where a training run continues from: ``resume=auto | RUN_DIR | FILE`` and the chain of resumed runs.

A run that continues a checkpoint of *another* run directory records it in its own ``lineage.json``::

    {"parent": "/abs/parent/run/dir", "checkpoint": "/abs/parent/run/dir/checkpoints/step_00000192.pt", "step": 192}

written atomically and durably before its first training step. A search starts in one run directory and
takes its checkpoints newest first, then those of its parent up to the step it continued from, then the
grandparent's, and so on. So a resumed run that was killed before writing a checkpoint of its own does
not break the chain: resuming it (or requeueing it in place) finds its parent's checkpoint.

Before training, rank 0 prepares the run directory (:func:`prepare_run_dir`: temporary files of a killed run
removed, unusable or superseded checkpoints set aside, the lineage recorded) and every rank of a process group
loads the checkpoint it chose (:func:`agree_on_resume_point`).

A checkpoint that cannot be used (truncated, failing its CRC check, no optimizer / progress state) is
skipped with a warning and the next older one is tried. A checkpoint of another *configuration* is not
skipped: loading it fails with the list of differences, as it should.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vg3s.engine.distributed import DistInfo, broadcast_object
from vg3s.errors import CheckpointError
from vg3s.fileio import atomic_write_text, remove_temporaries
from vg3s.training.checkpoint import CheckpointDir, load_checkpoint

__all__ = ["LINEAGE", "RESUME_KEYS", "ResumePoint", "find_resume_point", "read_lineage", "write_lineage",
           "run_dir_of", "require_resumable", "refuse_fresh_start", "prepare_run_dir", "agree_on_resume_point"]

log = logging.getLogger(__name__)

LINEAGE = "lineage.json"
#: what a checkpoint needs besides the weights to continue training
RESUME_KEYS = ("optimizer", "scheduler", "progress", "rng")


@dataclass
class ResumePoint:
    """The checkpoint a run continues from.

    Attributes:
        path: the checkpoint file.
        run_dir: the run directory that holds it.
        step: its ``progress.step``.
        ckpt: its content (already read and checked, so it is not read twice).
    """

    path: Path
    run_dir: Path
    step: int
    ckpt: dict[str, Any] = field(repr=False)


def require_resumable(ckpt: dict[str, Any], path: str | Path) -> None:
    """Raise ``CheckpointError`` when ``ckpt`` lacks the state training needs to continue."""
    missing = [k for k in RESUME_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path} has no {', '.join(missing)} state and cannot be resumed from; "
                              "use it with task=eval / ckpt=PATH instead")


def refuse_fresh_start(run_dir: Path) -> None:
    """Raise ``CheckpointError`` when ``run_dir`` already holds checkpoints and training would start over.

    A fresh run there would mix its step files with the old ones (and ``keep_last`` would keep the old,
    higher steps), so ``resume`` must say what to do: ``auto`` continues the directory.
    """
    ckpts = CheckpointDir(Path(run_dir) / "checkpoints")
    if ckpts.steps() or ckpts.last.exists():
        raise CheckpointError(f"run directory {run_dir} already holds checkpoints of an earlier run; continue it "
                              "with resume=auto, or choose another run_name / run_dir")


def run_dir_of(checkpoint: Path) -> Path:
    """The run directory of a checkpoint file (``RUN/checkpoints/x.pt`` -> ``RUN``)."""
    parent = checkpoint.resolve().parent
    return parent.parent if parent.name == "checkpoints" else parent


def read_lineage(run_dir: Path) -> dict[str, Any] | None:
    """``lineage.json`` of ``run_dir``, or ``None`` (no file, or one that cannot be read: warned)."""
    path = Path(run_dir) / LINEAGE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        return {"parent": str(data["parent"]), "checkpoint": str(data["checkpoint"]), "step": int(data["step"])}
    except (OSError, ValueError, KeyError, TypeError) as e:
        log.warning("cannot read %s (%s): the runs before this one are not searched", path, e)
        return None


def write_lineage(run_dir: Path, point: ResumePoint) -> None:
    """Record in ``run_dir`` that it continues ``point`` (atomic and fsynced)."""
    data = {"parent": str(point.run_dir), "checkpoint": str(point.path.resolve()), "step": point.step}
    atomic_write_text(Path(run_dir) / LINEAGE, json.dumps(data, indent=2) + "\n", durable=True)


def _usable(path: Path, max_step: int | None) -> ResumePoint | None:
    """``path`` as a resume point; ``None`` when it is after ``max_step``. Raises ``CheckpointError`` if unusable."""
    ckpt = load_checkpoint(path)
    require_resumable(ckpt, path)
    step = int(ckpt["progress"]["step"])
    if max_step is not None and step > max_step:
        return None
    return ResumePoint(path, run_dir_of(path), step, ckpt)


def _candidates(run_dir: Path, max_step: int | None) -> list[Path]:
    """Checkpoint files of ``run_dir``, newest first; ``last.pt`` only in a folder without step files (older vg3s)."""
    ckpts = CheckpointDir(run_dir / "checkpoints")
    steps = ckpts.steps()
    if steps:
        return [p for s, p in steps if max_step is None or s <= max_step]
    return [ckpts.last] if ckpts.last.is_file() else []


def find_resume_point(spec: str | Path, run_dir: str | Path) -> tuple[ResumePoint | None, list[tuple[Path, str]]]:
    """The checkpoint ``resume=spec`` continues from, and the unusable checkpoints passed over on the way.

    ``spec`` is ``"auto"`` (this run's directory ``run_dir`` and its lineage; ``None`` when nothing is
    there), a run directory (that directory and its lineage; an error when nothing is there) or a
    checkpoint file (exactly that file).

    Raises:
        CheckpointError: nothing usable for an explicit directory, or an unusable explicit file.
    """
    if str(spec) == "auto":
        start, explicit = Path(run_dir), False
    else:
        start, explicit = Path(os.path.expanduser(str(spec))), True
        if start.is_file():
            point = _usable(start, None)
            assert point is not None
            return point, []
        if not start.is_dir():
            raise CheckpointError(f"resume={spec}: no such checkpoint file or run directory; pass resume=auto, "
                                  "a run directory or a .pt file written by vg3s")
        if start.name == "checkpoints" and not (start / "checkpoints").is_dir():
            start = start.parent  # the checkpoints folder itself was given
    skipped: list[tuple[Path, str]] = []
    searched: list[str] = []
    seen: set[Path] = set()
    here: Path | None = start.resolve()
    max_step: int | None = None
    while here is not None and here not in seen:
        seen.add(here)
        searched.append(str(here) + ("" if max_step is None else f" (steps <= {max_step})"))
        for path in _candidates(here, max_step):
            try:
                point = _usable(path, max_step)
            except CheckpointError as e:
                log.warning("checkpoint %s is unusable, trying the previous one: %s", path, e)
                skipped.append((path, str(e)))
                continue
            if point is not None:
                return point, skipped
        lineage = read_lineage(here)
        if lineage is None:
            break
        parent = Path(lineage["parent"])
        if not parent.is_dir():
            log.warning("%s continues %s, which no longer exists: the search stops there", here / LINEAGE, parent)
            break
        here, max_step = parent.resolve(), lineage["step"]
    if explicit:
        unusable = "".join(f"\n  unusable: {p}: {why}" for p, why in skipped)
        raise CheckpointError(f"resume={spec}: no usable checkpoint in {' <- '.join(searched)}{unusable}\n"
                              "pass another run directory or checkpoint file, or leave resume unset to start over")
    log.info("resume=auto: no checkpoint in %s; training starts from scratch", " <- ".join(searched))
    return None, skipped


def _set_aside_unusable(ckpts: CheckpointDir, point: ResumePoint | None, skipped: list[tuple[Path, str]],
                        own: Path) -> list[Path]:
    """Rename the unusable checkpoints of this run passed over by the search and, when resuming this run at
    an earlier step (``resume=FILE``), the later ones: never found again. Returns what was set aside."""
    aside = [path for path, _ in skipped if path.resolve().parent == ckpts.path.resolve() and path.exists()]
    for path in aside:  # never again: a later search must not pick a corrupt file
        log.warning("set aside as %s", ckpts.set_aside(path, "corrupt"))
    if point is not None and point.run_dir == own:  # later steps exist after resume=FILE of an earlier one
        for s, p in ckpts.steps():
            if s > point.step:
                log.warning("%s is after the resume point (step %d): set aside as %s", p, point.step,
                            ckpts.set_aside(p, "superseded"))
                aside.append(p)
    return aside


def prepare_run_dir(run_dir: Path, ckpts: CheckpointDir, spec: str | Path | None) -> ResumePoint | None:
    """Rank 0: clean up after a killed run, choose the resume point of ``resume=spec``, record the lineage.

    Returns the :class:`ResumePoint` or ``None`` (start from scratch; refused when ``run_dir`` already holds
    checkpoints and ``spec`` is ``None``).
    """
    stale = remove_temporaries(ckpts.path) + remove_temporaries(run_dir)
    if stale:
        log.warning("removed %d temporary file(s) left by a killed run: %s", len(stale),
                    ", ".join(p.name for p in stale))
    own = run_dir.resolve()
    if spec is None:
        refuse_fresh_start(run_dir)
        return None
    point, skipped = find_resume_point(spec, run_dir)
    aside = _set_aside_unusable(ckpts, point, skipped, own)
    if point is not None and point.run_dir != own:
        if ckpts.steps():
            raise CheckpointError(f"run directory {run_dir} already holds checkpoints, but resume={spec} "
                                  f"continues {point.path}; use resume=auto to continue this directory, or "
                                  "choose another run_name / run_dir")
        write_lineage(run_dir, point)
    ckpts.relink_last(stale=bool(aside))
    return point


def agree_on_resume_point(run_dir: Path, ckpts: CheckpointDir, spec: str | Path | None,
                          dist: DistInfo) -> tuple[str | None, dict[str, Any] | None]:
    """Where training starts: rank 0 prepares the run directory and broadcasts its choice, so every rank loads
    the same checkpoint. Returns the checkpoint file (``None``: from scratch) and, on rank 0, its content."""
    point, error = None, None
    if dist.is_main:
        try:
            point = prepare_run_dir(run_dir, ckpts, spec)
        except Exception as e:  # noqa: BLE001 - re-raised below, after the other ranks heard of it
            error = e
    path, message = broadcast_object((str(point.path) if point else None,
                                      f"{type(error).__name__}: {error}" if error else None))
    if error is not None:
        raise error
    if message is not None:
        raise CheckpointError(f"rank 0 could not choose the checkpoint to resume from: {message}")
    return path, point.ckpt if point is not None else None
