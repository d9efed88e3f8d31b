"""The viewer at the paper's grid: file size and frame rate in headless Chromium.

A 200 x 200 x 16 scene (0.5 m voxels, nuScenes classes) with ~100k occupied voxels -- road, sidewalk and
terrain layers, building and vegetation blocks, cars -- for prediction and ground truth, and 25,600 Gaussians
(the paper's J). Chromium draws on SwiftShader, its software rasteriser (no GPU here): a GPU browser is much
faster. The frame rate is ``requestAnimationFrame`` frames per second while the camera orbits (every frame
redraws the whole scene).

    .venv/bin/python benchmarks/bench_viewer.py [--seconds 5] [--size 1280x800]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from vg3s.data.nuscenes import SURROUNDOCC_LABELS as SPEC
from vg3s.interfaces import VoxelGrid
from vg3s.system.host import host_line
from vg3s.viz.browser import Chromium
from vg3s.viz.scene import SampleGaussians, Scene
from vg3s.viz.viewer import write_viewer
from vg3s.viz.voxels import class_faces, drawn_mask

GRID = VoxelGrid()  # the paper's: (-50, -50, -5, 50, 50, 3) at 0.5 m


def street(seed: int) -> np.ndarray:
    """``[200, 200, 16]`` labels: ground layers everywhere, ~100k occupied voxels in all."""
    rng = np.random.default_rng(seed)
    lab = np.full(GRID.shape, SPEC.empty_label, dtype=np.uint8)
    x = np.arange(200)[:, None]
    lab[:, :, 5] = np.where(np.abs(x - 100) < 16, SPEC.label_of("driveable_surface"),
                            np.where(np.abs(x - 100) < 24, SPEC.label_of("sidewalk"), SPEC.label_of("terrain")))
    for _ in range(70):  # buildings along both sides
        x0 = int(rng.choice([rng.integers(0, 60), rng.integers(140, 185)]))
        y0, w, d, h = (int(v) for v in (rng.integers(0, 185), rng.integers(6, 15), rng.integers(6, 15),
                                        rng.integers(4, 10)))
        lab[x0:x0 + w, y0:y0 + d, 6:6 + h] = SPEC.label_of("manmade")
    for _ in range(120):  # trees
        x0, y0 = int(rng.choice([rng.integers(60, 75), rng.integers(125, 140)])), int(rng.integers(0, 196))
        lab[x0:x0 + 3, y0:y0 + 3, 6:6 + int(rng.integers(3, 8))] = SPEC.label_of("vegetation")
    for _ in range(60):  # cars on the road
        x0, y0 = int(rng.integers(86, 110)), int(rng.integers(0, 190))
        lab[x0:x0 + 4, y0:y0 + 9, 6:9] = SPEC.label_of("car")
    return lab


def gaussians(j: int, seed: int) -> SampleGaussians:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(j, 4))
    lo, hi = np.asarray(GRID.pc_range[:3]), np.asarray(GRID.pc_range[3:])
    return SampleGaussians(rng.uniform(lo, hi, (j, 3)).astype(np.float32),
                           rng.uniform(0.1, 0.9, (j, 3)).astype(np.float32),
                           (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32),
                           rng.uniform(0, 1, j).astype(np.float32),
                           rng.dirichlet(np.ones(SPEC.num_logits), j).astype(np.float32))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--size", default="1280x800")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    pred, gt = street(0), street(1)
    cams = [(n, np.full((160, 284, 3), 128, dtype=np.uint8)) for n in SPEC.camera_names]
    scene = Scene("paper-grid", SPEC, GRID, pred, gt, gaussians(25_600, 2), cams, {"sc_iou": 0.4, "ssc_miou": 0.2})
    occupied = [int(drawn_mask(v, SPEC).sum()) for v in (pred, gt)]
    shown = [sum(int(np.unpackbits(m).sum()) for _, m in class_faces(v, SPEC).values()) for v in (pred, gt)]
    print(host_line())
    print(f"occupied voxels: prediction {occupied[0]}, ground truth {occupied[1]}; faces drawn: {shown[0]}, "
          f"{shown[1]}; Gaussians 25600")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        path = write_viewer(scene, Path(tmp) / "viewer.html")
        print(f"file: {path.stat().st_size / 2**20:.2f} MiB, written in {time.perf_counter() - t0:.1f} s")
        with Chromium(w, h, timeout=300) as browser:
            t0 = time.perf_counter()
            browser.open(path, "window.vg3sViewer && window.vg3sViewer.ready")
            print(f"page ready in {time.perf_counter() - t0:.1f} s; renderer: "
                  + str(browser.evaluate("(() => { const g = document.createElement('canvas').getContext('webgl2'); "
                                         "const e = g.getExtension('WEBGL_debug_renderer_info'); "
                                         "return g.getParameter(e.UNMASKED_RENDERER_WEBGL); })()")))
            for label, js in (("prediction voxels", ""),
                              ("side by side (prediction + ground truth)",
                               "document.querySelector('input[value=both]').click();"),
                              ("side by side + Gaussians (opacity >= 0.1)",
                               "document.getElementById('show-gaussians').click();")):
                browser.evaluate(js or "0")
                fps = browser.evaluate(f"window.vg3sViewer.spin({args.seconds})", await_promise=True)
                print(f"{label}: {fps:.1f} frames/s at {w} x {h}")
            assert not browser.errors, browser.errors


if __name__ == "__main__":
    main()
