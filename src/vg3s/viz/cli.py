"""``python -m vg3s view RUN_DIR [--sample ID]``: write (and print the paths of) the viewers of a run's predictions.

Reads the scene bundles ``task=predict`` leaves in ``RUN_DIR/predictions/`` (``<token>_scene.npz``) and writes
``RUN_DIR/viewer/<token>.html`` (or ``--out``); needs neither the model nor the data set.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vg3s.errors import DataError
from vg3s.viz.scene import SCENE_SUFFIX, Scene
from vg3s.viz.viewer import MAX_FACES, MAX_GAUSSIANS, write_viewer

__all__ = ["main", "view", "screenshot"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vg3s view", description="write the interactive HTML viewer of a run's "
                                "predictions (one file per sample, no network needed to open it)")
    p.add_argument("run_dir", type=Path, help="a task=predict run directory")
    p.add_argument("--sample", help="only this sample (its token, as in predictions/<token>.npy)")
    p.add_argument("--out", type=Path, help="output file (with --sample; default RUN_DIR/viewer/<token>.html)")
    p.add_argument("--max-faces", type=int, default=MAX_FACES,
                   help="most voxel faces one page draws (default: %(default)s)")
    p.add_argument("--max-gaussians", type=int, default=MAX_GAUSSIANS,
                   help="most Gaussians one page draws (default: %(default)s)")
    p.add_argument("--screenshot", type=Path, help="also save a PNG of the page (one sample; side by side, with the "
                   "Gaussians), drawn by headless Chromium (needs chromium and websocket-client)")
    return p


def screenshot(page: str | Path, png: str | Path, size: tuple[int, int] = (1600, 900)) -> Path:
    """A PNG of viewer ``page`` as headless Chromium draws it: side by side, Gaussians shown."""
    from vg3s.fileio import atomic_write_bytes
    from vg3s.viz.browser import Chromium

    with Chromium(*size, timeout=300) as browser:
        browser.open(page, "window.vg3sViewer && window.vg3sViewer.ready")
        browser.evaluate("document.querySelector('input[value=both]').click(); "
                         "document.getElementById('show-gaussians').click()")
        image = browser.screenshot()
        if browser.errors:
            raise DataError(f"{page}: the page reported errors: {'; '.join(browser.errors)}")
    atomic_write_bytes(png, image)
    return Path(png)


def view(run_dir: str | Path, sample: str | None = None, out: str | Path | None = None,
         max_faces: int = MAX_FACES, max_gaussians: int = MAX_GAUSSIANS) -> list[Path]:
    """Write the viewer of each predicted sample of ``run_dir`` (only ``sample`` when given); returns the paths.

    A sample beyond the viewer's limits gets no page; the others do, then a :class:`DataError` names it.
    """
    run_dir = Path(run_dir)
    pred_dir = run_dir / "predictions"
    if not run_dir.is_dir():
        raise DataError(f"{run_dir} is not a directory: pass the run directory of a task=predict run")
    bundles = {p.name[: -len(SCENE_SUFFIX)]: p for p in sorted(pred_dir.glob(f"*{SCENE_SUFFIX}"))}
    if not bundles:
        old = "its predictions predate the viewer or had predict.viewer=false; " if any(pred_dir.glob("*.npy")) else ""
        raise DataError(f"{run_dir} has no viewer data (predictions/<token>{SCENE_SUFFIX}): {old}run python -m vg3s "
                        f"+vfm=... +adapter=... task=predict ckpt=CHECKPOINT run_dir={run_dir} first")
    if sample is not None:
        if sample not in bundles:
            names = sorted(bundles)
            listed = ", ".join(names[:10]) + (f" and {len(names) - 10} more" if len(names) > 10 else "")
            raise DataError(f"{run_dir} has no predicted sample {sample!r}; its samples are {listed}")
        bundles = {sample: bundles[sample]}
    if out is not None and len(bundles) != 1:
        raise DataError(f"--out names one file but {run_dir} has {len(bundles)} samples: add --sample ID")
    written, problems = [], []
    for token, bundle in bundles.items():
        path = Path(out) if out is not None else run_dir / "viewer" / f"{token}.html"
        try:  # each page is written whole or not at all; a sample beyond the limits does not stop the others
            written.append(write_viewer(Scene.load(bundle), path, max_faces=max_faces, max_gaussians=max_gaussians))
        except DataError as e:
            problems.append(str(e))
    if problems:
        done = f" (wrote the other {len(written)})" if written else ""
        raise DataError("; ".join(problems) + done)
    return written


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    pages = view(args.run_dir, args.sample, args.out, args.max_faces, args.max_gaussians)
    if args.screenshot is not None and len(pages) != 1:
        raise DataError(f"--screenshot draws one page but {args.run_dir} has {len(pages)} samples: add --sample ID")
    for path in pages:
        print(path)
    if args.screenshot is not None:
        print(screenshot(pages[0], args.screenshot))
    return 0
