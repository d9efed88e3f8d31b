"""The HTML viewer: self-contained, its data decodes to the scene, its limits, and a real headless browser."""

from __future__ import annotations

import base64
import io
import json
import re

import numpy as np
import pytest

from tests.viz.conftest import SPEC
from vg3s.errors import DataError
from vg3s.viz.browser import Chromium, find_chromium
from vg3s.viz.scene import Scene
from vg3s.viz.viewer import viewer_html, write_viewer
from vg3s.viz.voxels import class_faces


def _data(html: str) -> dict:
    block = re.search(r'<script type="application/json" id="vg3s-data">(.*?)</script>', html, re.S).group(1)
    return json.loads(block)


def test_the_page_needs_no_network(scene, tmp_path):
    html = write_viewer(scene, tmp_path / "v.html").read_text()
    # nothing the browser would fetch: no external script / style / image / frame, no module imports
    assert not re.search(r"""<(script|link|img|iframe)[^>]+(src|href)\s*=\s*["']?(https?:)?//""", html, re.I)
    assert "<link" not in html and not re.search(r"\bimport\s*\(|\bimport\s+[\w{*]", html.split("<script>")[-1])
    assert html.count("<script") == 3 and "OrbitControls" in html and "@@" not in html


def test_the_embedded_data_is_the_scene(scene):
    d = _data(viewer_html(scene))
    assert d["grid"] == {"shape": [16, 16, 4], "lower": [-8.0, -8.0, -2.0], "voxel_size": 1.0}
    for key, labels in (("prediction", scene.prediction), ("ground_truth", scene.ground_truth)):
        expected = class_faces(labels, SPEC)
        assert {int(c) for c in d[key]} == expected.keys()
        for c, (index, mask) in expected.items():
            assert (np.frombuffer(base64.b64decode(d[key][str(c)]["index"]), dtype="<u4") == index).all()
            assert (np.frombuffer(base64.b64decode(d[key][str(c)]["mask"]), dtype=np.uint8) == mask).all()
    assert [f["normal"] for f in d["faces"]] == [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]]
    rows = {c: np.frombuffer(base64.b64decode(b), dtype="<f4").reshape(-1, 11)
            for c, b in d["gaussians"]["classes"].items()}
    assert sum(len(r) for r in rows.values()) == d["gaussians"]["count"] == 40
    for r in rows.values():
        assert (np.diff(r[:, 10]) <= 0).all()  # by opacity, descending: the slider cuts a prefix
    assert [c["name"] for c in d["classes"]] == ["red", "green", "blue"]  # not the ignored noise, not empty
    blue = d["classes"][2]
    assert blue["color"] == "#0000ff" and blue["pred"] == 0 and blue["gt"] == 48 and blue["iou"] == 0.0
    assert d["metrics"] == {"sc_iou": 0.5, "ssc_miou": None}  # NaN is not JSON
    assert [c["name"] for c in d["cameras"]] == ["CAM_0", "CAM_1", "CAM_2"]
    assert all(c["src"].startswith("data:image/jpeg;base64,") for c in d["cameras"])


def test_a_scene_beyond_the_limits_writes_nothing(scene, tmp_path):
    with pytest.raises(DataError, match=r"voxel faces to draw exceed the viewer's limit of 100 .*--max-faces"):
        write_viewer(scene, tmp_path / "v.html", max_faces=100)
    with pytest.raises(DataError, match=r"40 Gaussians exceed the viewer's limit of 10"):
        write_viewer(scene, tmp_path / "v.html", max_gaussians=10)
    assert not list(tmp_path.iterdir())


def test_the_bundle_round_trips(scene, tmp_path):
    back = Scene.load(scene.save(tmp_path / "s_scene.npz"))
    assert back.token == scene.token and back.spec == scene.spec and back.grid == scene.grid
    assert (back.prediction == scene.prediction).all() and (back.ground_truth == scene.ground_truth).all()
    np.testing.assert_array_equal(back.gaussians.rotations, scene.gaussians.rotations)
    assert [n for n, _ in back.cameras] == [n for n, _ in scene.cameras] and back.forward == scene.forward
    assert back.metrics["sc_iou"] == 0.5


def _pixels_near(img: np.ndarray, rgb: tuple[int, int, int]) -> int:
    """Pixels whose colour is ``rgb`` under some shading (the same hue, 35..100 % as bright)."""
    c = np.asarray(rgb, dtype=np.float64)
    px = img[..., :3].astype(np.float64)
    k = (px @ c) / (c @ c)  # the brightness factor that fits best
    return int(((k > 0.35) & (k < 1.05) & (np.abs(px - k[..., None] * c).max(-1) < 28)).sum())


@pytest.mark.skipif(find_chromium() is None, reason="no Chromium (apt-get install chromium, or set VG3S_CHROMIUM)")
def test_headless_chromium_draws_the_voxels_offline(scene, tmp_path):
    pytest.importorskip("websocket", reason="websocket-client is not installed (pip install 'vg3s[viz]')")
    from PIL import Image

    path = write_viewer(scene, tmp_path / "v.html")
    with Chromium(900, 600) as browser:
        browser.open(path, "window.vg3sViewer && window.vg3sViewer.ready")
        shots = {"pred": browser.screenshot()}
        browser.evaluate("document.querySelector('input[value=gt]').click()")
        shots["gt"] = browser.screenshot()
        title, errors, requests = browser.evaluate("document.title"), browser.errors, browser.requests
    assert errors == [] and title == "vg3s viewer: scene-0001"
    assert [u for u in requests if not u.startswith(("file://", "data:"))] == []
    img = {k: np.asarray(Image.open(io.BytesIO(v)).convert("RGB")) for k, v in shots.items()}
    canvas = {k: v[140:, 260:] for k, v in img.items()}  # right of the panel, below the cameras
    assert canvas["pred"].std() > 10  # not blank
    red, green, blue = ((255, 0, 0), (0, 255, 0), (0, 0, 255))
    assert _pixels_near(canvas["pred"], red) > 2000 and _pixels_near(canvas["pred"], green) > 200
    assert _pixels_near(canvas["pred"], blue) == 0  # the blue block is in the ground truth only
    assert _pixels_near(canvas["gt"], blue) > 200 and _pixels_near(canvas["gt"], green) == 0
