"""A self-contained HTML viewer of one predicted sample: voxels (prediction / ground truth), Gaussians, cameras.

One file, no network at view time: three.js (r188, MIT, ``static/three.bundle.min.js``: the classes the viewer
uses and ``OrbitControls``, bundled by esbuild as ``static/README.md`` describes), the viewer script and the
sample's data (base64 typed arrays in a JSON block, camera thumbnails as JPEG data URIs) are inlined.

Rendering is instanced: one ``InstancedMesh`` of a cube per class and per grid (prediction, ground truth), one
of an icosphere per class for the Gaussians; a voxel whose six neighbours all hold its own class is left out
(:func:`vg3s.viz.voxels.visible_voxels`), so a solid block costs its surface only.
"""

from __future__ import annotations

import base64
import io
import json
import re
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from vg3s.errors import DataError
from vg3s.fileio import atomic_write_text
from vg3s.viz.scene import SampleGaussians, Scene
from vg3s.viz.voxels import drawn_mask, visible_voxels

__all__ = ["MAX_VOXELS", "MAX_GAUSSIANS", "viewer_data", "viewer_html", "write_viewer"]

#: most voxel instances one viewer draws (prediction and ground truth together). Each is a 12-triangle cube:
#: 1M instances are 12M triangles, where a laptop GPU stays interactive and Chromium's software rasteriser
#: (no GPU) drops below a frame per second; the file grows by ~5.3 bytes a voxel (base64 uint32).
MAX_VOXELS = 1_000_000
#: most Gaussians drawn (80-triangle icospheres: 200k are 16M triangles; the paper's model has 25,600)
MAX_GAUSSIANS = 200_000


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def _jpeg_uri(img: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8)).save(buf, format="JPEG", quality=85)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _finite(v: Any) -> float | None:
    """A metric for JSON: NaN (an IoU of a class in neither grid) becomes null, which JSON can hold."""
    return float(v) if v is not None and np.isfinite(v) else None


def _gaussian_sets(g: SampleGaussians) -> dict[str, str]:
    """Per class (most probable label), ``[n, 11]`` float32 rows ``mean, scale, quaternion wxyz, opacity``,
    by opacity descending (the viewer's slider then sets each mesh's instance count)."""
    rows = np.concatenate([g.means, g.scales, g.rotations, g.opacities[:, None]], axis=1).astype("<f4")
    labels = g.labels
    out = {}
    for c in np.unique(labels):
        sel = rows[labels == c]
        out[str(int(c))] = _b64(sel[np.argsort(-sel[:, 10], kind="stable")])
    return out


def viewer_data(scene: Scene, max_voxels: int = MAX_VOXELS, max_gaussians: int = MAX_GAUSSIANS) -> dict[str, Any]:
    """The JSON the viewer script reads (see ``static/viewer.js``); raises :class:`DataError` for a scene larger
    than the limits."""
    spec, grid = scene.spec, scene.grid
    grids = {"prediction": scene.prediction, "ground_truth": scene.ground_truth}
    for name, labels in grids.items():
        if labels is not None and labels.shape != grid.shape:
            raise DataError(f"{scene.token}: {name} has shape {list(labels.shape)}, the grid is {list(grid.shape)}")
    shown = {k: visible_voxels(v, spec) for k, v in grids.items() if v is not None}
    total = sum(len(i) for s in shown.values() for i in s.values())
    if total > max_voxels:
        raise DataError(f"{scene.token}: {total} voxels to draw exceed the viewer's limit of {max_voxels} (12 "
                        "triangles each; beyond it the page stops being interactive without a fast GPU): open the "
                        "voxel PLYs in a desktop viewer, or raise the limit (python -m vg3s view --max-voxels N)")
    g = scene.gaussians
    if g is not None and len(g.opacities) > max_gaussians:
        raise DataError(f"{scene.token}: {len(g.opacities)} Gaussians exceed the viewer's limit of {max_gaussians}: "
                        "open the Gaussian PLY in a splat viewer, or raise it (python -m vg3s view --max-gaussians N)")
    counts = {k: np.bincount(v[drawn_mask(v, spec)].ravel(), minlength=spec.num_labels) for k, v in grids.items()
              if v is not None}
    iou = scene.metrics.get("per_class_iou", {})
    classes = []
    for c in range(spec.empty_label):
        if c == spec.ignore_label:
            continue
        entry = {"id": c, "name": spec.class_names[c], "color": "#{:02x}{:02x}{:02x}".format(*spec.colors[c]),
                 "pred": int(counts["prediction"][c]),
                 "gt": int(counts["ground_truth"][c]) if "ground_truth" in counts else None}
        value = _finite(iou.get(spec.class_names[c]))
        if value is not None:
            entry["iou"] = value
        classes.append(entry)
    return {
        "token": scene.token,
        "grid": {"shape": list(grid.shape), "lower": list(grid.lower), "voxel_size": grid.voxel_size},
        "forward": [float(v) for v in scene.forward],
        "classes": classes,
        "prediction": {str(c): _b64(i.astype("<u4")) for c, i in shown["prediction"].items()},
        "ground_truth": ({str(c): _b64(i.astype("<u4")) for c, i in shown["ground_truth"].items()}
                         if "ground_truth" in shown else None),
        "gaussians": None if g is None else {"count": len(g.opacities), "classes": _gaussian_sets(g)},
        "cameras": [{"name": n, "src": _jpeg_uri(img)} for n, img in scene.cameras],
        "metrics": {k: _finite(scene.metrics[k]) for k in ("sc_iou", "ssc_miou") if k in scene.metrics},
    }


def _static(name: str) -> str:
    return resources.files("vg3s.viz").joinpath("static", name).read_text(encoding="utf-8")


def viewer_html(scene: Scene, **limits: int) -> str:
    """The viewer page of ``scene`` (``limits``: ``max_voxels`` / ``max_gaussians`` of :func:`viewer_data`)."""
    # "</" inside the JSON would end its <script> element early; "<\/" is the same JSON string
    data = json.dumps(viewer_data(scene, **limits), separators=(",", ":")).replace("</", "<\\/")
    parts = {"DATA": data, "THREE": _static("three.bundle.min.js"), "VIEWER": _static("viewer.js")}
    # one pass, so nothing inserted is searched for markers again
    return re.sub(r"@@(DATA|THREE|VIEWER)@@", lambda m: parts[m.group(1)], _static("viewer.html"))


def write_viewer(scene: Scene, path: str | Path, **limits: int) -> Path:
    """Write the viewer page of ``scene`` to ``path`` (atomically; checks the limits before writing)."""
    path = Path(path)
    atomic_write_text(path, viewer_html(scene, **limits))
    return path
