"""What a run writes into its directory: JSON files, scalar curves, the log file.

Only rank 0 writes; every writer here is created on rank 0 alone (see :mod:`vg3s.engine.trainer`).
"""

from __future__ import annotations

import csv
import json
import logging
import math
from pathlib import Path
from typing import Any

from vg3s.fileio import atomic_write_bytes

__all__ = ["write_json", "ScalarWriter", "attach_log_file", "LOG_NAME"]

LOG_NAME = "vg3s.log"


def _jsonable(obj: Any) -> Any:
    """NaN / inf become ``None`` so the file stays strict JSON."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def write_json(path: str | Path, data: dict[str, Any]) -> None:
    """Atomically write ``data`` as indented JSON."""
    atomic_write_bytes(path, (json.dumps(_jsonable(data), indent=2, allow_nan=False) + "\n").encode())


class ScalarWriter:
    """Scalar curves as ``curves.csv`` (``step,tag,value`` rows) and, when installed, TensorBoard events.

    The CSV is appended to and flushed after every write, so a killed run keeps its curves.
    """

    def __init__(self, run_dir: str | Path, tensorboard: bool = True) -> None:
        self.path = Path(run_dir) / "curves.csv"
        new = not self.path.exists()
        self._file = open(self.path, "a", newline="")  # noqa: SIM115 - lives as long as the writer
        self._csv = csv.writer(self._file)
        if new:
            self._csv.writerow(["step", "tag", "value"])
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is optional
                SummaryWriter = None  # noqa: N806
            if SummaryWriter is not None:
                self._tb = SummaryWriter(log_dir=str(Path(run_dir) / "tensorboard"))

    def add(self, step: int, scalars: dict[str, float]) -> None:
        for tag, value in scalars.items():
            self._csv.writerow([step, tag, f"{float(value):.6g}"])
            if self._tb is not None:
                self._tb.add_scalar(tag, float(value), step)
        self._file.flush()

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def attach_log_file(run_dir: str | Path, logger: logging.Logger) -> logging.Handler | None:
    """Make sure ``logger``'s records reach ``run_dir/vg3s.log``.

    Under ``@hydra.main`` Hydra's job logging already writes there (``hydra.job.name: vg3s``); elsewhere
    (tests, notebooks) a file handler is added. Returns the handler added, if any.
    """
    target = (Path(run_dir) / LOG_NAME).resolve()
    node: logging.Logger | None = logger
    while node is not None:
        for h in node.handlers:
            if isinstance(h, logging.FileHandler) and Path(h.baseFilename).resolve() == target:
                return None
        node = node.parent if node.propagate else None
    target.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(target)
    handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
    logger.addHandler(handler)
    if logger.level == logging.NOTSET or logger.level > logging.INFO:
        logger.setLevel(logging.INFO)
    return handler
