"""``python -m vg3s report SWEEP_DIR [--table NAME] [--preset demo|paper] [--reference ROW] [--out DIR]``.

Any multirun directory: a preset's sweep is laid out as its paper table, any other sweep by the overrides that
differ between its jobs. A directory it cannot report (missing, not a sweep, jobs of several tables) is one line
on stderr, exit status 2; never a traceback.
"""

from __future__ import annotations

import argparse
import sys

from vg3s.errors import VG3SError

from .collect import collect
from .paper import TABLES
from .tables import ADHOC, write_report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m vg3s report",
        description="Write table.md / table.csv / table.png for a sweep directory: per row n, mean ± std of SC IoU "
                    "and mIoU, and against the reference row the difference, its 95 %% CI and Welch's t-test.")
    parser.add_argument("sweep_dir", help="a Hydra multirun directory (multirun/<date>/<time>)")
    parser.add_argument("--table", choices=[*sorted(TABLES), ADHOC],
                        help=f"paper table (default: read from the jobs; '{ADHOC}': rows by the swept overrides)")
    parser.add_argument("--preset", choices=["demo", "paper"], help="preset of the runs (default: read from the jobs)")
    parser.add_argument("--reference", metavar="ROW",
                        help="the row the others are compared with: a row key (hgfa, K=4, adapter=hgfa) or a swept "
                             "value (hgfa); default: report.reference, else the table's, else the first row")
    parser.add_argument("--out", metavar="DIR",
                        help="write the report there instead of into SWEEP_DIR (e.g. the same sweep against another "
                             "--reference, next to the committed report)")
    parser.add_argument("--traceback", action="store_true", help="show the traceback of an unexpected error")
    args = parser.parse_args(argv)
    try:
        paths = write_report(args.sweep_dir, collect(args.sweep_dir), args.table, args.preset, args.reference,
                             args.out)
    except VG3SError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - a user's directory never ends in a traceback (unless asked for)
        if args.traceback:
            raise
        print(f"error: could not report {args.sweep_dir}: {type(e).__name__}: {e} (--traceback shows where; "
              "please report it as a vg3s bug)", file=sys.stderr)
        return 1
    print(paths["md"].read_text())
    print("wrote " + ", ".join(str(p) for p in dict.fromkeys(paths.values())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
