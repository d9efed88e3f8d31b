"""What the exports and the viewer show of one sample, as numpy arrays, and its on-disk bundle.

``task=predict`` writes one bundle per sample (``predictions/<token>_scene.npz``, compressed numpy, no pickle);
``python -m vg3s view`` rebuilds the viewer from it without the model or the data set.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vg3s.data.cli import camera_layout
from vg3s.data.labels import LabelSpec
from vg3s.errors import DataError
from vg3s.fileio import atomic_path
from vg3s.interfaces import GaussianSet, VoxelGrid

__all__ = ["SampleGaussians", "Scene", "SCENE_SUFFIX", "camera_thumbnails", "driving_direction"]

#: file name suffix of a sample's bundle under ``predictions/``
SCENE_SUFFIX = "_scene.npz"


@dataclass
class SampleGaussians:
    """One sample's semantic Gaussians (activated values, LiDAR / ego frame).

    Attributes:
        means: ``[J, 3]`` metres.
        scales: ``[J, 3]`` metres, standard deviations along the local axes (> 0).
        rotations: ``[J, 4]`` unit quaternions ``(w, x, y, z)``, the convention of
            :func:`vg3s.occupancy.anchors.quaternion_to_rotation` (columns of ``R`` are the local axes).
        opacities: ``[J]`` in [0, 1].
        probs: ``[J, C]`` class probabilities over the labels ``0 .. C - 1`` (every label but empty).
    """

    means: np.ndarray
    scales: np.ndarray
    rotations: np.ndarray
    opacities: np.ndarray
    probs: np.ndarray

    @classmethod
    def of(cls, output: Any, sample: int = 0) -> SampleGaussians:
        """The Gaussians of batch element ``sample`` of a :class:`~vg3s.interfaces.GaussianSet`, or of the last
        block of anything with a ``gaussians`` list (``DecoderOutput``, ``ModelOutput``)."""
        g = output if isinstance(output, GaussianSet) else output.gaussians[-1]
        if not 0 <= sample < g.means.shape[0]:
            raise IndexError(f"sample {sample} is outside the batch of {g.means.shape[0]}")

        def arr(t) -> np.ndarray:
            return t[sample].detach().float().cpu().numpy()

        rot = arr(g.rotations)
        logits = arr(g.semantics)
        probs = np.exp(logits - logits.max(axis=-1, keepdims=True))
        return cls(arr(g.means), arr(g.scales), rot / np.linalg.norm(rot, axis=-1, keepdims=True),
                   arr(g.opacities), probs / probs.sum(axis=-1, keepdims=True))

    @property
    def labels(self) -> np.ndarray:
        """``[J]`` int64: the most probable class of each Gaussian."""
        return self.probs.argmax(axis=-1)

    def above(self, min_opacity: float) -> SampleGaussians:
        """The Gaussians whose opacity is at least ``min_opacity``."""
        keep = self.opacities >= min_opacity
        return SampleGaussians(self.means[keep], self.scales[keep], self.rotations[keep], self.opacities[keep],
                               self.probs[keep])


@dataclass
class Scene:
    """One predicted sample as the viewer shows it.

    Attributes:
        token: the sample's name (file names use it).
        spec: the dataset's labels (names, colours, empty / ignored labels).
        grid: the voxel grid of ``prediction`` / ``ground_truth``.
        prediction: ``[X, Y, Z]`` labels.
        ground_truth: ``[X, Y, Z]`` labels (ignored voxels: ``spec.ignore_label``), or ``None`` without labels.
        gaussians: the last decoder block's Gaussians, or ``None``.
        cameras: ``(name, uint8 [h, w, 3] image)`` per camera of the current frame, in display order.
        metrics: this sample's ``{"sc_iou", "ssc_miou", "per_class_iou": {name: iou}}`` (fractions), or ``{}``.
        forward: the driving direction ``(x, y)`` in the grid's frame (nuScenes' LiDAR frame: ``+y``), which
            the viewer's ego car and its first view follow.
    """

    token: str
    spec: LabelSpec
    grid: VoxelGrid
    prediction: np.ndarray
    ground_truth: np.ndarray | None = None
    gaussians: SampleGaussians | None = None
    cameras: list[tuple[str, np.ndarray]] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    forward: tuple[float, float] = (0.0, 1.0)

    def save(self, path: str | Path) -> Path:
        """Write the bundle (atomically: a failure leaves no file under ``path``)."""
        s = self.spec
        meta = {"token": self.token, "metrics": self.metrics, "camera_names": [n for n, _ in self.cameras],
                "forward": list(self.forward),
                "spec": {"name": s.name, "class_names": list(s.class_names), "colors": [list(c) for c in s.colors],
                         "ignore_label": s.ignore_label},
                "grid": {"pc_range": list(self.grid.pc_range), "voxel_size": self.grid.voxel_size}}
        arrays: dict[str, np.ndarray] = {"meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
                                         "prediction": self.prediction.astype(np.uint8)}
        if self.ground_truth is not None:
            arrays["ground_truth"] = self.ground_truth.astype(np.uint8)
        if self.gaussians is not None:
            for name in ("means", "scales", "rotations", "opacities", "probs"):
                arrays[f"gaussians_{name}"] = getattr(self.gaussians, name).astype(np.float32)
        for i, (_, img) in enumerate(self.cameras):
            arrays[f"camera_{i}"] = img
        path = Path(path)
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Scene:
        """Read a bundle written by :meth:`save`."""
        try:
            with np.load(path, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
            meta = json.loads(a["meta"].tobytes())
        except (OSError, ValueError, KeyError) as e:
            raise DataError(f"{path} is not a vg3s scene bundle ({e}); rerun task=predict to write it") from None
        s, g = meta["spec"], meta["grid"]
        spec = LabelSpec(s["name"], tuple(s["class_names"]), tuple(tuple(c) for c in s["colors"]),
                         ignore_label=int(s["ignore_label"]))
        gaussians = None
        if "gaussians_means" in a:
            gaussians = SampleGaussians(*(a[f"gaussians_{n}"] for n in ("means", "scales", "rotations", "opacities",
                                                                         "probs")))
        cameras = [(name, a[f"camera_{i}"]) for i, name in enumerate(meta["camera_names"])]
        return cls(meta["token"], spec, VoxelGrid(tuple(g["pc_range"]), float(g["voxel_size"])),
                   a["prediction"], a.get("ground_truth"), gaussians, cameras, meta["metrics"],
                   tuple(meta["forward"]))


def camera_thumbnails(images: np.ndarray, names: tuple[str, ...], height: int = 160) -> list[tuple[str, np.ndarray]]:
    """``(name, uint8 [height, w, 3])`` per camera of ``images [S, 3, H, W]`` in [0, 1], in the order a driver
    sees them (the nuScenes rig: front-left, front, front-right, back-left, back, back-right)."""
    from PIL import Image

    if len(names) != len(images):
        names = tuple(f"camera {i}" for i in range(len(images)))
    out = []
    for name in (n for row in camera_layout(tuple(names)) for n in row):
        img = (np.clip(images[names.index(name)].transpose(1, 2, 0), 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
        h, w = img.shape[:2]
        if h > height:  # small JPEGs: the viewer shows them 96 px high
            img = np.asarray(Image.fromarray(img).resize((max(1, round(w * height / h)), height), Image.BILINEAR))
        out.append((name, img))
    return out


def driving_direction(lidar2img: np.ndarray, names: tuple[str, ...]) -> tuple[float, float]:
    """The front camera's viewing direction in the grid's x-y plane, from ``lidar2img [S, 4, 4]`` (``K @ [R | t]``:
    its third row is the camera's optical axis in the LiDAR frame); the camera named ``CAM_FRONT``, else the
    first. ``(0, 1)`` when that axis is vertical."""
    axis = lidar2img[names.index("CAM_FRONT") if "CAM_FRONT" in names else 0, 2, :2].astype(np.float64)
    n = float(np.linalg.norm(axis))
    return (0.0, 1.0) if n < 1e-6 else (float(axis[0] / n), float(axis[1] / n))
