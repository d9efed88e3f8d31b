"""Command line: ``python -m vg3s`` (also installed as ``vg3s``).

Subcommands (handled before Hydra sees the arguments)::

    python -m vg3s plugins                 # table of installed VFM / adapter / dataset plugins
    python -m vg3s data generate|show ...  # synthetic data tools (see `python -m vg3s data -h`)
    python -m vg3s report SWEEP_DIR        # paper-style tables from a multirun directory
    python -m vg3s pretrain ...            # pretrain a small VFM on synthetic data (demo weights)
    python -m vg3s probe +vfm=NAME         # one VFM forward on a data sample: token shapes and timing
    python -m vg3s weights list|download  # official VFM checkpoints: cache state, download ahead of a job
    python -m vg3s view RUN_DIR [--sample ID]  # interactive HTML viewer of a task=predict run's samples

Everything else is the Hydra app::

    python -m vg3s +vfm=vggt +adapter=hgfa [key=value ...]
    python -m vg3s --multirun +experiment=table4 seeds=3    # seeds=N: seed=0,...,N-1 (any sweep)
"""

from __future__ import annotations

import importlib
import sys

from vg3s.errors import VG3SError
from vg3s.registry import check_all
from vg3s.system.threads import apply_thread_policy


def plugins_table() -> str:
    """The ``python -m vg3s plugins`` table (loads each plugin's light config class)."""
    rows = [("group", "name", "distribution", "version", "target", "status")]
    for info, status, target in check_all():
        rows.append((info.group, info.name, info.dist, info.version, target, status))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _plugins(argv: list[str]) -> int:
    print(plugins_table())
    print("\nRun one pipeline with: python -m vg3s +vfm=NAME +adapter=NAME [data=NAME]")
    return 0


#: subcommands implemented elsewhere: name -> module with ``main(argv) -> int`` (imported on use)
SUBCOMMAND_MODULES = {"data": "vg3s.data.cli", "report": "vg3s.report.cli", "pretrain": "vg3s.vfm.pretrain.cli",
                      "doctor": "vg3s.engine.doctor",
                      "probe": "vg3s.engine.probe", "weights": "vg3s.vfm.hub_cli", "view": "vg3s.viz.cli"}


def _subcommand(name: str, argv: list[str]) -> int:
    if name == "plugins":
        return _plugins(argv)
    return importlib.import_module(SUBCOMMAND_MODULES[name]).main(argv)


def _hydra_app() -> int:
    import hydra

    from vg3s.registry.compose import check_command_line, expand_seeds
    from vg3s.registry.hydra import conf_dir, register_configs

    register_configs()
    sys.argv[1:] = expand_seeds(sys.argv[1:])  # seeds=N -> seed=0,...,N-1 (what Hydra and the jobs see)
    check_command_line(sys.argv[1:])  # every bad choice, key and value at once, before Hydra stops at the first

    @hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="config")
    def _task(cfg) -> float | None:
        from vg3s.engine.app import run

        try:
            return run(cfg)
        except VG3SError as e:  # Hydra would print it with a hint about tracebacks; it is the user's to fix
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2) from None

    _task()
    return 0


def main() -> None:
    """``vg3s`` / ``python -m vg3s``: a :class:`~vg3s.errors.VG3SError` is printed as its message alone (exit
    status 2: bad input the message tells how to fix); any other exception keeps its traceback (a bug)."""
    apply_thread_policy()  # before anything imports torch: libgomp reads its wait policy once, when loaded
    argv = sys.argv[1:]
    try:
        if argv and (argv[0] == "plugins" or argv[0] in SUBCOMMAND_MODULES):
            code = _subcommand(argv[0], argv[1:])
        else:
            code = _hydra_app()
    except VG3SError as e:
        print(f"error: {e}", file=sys.stderr)
        code = 2
    sys.exit(code)


if __name__ == "__main__":
    main()
