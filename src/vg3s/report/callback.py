"""Hydra callback that writes the sweep report when a multirun ends.

Enabled for every multirun by ``conf/config.yaml`` (``hydra.callbacks.report._target_``): a preset's sweep gets
its paper table, any other sweep a table of its swept overrides. Hydra skips ``on_multirun_end`` when a job
raises, so the engine records failures in ``metrics.json`` instead of raising in multirun mode;
``python -m vg3s report DIR`` rebuilds the report at any time.
"""

from __future__ import annotations

import logging
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from vg3s.errors import VG3SError

from .collect import collect
from .tables import write_report

log = logging.getLogger(__name__)


class ReportCallback(Callback):
    def __init__(self, table: str | None = None) -> None:
        self.table = table

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = config.hydra.sweep.dir
        try:
            paths = write_report(sweep_dir, collect(sweep_dir), self.table)
        except VG3SError as e:
            log.error("no sweep report for %s: %s", sweep_dir, e)
            return
        except Exception as e:  # noqa: BLE001 - a report problem must not turn a finished sweep into a failure
            log.error("could not write the sweep report for %s: %s (retry with `python -m vg3s report %s`)",
                      sweep_dir, e, sweep_dir)
            return
        log.info("sweep report: %s", paths["md"])
