"""Stop signals during training: one request per signal, a second one aborts."""

from __future__ import annotations

import signal
import time

import pytest

from vg3s.engine.signals import StopRequest


def test_a_signal_delivered_twice_is_one_stop_request_and_a_later_one_aborts(monkeypatch):
    """A signal that reaches a worker twice (from SLURM and forwarded by torchrun) is one request; the same signal
    after the repeat window, or another signal, aborts."""
    monkeypatch.setattr(StopRequest, "repeat_s", 0.2)
    with StopRequest() as stop:
        signal.raise_signal(signal.SIGUSR1)
        signal.raise_signal(signal.SIGUSR1)  # the forwarded copy
        assert stop.signum == signal.SIGUSR1
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGUSR2)
        time.sleep(0.3)
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGUSR1)
    assert signal.getsignal(signal.SIGUSR1) is signal.SIG_DFL
