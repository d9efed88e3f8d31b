"""Shared machinery for writing the synthetic world in the dataset formats' layouts (:mod:`vg3s.data.formats`).

A dataset's label grid lives in its own frame (Occ3D: the ego frame; KITTI-360: the Velodyne frame), given
here as ``grid2ego [4, 4]``. The world is generated on a lattice through the corners of that grid (so the
labels are an exact slice of the world, no resampling), and the visibility masks are computed by marching
rays through the labels with :func:`vg3s.data.rays.visible_voxels`:

* LiDAR visibility of a scene: the 14040 SparseOcc LiDAR rays from the LiDAR position of every key frame
  of the scene (an accumulation over the scene, as Occ3D / SSCBench accumulate sweeps), marched once through
  a scene grid that covers all key frames (the ego moves along the grid's x axis by whole voxels) and sliced
  per frame;
* camera visibility of a frame: every pixel ray of the frame's cameras, up to and including its first
  occupied voxel.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch

from .configs import SyntheticConfig
from .files import atomic_path
from .geometry import yaw_matrix
from .rays import visible_voxels
from .render import camera_rays
from .scene import LIDAR2EGO_T, LIDAR2EGO_YAW, CameraCalib, Scene
from .world import generate_scene

__all__ = ["scene_seed", "synthetic_lidar2ego", "generation_range", "split_scenes", "frame_labels_in",
           "scene_labels_and_lidar_visibility", "camera_visibility", "frame_timestamp", "write_manifest"]

_BASE_TIME_US = 1_533_000_000_000_000  # a nuScenes-era timestamp; key frames 0.5 s apart


def scene_seed(base_seed: int, split: str) -> int:
    """Seed of a split's scenes: train uses ``seed``, val ``seed + 1_000_003`` (disjoint scenes)."""
    return int(base_seed) + (0 if split == "train" else 1_000_003)


def synthetic_lidar2ego() -> np.ndarray:
    """``[4, 4]`` LiDAR-to-ego transform of every synthetic scene (nuScenes' ``LIDAR_TOP`` placement)."""
    m = np.eye(4)
    m[:3, :3] = yaw_matrix(LIDAR2EGO_YAW)
    m[:3, 3] = LIDAR2EGO_T
    return m


def generation_range(pc_range: Sequence[float], voxel_size: float, grid2ego: np.ndarray) -> tuple[float, ...]:
    """A LiDAR-frame ``pc_range`` for :func:`generate_scene` whose lattice runs through the grid's corners.

    The box of the grid in the LiDAR frame, grown by whole voxels until it meets the generator's limits
    (at least 40 m long and wide, 18 m to each side in x, from below ``-2 - voxel`` to above 0.5 m in z).
    """
    v = float(voxel_size)
    grid2lidar = np.linalg.inv(synthetic_lidar2ego()) @ grid2ego
    corners = np.array(np.meshgrid(*[[pc_range[a], pc_range[a + 3]] for a in range(3)], indexing="ij"))
    pts = corners.reshape(3, -1).T @ grid2lidar[:3, :3].T + grid2lidar[:3, 3]
    lo, hi = pts.min(axis=0), pts.max(axis=0)

    def grow(x: float, limit: float, down: bool) -> float:
        n = math.ceil(max(0.0, (x - limit) if down else (limit - x)) / v - 1e-9)
        return x - n * v if down else x + n * v

    lo[0], hi[0] = grow(lo[0], -18.0, True), grow(hi[0], 18.0, False)
    lo[2], hi[2] = grow(lo[2], -2.0 - v - 1e-3, True), grow(hi[2], 0.5 + 1e-3, False)
    for a in range(2):
        if hi[a] - lo[a] < 40.0:
            hi[a] = grow(hi[a], lo[a] + 40.0, False)
    return tuple(float(x) for x in (*lo, *hi))


def split_scenes(synth: SyntheticConfig, split: str, gen_range: Sequence[float], voxel_size: float,
                 native_size: tuple[int, int]) -> Iterator[tuple[int, Scene]]:
    """``(index, scene)`` of the split's scenes (the nuScenes-format generator's seeds and frame counts)."""
    total = int(synth.num_train if split == "train" else synth.num_val)
    per = int(synth.frames_per_scene)
    for s in range(math.ceil(total / per)):
        yield s, generate_scene(scene_seed(synth.seed, split), s, tuple(gen_range), voxel_size, native_size,
                                min(per, total - s * per))


def frame_labels_in(scene: Scene, frame: int, grid2ego: np.ndarray, pc_range: Sequence[float],
                    voxel_size: float) -> np.ndarray:
    """Labels ``[X, Y, Z]`` uint8 (0 noise, 1..16, 17 empty) of key frame ``frame`` in a grid given in the ego
    frame by ``grid2ego`` (``Scene.frame_labels`` samples the grid of the scene's LiDAR frame, swapped here)."""
    return dataclasses.replace(scene, lidar2ego=grid2ego).frame_labels(frame, tuple(pc_range), voxel_size)


def _frame_shift(scene: Scene, frame: int, voxel_size: float) -> int:
    """Whole voxels the ego moved along x from key frame 0 to ``frame`` (the generator steps by whole voxels)."""
    d = scene.ego_positions[frame] - scene.ego_positions[0]
    return int(round(d[0] / voxel_size))


def scene_labels_and_lidar_visibility(scene: Scene, grid2ego: np.ndarray, pc_range: Sequence[float],
                                      voxel_size: float, directions: torch.Tensor
                                      ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per key frame ``(labels [X, Y, Z] uint8, lidar_seen [X, Y, Z] bool)`` in the grid ``grid2ego``.

    ``lidar_seen``: voxels crossed by ``directions`` from any key frame's LiDAR position up to the first occupied
    voxel. The grid frame's x axis must be the ego's (both formats' grids are), so key frame ``f``'s grid is a
    slice of one scene grid, shifted by the ego's whole-voxel motion: labelled and marched once per scene.
    """
    shifts = [_frame_shift(scene, f, voxel_size) for f in range(scene.num_frames)]
    grid = [float(x) for x in pc_range]
    grid[3] += shifts[-1] * voxel_size
    labels = frame_labels_in(scene, 0, grid2ego, grid, voxel_size)
    lidar_in_grid = np.linalg.inv(grid2ego) @ scene.lidar2ego
    origins = np.stack([lidar_in_grid[:3, 3] + [s * voxel_size, 0.0, 0.0] for s in shifts])
    seen = visible_voxels(torch.from_numpy(labels != 17), torch.from_numpy(origins), directions, grid,
                          voxel_size).numpy()
    nx = int(round((pc_range[3] - pc_range[0]) / voxel_size))
    return [(labels[s:s + nx].copy(), seen[s:s + nx].copy()) for s in shifts]


def camera_visibility(occupied: np.ndarray, cameras: Sequence[CameraCalib], cam2grid: Sequence[np.ndarray],
                      native_size: tuple[int, int], pc_range: Sequence[float], voxel_size: float) -> np.ndarray:
    """``[X, Y, Z]`` bool: voxels crossed by a pixel-centre ray of any camera up to its first occupied voxel.

    ``cam2grid``: per camera ``[4, 4]`` camera-to-grid transform; the rays are the renderer's
    (:func:`vg3s.data.render.camera_rays`), so the mask matches what the images show.
    """
    dirs, origins = zip(*(camera_rays(c.intrinsic, m, native_size) for c, m in zip(cameras, cam2grid)))
    return visible_voxels(torch.from_numpy(occupied), torch.from_numpy(np.stack(origins)),
                          torch.from_numpy(np.stack(dirs)), pc_range, voxel_size).numpy()


def frame_timestamp(seed: int, scene_index: int, frame: int) -> int:
    """Microsecond timestamp of a key frame (0.5 s apart, distinct per scene and seed)."""
    return _BASE_TIME_US + (scene_index * 100 + frame) * 500_000 + (int(seed) % 1000) * 10**10


def write_manifest(root: str | os.PathLike, fmt: str, synth: SyntheticConfig, extra: dict) -> None:
    """Write ``manifest.json`` last (a root without it is incomplete): the format and the generation settings."""
    data = {"format": fmt, "synthetic": dataclasses.asdict(synth), **extra}
    with atomic_path(Path(root) / "manifest.json") as tmp:
        tmp.write_text(json.dumps(data, indent=1))
