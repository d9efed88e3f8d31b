"""A self-contained HTML viewer of one predicted sample: voxels (prediction / ground truth), Gaussians, cameras.

One file, no network at view time: three.js (r188, MIT, ``static/three.bundle.min.js``: the classes the viewer
uses and ``OrbitControls``, bundled by esbuild as ``static/README.md`` describes), the viewer script and the
sample's data (base64 typed arrays in a JSON block, camera thumbnails as JPEG data URIs) are inlined.

Voxels: one mesh per class and grid (prediction, ground truth) of the faces that another class or free space
borders (:func:`vg3s.viz.voxels.class_faces`: Python sends each such voxel's index and a 6-bit face mask, the
page builds the quads), so a solid block costs its surface only and hiding a class opens no holes. Merged face
meshes measured ~5x faster than one instanced cube per voxel on Chromium's software renderer (SwiftShader)
with the same triangles (docs/viewer.md). Gaussians: one ``InstancedMesh`` of an icosphere per class, each
instance scaled and rotated by the Gaussian's scales and quaternion.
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
from vg3s.viz.voxels import DIRECTIONS, class_faces, drawn_mask, face_corners

__all__ = ["MAX_FACES", "MAX_GAUSSIANS", "viewer_data", "viewer_html", "write_viewer"]

#: most voxel faces one viewer draws (prediction and ground truth together; 2 triangles and 4 vertices, ~100 bytes
#: of GPU buffers, each). The paper's grid with ~100k occupied voxels needs ~200k (docs/viewer.md); 2M faces are
#: 4M triangles and ~200 MB of buffers, about what a laptop GPU keeps interactive, while the page's file grows
#: by ~6.7 bytes a voxel (base64 uint32 index + uint8 face mask).
MAX_FACES = 2_000_000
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


def _face_sets(faces: dict[int, tuple[np.ndarray, np.ndarray]]) -> dict[str, dict[str, str]]:
    return {str(c): {"index": _b64(i.astype("<u4")), "mask": _b64(m.astype(np.uint8))} for c, (i, m) in faces.items()}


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


def viewer_data(scene: Scene, max_faces: int = MAX_FACES, max_gaussians: int = MAX_GAUSSIANS) -> dict[str, Any]:
    """The JSON the viewer script reads (see ``static/viewer.js``); raises :class:`DataError` for a scene larger
    than the limits."""
    spec, grid = scene.spec, scene.grid
    grids = {"prediction": scene.prediction, "ground_truth": scene.ground_truth}
    for name, labels in grids.items():
        if labels is not None and labels.shape != grid.shape:
            raise DataError(f"{scene.token}: {name} has shape {list(labels.shape)}, the grid is {list(grid.shape)}")
    shown = {k: class_faces(v, spec) for k, v in grids.items() if v is not None}
    total = sum(int(np.unpackbits(m).sum()) for s in shown.values() for _, m in s.values())
    if total > max_faces:
        raise DataError(f"{scene.token}: {total} voxel faces to draw exceed the viewer's limit of {max_faces} (2 "
                        "triangles each; beyond it the page stops being interactive without a fast GPU): open the "
                        "voxel PLYs in a desktop viewer, or raise the limit (python -m vg3s view --max-faces N)")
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
        # the quad of each face direction (bit d of a mask), corners counter-clockwise seen from outside
        "faces": [{"corners": face_corners(a, s).tolist(), "normal": [float(s) if i == a else 0.0 for i in range(3)]}
                  for a, s in DIRECTIONS],
        "classes": classes,
        "prediction": _face_sets(shown["prediction"]),
        "ground_truth": _face_sets(shown["ground_truth"]) if "ground_truth" in shown else None,
        "gaussians": None if g is None else {"count": len(g.opacities), "classes": _gaussian_sets(g)},
        "cameras": [{"name": n, "src": _jpeg_uri(img)} for n, img in scene.cameras],
        "metrics": {k: _finite(scene.metrics[k]) for k in ("sc_iou", "ssc_miou") if k in scene.metrics},
    }


def _static(name: str) -> str:
    return resources.files("vg3s.viz").joinpath("static", name).read_text(encoding="utf-8")


def viewer_html(scene: Scene, **limits: int) -> str:
    """The viewer page of ``scene`` (``limits``: ``max_faces`` / ``max_gaussians`` of :func:`viewer_data`)."""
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
