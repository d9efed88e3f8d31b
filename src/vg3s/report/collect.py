"""Read a Hydra multirun directory into one record per job.

Layout written by Hydra and the vg3s engine::

    SWEEP_DIR/multirun.yaml                   # the sweep's command line (hydra.overrides.task) and sweeper params
    SWEEP_DIR/<num>/.hydra/{config,hydra,overrides}.yaml
    SWEEP_DIR/<num>/metrics.json      # engine: status, sc_iou, ssc_miou, per_class_iou, report{table,row}, ...

A job without ``metrics.json`` (killed, or still running) is reported as ``missing``; one whose
``metrics.json`` says ``status: failed`` keeps its error message; one whose ``metrics.json`` holds no scores
(``task=predict``, a damaged file) is ``no results``. Works on partial sweeps. Nothing a user's directory holds
makes :func:`collect` raise anything but :class:`SweepError` (a message naming the directory and the fix).

Each job's :attr:`JobResult.params` are its overrides as ``{key: value}`` (``+adapter=hgfa`` -> ``adapter:
hgfa``); :func:`swept_keys` names the keys the sweep varied (those that differ between jobs, and those the sweep's
command line or sweeper params sweep), which name the rows of a sweep that no ``+experiment=`` preset laid out.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from vg3s.errors import VG3SError

__all__ = ["JobResult", "SweepError", "collect", "resolve_report_key", "swept_keys", "parse_override"]

# ${hydra:runtime.choices.adapter} cannot resolve outside the job: substitute from its hydra.yaml
_HYDRA_INTERP = re.compile(r"\$\{hydra:([^}]+)\}")


class SweepError(VG3SError, ValueError):
    """A directory ``python -m vg3s report`` cannot report (not a sweep, no jobs, jobs of several tables)."""


@dataclass
class JobResult:
    job_dir: Path
    overrides: list[str]
    status: str  # ok | failed | missing | running | no results
    table: str | None
    row: str | None
    metrics: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    dataset: str | None = None  # the job's data=NAME (metrics.json, else its saved config)
    seed: int | None = None  # the job's seed (its override, else its saved config)
    reference: str | None = None  # report.reference of the job's config

    @property
    def num(self) -> int | None:
        return int(self.job_dir.name) if self.job_dir.name.isdigit() else None

    @property
    def name(self) -> str:
        return f"job {self.num if self.num is not None else self.job_dir.name}"

    @property
    def params(self) -> dict[str, str]:
        """The job's overrides as ``{key: value}``, ``+`` / ``~`` prefixes dropped, ``hydra.*`` left out."""
        out = {}
        for line in self.overrides:
            parsed = parse_override(line)
            if parsed is not None:
                out[parsed[0]] = parsed[1]
        return out

    @property
    def scored(self) -> bool:
        return self.status == "ok" and _score(self.metrics, "sc_iou") is not None \
            and _score(self.metrics, "ssc_miou") is not None


def parse_override(line: str) -> tuple[str, str] | None:
    """``("adapter", "hgfa")`` for ``+adapter=hgfa``; ``None`` for a ``hydra.*`` override or a line without ``=``."""
    key, sep, value = str(line).partition("=")
    key = key.lstrip("+~")
    if not sep or not key or key == "hydra" or key.startswith(("hydra.", "hydra/")):
        return None
    return key, value


def _score(metrics: dict, key: str) -> float | None:
    v = metrics.get(key)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _load_yaml(path: Path) -> Any:
    """A YAML file of a job (``None`` when absent or unreadable: a report reads what it can)."""
    if not path.is_file():
        return None
    try:
        return OmegaConf.load(path)
    except Exception:  # noqa: BLE001 - a damaged file is reported through the job's status, never raised
        return None


def resolve_report_key(job_dir: Path) -> tuple[str | None, str | None]:
    """``(report.table, report.row)`` from a job's saved Hydra config (for jobs that left no metrics).

    The presets define ``report.row`` with ``${hydra:runtime.choices...}`` or config interpolations,
    so the saved ``config.yaml`` is resolved against the job's own ``hydra.yaml``.
    """
    report = _saved_report(job_dir)
    return report.get("table"), report.get("row")


def _saved_report(job_dir: Path) -> dict[str, str | None]:
    """``report.{table,row,reference}`` of the job's saved config, resolved (``{}`` if it has none)."""
    cfg = _load_yaml(job_dir / ".hydra" / "config.yaml")
    if not isinstance(cfg, DictConfig) or not isinstance(cfg.get("report"), DictConfig):
        return {}
    hydra = _load_yaml(job_dir / ".hydra" / "hydra.yaml")
    hydra_cfg = hydra.hydra if isinstance(hydra, DictConfig) and "hydra" in hydra else OmegaConf.create()

    def from_hydra(m: re.Match) -> str:
        return str(OmegaConf.select(hydra_cfg, m.group(1), default=None))

    out: dict[str, str | None] = {}
    try:
        raw = OmegaConf.to_container(cfg.report)
    except Exception:  # noqa: BLE001 - an unresolvable node: nothing to read
        return {}
    for key, value in raw.items():  # type: ignore[union-attr]
        if isinstance(value, str):
            cfg.report[key] = _HYDRA_INTERP.sub(from_hydra, value)
    for key in ("table", "row", "reference"):
        value = OmegaConf.select(cfg, f"report.{key}", default=None, throw_on_resolution_failure=False)
        out[key] = None if value is None else str(value)
    return out


def _saved(job_dir: Path, key: str) -> Any:
    cfg = _load_yaml(job_dir / ".hydra" / "config.yaml")
    if not isinstance(cfg, DictConfig):
        return None
    return OmegaConf.select(cfg, key, default=None, throw_on_resolution_failure=False)


def _seed(job_dir: Path, overrides: list[str]) -> int | None:
    for line in overrides:
        parsed = parse_override(line)
        if parsed and parsed[0] == "seed":
            try:
                return int(parsed[1])
            except ValueError:
                return None
    saved = _saved(job_dir, "seed")
    return int(saved) if isinstance(saved, int) and not isinstance(saved, bool) else None


def _overrides(job_dir: Path) -> list[str]:
    loaded = _load_yaml(job_dir / ".hydra" / "overrides.yaml")
    return [str(x) for x in loaded] if loaded is not None and OmegaConf.is_list(loaded) else []


def _load_job(job_dir: Path) -> JobResult:
    overrides = _overrides(job_dir)
    seed = _seed(job_dir, overrides)
    saved = _saved_report(job_dir)
    dataset = _saved(job_dir, "data.name")
    dataset = None if dataset is None else str(dataset)
    base = {"seed": seed, "reference": saved.get("reference"), "dataset": dataset}
    metrics_file = job_dir / "metrics.json"
    if not metrics_file.is_file():
        return JobResult(job_dir, overrides, "missing", saved.get("table"), saved.get("row"),
                         error="no metrics.json: killed, still running or never ran", **base)
    try:
        metrics = json.loads(metrics_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        return JobResult(job_dir, overrides, "failed", saved.get("table"), saved.get("row"),
                         error=f"unreadable metrics.json: {e}", **base)
    if not isinstance(metrics, dict):
        return JobResult(job_dir, overrides, "failed", saved.get("table"), saved.get("row"),
                         error=f"metrics.json holds a {type(metrics).__name__}, not the engine's record", **base)
    report = metrics.get("report") if isinstance(metrics.get("report"), dict) else {}
    table = report.get("table") or saved.get("table")
    row = report.get("row") or saved.get("row")
    base["reference"] = report.get("reference") or base["reference"]
    base["dataset"] = metrics.get("dataset") or dataset
    status = str(metrics.get("status", "ok"))
    error = metrics.get("error")
    job = JobResult(job_dir, overrides, status, None if table is None else str(table),
                    None if row is None else str(row), metrics, None if error is None else str(error), **base)
    if status == "ok" and not job.scored:
        job.status = "no results"
        job.error = (f"metrics.json has no SC IoU / mIoU (task={metrics.get('task', '?')}; the report needs "
                     "task=train or task=eval)")
    return job


def _hydra_job_dirs(sweep_dir: Path) -> list[Path]:
    try:
        dirs = [d for d in sweep_dir.iterdir() if d.is_dir() and (d / ".hydra").is_dir()]
    except OSError as e:
        raise SweepError(f"cannot read {sweep_dir}: {e.strerror or e}") from None
    dirs.sort(key=lambda d: (not d.name.isdigit(), int(d.name) if d.name.isdigit() else 0, d.name))
    return dirs


def collect(sweep_dir: str | Path) -> list[JobResult]:
    """Every job of a sweep, in job-number order; a :class:`SweepError` for a directory that is no sweep."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.exists():
        raise SweepError(f"sweep directory {sweep_dir} does not exist")
    if not sweep_dir.is_dir():
        raise SweepError(f"{sweep_dir} is a file, not a sweep directory (multirun/<date>/<time>)")
    jobs = _hydra_job_dirs(sweep_dir)
    if not jobs:
        if (sweep_dir / ".hydra").is_dir() or (sweep_dir / "metrics.json").is_file():
            raise SweepError(f"{sweep_dir} is the directory of a single run, not a sweep: its scores are in "
                             f"{sweep_dir / 'metrics.json'} (a table: task=eval ckpt={sweep_dir}); report the "
                             "multirun directory above its job directories")
        subs = [d for d in _safe_children(sweep_dir) if _hydra_job_dirs_quiet(d)]
        hint = f"; sweeps below it: {', '.join(str(d) for d in subs[:3])}" if subs else ""
        raise SweepError(f"{sweep_dir} contains no Hydra job directories (<num>/.hydra): not a sweep directory "
                         f"(python -m vg3s --multirun ... writes multirun/<date>/<time>){hint}")
    return [_load_job(d) for d in jobs]


def _safe_children(d: Path) -> list[Path]:
    try:
        return sorted(p for p in d.iterdir() if p.is_dir())
    except OSError:
        return []


def _hydra_job_dirs_quiet(d: Path) -> bool:
    return any((p / ".hydra").is_dir() for p in _safe_children(d))


def _sweep_overrides(sweep_dir: Path) -> list[str]:
    """The sweep's own command line and sweeper params as override strings (``adapter=hgfa,dpt``)."""
    cfg = _load_yaml(sweep_dir / "multirun.yaml")
    if not isinstance(cfg, DictConfig):
        return []
    out = []
    task = OmegaConf.select(cfg, "hydra.overrides.task", default=None, throw_on_resolution_failure=False)
    if OmegaConf.is_list(task):
        out += [str(x) for x in task]
    params = OmegaConf.select(cfg, "hydra.sweeper.params", default=None, throw_on_resolution_failure=False)
    if isinstance(params, DictConfig):
        out += [f"{k}={v}" for k, v in params.items()]
    return out


def swept_keys(sweep_dir: str | Path, jobs: list[JobResult]) -> list[str]:
    """The override keys a sweep varied, in command-line order: keys whose value differs between its jobs, and
    keys its ``multirun.yaml`` sweeps (so a partial sweep whose other jobs never started still names them)."""
    order: dict[str, None] = {}
    values: dict[str, set[str | None]] = {}
    for job in jobs:
        for key in job.params:
            order.setdefault(key, None)
    for job in jobs:
        params = job.params
        for key in order:
            values.setdefault(key, set()).add(params.get(key))
    swept = {k for k, v in values.items() if len(v) > 1}
    lines = _sweep_overrides(Path(sweep_dir))
    if lines:
        try:
            from hydra.core.override_parser.overrides_parser import OverridesParser

            parsed = OverridesParser.create().parse_overrides(lines)
        except Exception:  # noqa: BLE001 - an unparsable multirun.yaml: the jobs' differences alone
            parsed = []
        for o in parsed:
            key = o.key_or_group
            if o.is_sweep_override() and key != "hydra" and not key.startswith(("hydra.", "hydra/")):
                order.setdefault(key, None)
                swept.add(key)
    return [k for k in order if k in swept]
