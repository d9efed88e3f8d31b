"""Voxel geometry shared by the PLY exports and the viewer: which voxels are drawn, which of their faces show.

A voxel is drawn when it holds a class (not empty, not the dataset's ignored label: the same rule as
:func:`vg3s.engine.visualize.save_voxel_rendering`). Voxel ``(i, j, k)`` spans
``lower + [i, i + 1] * voxel_size`` (metres, LiDAR / ego frame) along each axis.
"""

from __future__ import annotations

import numpy as np

from vg3s.data.labels import LabelSpec
from vg3s.interfaces import VoxelGrid

__all__ = ["DIRECTIONS", "drawn_mask", "exposed_faces", "face_corners", "voxel_faces", "class_faces"]

#: the six face directions ``(axis, sign)``: -x, +x, -y, +y, -z, +z
DIRECTIONS: tuple[tuple[int, int], ...] = ((0, -1), (0, 1), (1, -1), (1, 1), (2, -1), (2, 1))


def drawn_mask(labels: np.ndarray, spec: LabelSpec) -> np.ndarray:
    """``[X, Y, Z]`` bool: the voxels of ``labels [X, Y, Z]`` that hold a drawn class."""
    return (labels < spec.empty_label) & (labels != spec.ignore_label)


def _neighbour(values: np.ndarray, axis: int, sign: int, outside) -> np.ndarray:
    """``values`` at each voxel's neighbour in direction ``(axis, sign)``; ``outside`` beyond the grid."""
    out = np.full_like(values, outside)
    dst = [slice(None)] * 3
    src = [slice(None)] * 3
    dst[axis], src[axis] = (slice(0, -1), slice(1, None)) if sign > 0 else (slice(1, None), slice(0, -1))
    out[tuple(dst)] = values[tuple(src)]
    return out


def exposed_faces(occupied: np.ndarray) -> list[np.ndarray]:
    """Per direction of :data:`DIRECTIONS`, ``[X, Y, Z]`` bool: an occupied voxel whose neighbour on that side
    is free or outside the grid (a face two occupied voxels share is inside the solid and never drawn)."""
    return [occupied & ~_neighbour(occupied, a, s, False) for a, s in DIRECTIONS]


def face_corners(axis: int, sign: int) -> np.ndarray:
    """``[4, 3]`` corners of a unit cube's face on side ``(axis, sign)``, counter-clockwise seen from outside
    (so the right-hand normal of the quad points out of the cube, as renderers expect)."""
    u, v = (axis + 1) % 3, (axis + 2) % 3
    square = [(0, 0), (1, 0), (1, 1), (0, 1)]  # e_u x e_v = e_axis: counter-clockwise seen from +axis
    if sign < 0:
        square = square[::-1]
    corners = np.zeros((4, 3), dtype=np.float32)
    corners[:, axis] = 1.0 if sign > 0 else 0.0
    for n, (cu, cv) in enumerate(square):
        corners[n, u], corners[n, v] = cu, cv
    return corners


def voxel_faces(labels: np.ndarray, spec: LabelSpec, grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray]:
    """The visible surface of the drawn voxels of ``labels [X, Y, Z]`` as quads.

    Returns:
        ``(corners [F, 4, 3] float32 metres, face_labels [F] int64)``: one quad per exposed face, its corners
        counter-clockwise seen from outside.
    """
    if labels.shape != grid.shape:
        raise ValueError(f"labels of shape {list(labels.shape)} do not match the grid {list(grid.shape)}")
    exposed = exposed_faces(drawn_mask(labels, spec))
    lower = np.asarray(grid.lower, dtype=np.float64)
    corners, face_labels = [], []
    for (axis, sign), mask in zip(DIRECTIONS, exposed):
        idx = np.argwhere(mask)
        quads = (idx[:, None, :] + face_corners(axis, sign)[None]) * grid.voxel_size + lower
        corners.append(quads.astype(np.float32))
        face_labels.append(labels[tuple(idx.T)].astype(np.int64))
    return np.concatenate(corners), np.concatenate(face_labels)


def class_faces(labels: np.ndarray, spec: LabelSpec) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per drawn class, the faces of its voxels that another class or free space borders.

    Returns:
        ``{label: (flat indices int64 [n] (C order of [X, Y, Z]), masks uint8 [n])}``: bit ``d`` of a voxel's mask
        is set when its face towards :data:`DIRECTIONS` ``[d]`` shows; voxels without such a face are left out.
        Only faces between voxels of one class are dropped, so the viewer can hide a class (its legend toggle)
        without opening holes in the others.
    """
    drawn = drawn_mask(labels, spec)
    masks = np.zeros(labels.shape, dtype=np.uint8)
    for d, (a, s) in enumerate(DIRECTIONS):
        masks[drawn & (_neighbour(labels, a, s, spec.empty_label) != labels)] |= np.uint8(1 << d)
    flat, bits = labels.reshape(-1), masks.reshape(-1)
    keep = np.flatnonzero(bits)
    out = {}
    for c in np.unique(flat[keep]):
        sel = keep[flat[keep] == c]
        out[int(c)] = (sel, bits[sel])
    return out
