"""Stop signals during training: the first one asks the loop to checkpoint and stop, a second one aborts.

The handlers are process-wide state: :class:`StopRequest` installs them for the duration of the loop and puts
the earlier ones back; an earlier Python handler of a signal that was caught (a launcher's) runs once the run
has saved its state (:func:`deliver_deferred_signals`).
"""

from __future__ import annotations

import contextlib
import logging
import signal
import time
from typing import Any

__all__ = ["STOP_SIGNALS", "StopRequest", "deliver_deferred_signals"]

log = logging.getLogger("vg3s")  # the training log's own line (signal received)


#: signals that make training checkpoint and stop: Ctrl-C, ``kill`` / SLURM pre-emption, and the user signals
#: a scheduler sends before a time limit (``sbatch --signal=USR1@120``; submitit uses USR2)
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGUSR1", "SIGUSR2") if hasattr(signal, n))

#: (handler, signum) of stop signals whose earlier Python handler still has to run (see deliver_deferred_signals)
_DEFERRED: list[tuple[Any, int]] = []


def deliver_deferred_signals() -> None:
    """Call the Python handlers that were installed before training for the stop signals it caught.

    A launcher's own handler (submitit's requeue on USR2, for example) runs only after the checkpoint and
    ``metrics.json`` are written: the app calls this last, after its ``finally`` block.
    """
    while _DEFERRED:
        handler, signum = _DEFERRED.pop(0)
        handler(signum, None)


class StopRequest:
    """Stop-signal handler: the first signal asks the loop to checkpoint and stop; a second one aborts.

    The same signal again within :attr:`repeat_s` seconds is the same request delivered twice, not a second
    one: SLURM signals every process of a job step, so under ``srun torchrun`` a worker gets SIGTERM from SLURM
    and again from torchrun, which forwards it.
    A Python handler that was installed before (not the default ones) is called later, once the run has
    saved its state (:func:`deliver_deferred_signals`).
    """

    repeat_s = 2.0

    def __init__(self) -> None:
        self.signum: int | None = None
        self._first_at = 0.0
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopRequest:
        for s in STOP_SIGNALS:
            with contextlib.suppress(ValueError):  # not the main thread: signals stay with the caller
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is not None:
            if signum == self.signum and time.monotonic() - self._first_at < self.repeat_s:
                return  # the same request, delivered twice
            raise KeyboardInterrupt
        self.signum, self._first_at = signum, time.monotonic()
        log.warning("received %s: saving a checkpoint after this step (in a process group: within train.sync_every "
                    "steps), then stopping (again to abort)", signal.Signals(signum).name)

    def __exit__(self, *exc: Any) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        prev = self._previous.get(self.signum) if self.signum is not None else None
        if callable(prev) and prev is not signal.default_int_handler:
            _DEFERRED.append((prev, self.signum))
