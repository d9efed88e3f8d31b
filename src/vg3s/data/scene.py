"""The synthetic world's types: the voxel world, the camera rig and a scene's key frames (numpy).

Frames follow nuScenes: ego x forward / y left / z up with the ground at z = 0; the LiDAR sits at
nuScenes' ``LIDAR_TOP`` extrinsic (0.986, 0, 1.840) m rotated -90 deg in yaw, so its x axis points
right and y forward, and a nuScenes-like six-camera rig (intrinsics of a 1600 x 900 camera scaled
to the native size, the wider back camera included). The world lattice is aligned to the LiDAR
grid of every key frame (the ego moves by whole voxels), so a frame's labels are an exact slice of
the world. One instance of every class is placed where all key frames of the scene see it, so
every split contains all 16 classes; a small share of voxels is annotated as noise (label 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .formats.nuscenes.labels import SURROUNDOCC_LABELS
from .geometry import CAMERA_NAMES, yaw_matrix

__all__ = ["EMPTY", "LIDAR2EGO_T", "LIDAR2EGO_YAW", "World", "CameraCalib", "Scene", "nuscenes_rig"]

#: the synthetic world uses the nuScenes-SurroundOcc labels (0 noise, 1..16 classes, 17 empty)
EMPTY = SURROUNDOCC_LABELS.empty_label
LIDAR2EGO_T = (0.985793, 0.0, 1.84019)
LIDAR2EGO_YAW = -np.pi / 2

# (yaw deg, x, y, z, fx at 1600 px, cx, cy) of a nuScenes rig (values rounded from its calibrations)
_RIG = (
    (0.0, 1.70, 0.02, 1.51, 1266.4, 816.3, 491.5),
    (-55.0, 1.55, -0.49, 1.50, 1260.8, 808.0, 495.3),
    (55.0, 1.52, 0.49, 1.51, 1272.6, 826.6, 479.8),
    (180.0, 0.03, 0.00, 1.58, 809.2, 829.2, 481.8),
    (110.0, 1.04, 0.48, 1.56, 1256.7, 792.1, 492.8),
    (-110.0, 1.04, -0.48, 1.56, 1259.5, 807.3, 501.2),
)
# camera axes (x right, y down, z forward) in the ego frame for a camera looking along ego +x
_CAM_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class World:
    """A voxel world in the scene's world frame.

    Attributes:
        labels: ``[WX, WY, WZ]`` uint8 appearance class (1..16) or 17 for empty.
        noise: ``[WX, WY, WZ]`` bool, voxels annotated as noise (label 0) in the exported labels.
        instance: ``[WX, WY, WZ]`` int32 instance id (per-object colour variation; 0 for ground).
        lower: world coordinates ``[3]`` of the lattice corner.
        voxel_size: metres.
        lane_lines: world y of the dashed lane markings painted (by the renderer) on the road along x.
        marking_gap: world x interval without markings (a crossing), or ``None``.
        ground_top: ``[WX, WY]`` layer index of each column's top ground voxel (the terrain relief), or
            ``None`` for a flat world.
    """

    labels: np.ndarray
    noise: np.ndarray
    instance: np.ndarray
    lower: np.ndarray
    voxel_size: float
    lane_lines: tuple[float, ...] = ()
    marking_gap: tuple[float, float] | None = None
    ground_top: np.ndarray | None = None

    def centers(self, idx: np.ndarray) -> np.ndarray:
        return self.lower + (idx + 0.5) * self.voxel_size


@dataclass
class CameraCalib:
    """A camera of the rig: ``intrinsic [3, 3]`` at the native size and ``cam2ego [4, 4]``."""

    name: str
    intrinsic: np.ndarray
    cam2ego: np.ndarray


@dataclass
class Scene:
    """A generated scene: the world, the rig and the ego trajectory of its key frames."""

    token: str
    world: World
    rig: list[CameraCalib]
    lidar2ego: np.ndarray
    ego_positions: np.ndarray  # [F, 3] in the world frame (ego rotation = identity in the world)
    world2global: np.ndarray  # [4, 4] random rigid placement, like nuScenes' map frame
    native_size: tuple[int, int]
    sun: np.ndarray = field(default_factory=lambda: np.array([0.4, 0.3, 0.866], dtype=np.float32))

    @property
    def num_frames(self) -> int:
        return len(self.ego_positions)

    def ego2world(self, frame: int) -> np.ndarray:
        m = np.eye(4)
        m[:3, 3] = self.ego_positions[frame]
        return m

    def ego2global(self, frame: int) -> np.ndarray:
        return self.world2global @ self.ego2world(frame)

    def frame_labels(self, frame: int, pc_range: tuple[float, ...], voxel_size: float) -> np.ndarray:
        """Dense labels ``[X, Y, Z]`` uint8 of key frame ``frame`` in its LiDAR grid (0 noise, 17 empty)."""
        shape = [int(round((pc_range[a + 3] - pc_range[a]) / voxel_size)) for a in range(3)]
        axes = [pc_range[a] + (np.arange(shape[a]) + 0.5) * voxel_size for a in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        l2w = self.ego2world(frame) @ self.lidar2ego
        wp = pts @ l2w[:3, :3].T + l2w[:3, 3]
        cell = (wp - self.world.lower) / self.world.voxel_size - 0.5
        if np.abs(cell - np.round(cell)).max() > 1e-4:
            raise ValueError("frame_labels: the LiDAR grid is not aligned with the world lattice")
        idx = np.round(cell).astype(np.int64)
        inside = ((idx >= 0) & (idx < np.array(self.world.labels.shape))).all(axis=1)
        out = np.full(len(pts), EMPTY, dtype=np.uint8)
        sel = tuple(idx[inside].T)
        lab = self.world.labels[sel].copy()
        lab[self.world.noise[sel]] = 0
        out[inside] = lab
        return out.reshape(shape)


def nuscenes_rig(native_size: tuple[int, int], rng: np.random.Generator | None = None) -> list[CameraCalib]:
    """Six cameras in ``CAMERA_NAMES`` order; ``rng`` adds a small per-scene calibration jitter."""
    h, w = native_size
    sx, sy = w / 1600.0, h / 900.0
    rig = []
    for name, (yaw, x, y, z, f, cx, cy) in zip(CAMERA_NAMES, _RIG):
        jit = rng.normal(0.0, [0.4, 0.4, 0.3, 0.02, 0.02, 0.02]) if rng is not None else np.zeros(6)
        rot = yaw_matrix(np.deg2rad(yaw + jit[0]), np.deg2rad(jit[1]), np.deg2rad(jit[2])) @ _CAM_AXES
        m = np.eye(4)
        m[:3, :3] = rot
        m[:3, 3] = np.array([x, y, z]) + jit[3:]
        k = np.array([[f * sx, 0.0, cx * sx], [0.0, f * sy, cy * sy], [0.0, 0.0, 1.0]])
        rig.append(CameraCalib(name, k, m))
    return rig
