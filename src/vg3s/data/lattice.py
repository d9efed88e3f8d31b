"""The voxel lattice a synthetic world is painted into (numpy): ground with relief, boxes, cylinders, ellipsoids, and
the 2D footprint that keeps objects from overlapping."""

from __future__ import annotations

import numpy as np

from .scene import EMPTY

__all__ = ["WorldBuilder", "hollow"]


class WorldBuilder:
    """Paints primitives into a world lattice and tracks a 2D footprint for overlap tests."""

    def __init__(self, lower: np.ndarray, shape: tuple[int, int, int], v: float, rng: np.random.Generator):
        self.lower, self.shape, self.v, self.rng = lower, shape, v, rng
        self.labels = np.full(shape, EMPTY, dtype=np.uint8)
        self.instance = np.zeros(shape, dtype=np.int32)
        self.taken = np.zeros(shape[:2], dtype=bool)
        self.next_id = 1
        self.ground_k = int(np.floor((0.0 - lower[2]) / v - 0.5))  # top ground layer: centre just below z = 0
        self.relief = np.zeros(shape[:2], dtype=np.int64)  # ground height per column, in whole voxels
        self._floor_k = self.surface_k()  # lowest layer each column's ground fills down to
        self.xs = lower[0] + (np.arange(shape[0]) + 0.5) * v
        self.ys = lower[1] + (np.arange(shape[1]) + 0.5) * v
        self.zs = lower[2] + (np.arange(shape[2]) + 0.5) * v

    def surface_k(self) -> np.ndarray:
        """``[WX, WY]`` layer index of each column's top ground voxel."""
        return self.ground_k + self.relief

    def ground(self, mask_xy: np.ndarray, label: int) -> None:
        """Label the top ground voxel of the masked columns (and the step faces below it)."""
        top = self.surface_k()
        i, j = np.nonzero(mask_xy)
        for k in range(int(self._floor_k.min()), int(top.max()) + 1):
            sel = (self._floor_k[i, j] <= k) & (k <= top[i, j])
            self.labels[i[sel], j[sel], k] = label

    def set_relief(self, relief: np.ndarray) -> None:
        """Raise / lower the ground by ``relief [WX, WY]`` voxels (before anything is painted).

        Each column is filled down to one layer above the lowest top of its four neighbours, so the steps
        of a slope are closed faces (no ray can pass under a raised column from a lower one).
        """
        self.relief = relief.astype(np.int64)
        top = self.surface_k()
        pad = np.pad(top, 1, mode="edge")
        lowest = np.minimum.reduce([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
        self._floor_k = np.minimum(top, lowest + 1)

    def _columns(self, cx: float, cy: float, r: float) -> tuple[slice, slice]:
        """The lattice columns within ``r`` of ``(cx, cy)`` along x and y, clipped to the world."""
        i0, i1 = (int(np.floor((c - self.lower[0]) / self.v)) for c in (cx - r, cx + r))
        j0, j1 = (int(np.floor((c - self.lower[1]) / self.v)) for c in (cy - r, cy + r))
        return slice(max(i0, 0), min(i1 + 1, self.shape[0])), slice(max(j0, 0), min(j1 + 1, self.shape[1]))

    def _lowest(self, si: slice, sj: slice) -> int:
        """Lowest relief (voxels) over the columns ``si, sj``; 0 outside the world."""
        cols = self.relief[si, sj]
        return int(cols.min()) if cols.size else 0

    def base(self, cx: float, cy: float, r: float = 0.0) -> float:
        """Ground height (m, relative to the street) under a footprint of radius ``r`` around ``(cx, cy)``:
        the lowest column, so that objects on a slope stand on (or sink into) it and never float."""
        return self._lowest(*self._columns(cx, cy, r)) * self.v

    def xy_mask(self, fn) -> np.ndarray:
        x, y = np.meshgrid(self.xs, self.ys, indexing="ij")
        return fn(x, y)

    def _window(self, cx: float, cy: float, r: float, z0: float, z1: float):
        si, sj = self._columns(cx, cy, r)
        k0, k1 = (int(np.floor((c - self.lower[2]) / self.v)) for c in (z0, z1))
        k0 = max(k0, self.ground_k + 1 + self._lowest(si, sj))  # never into the lowest ground below
        return si, sj, slice(k0, min(k1 + 1, self.shape[2]))

    def box(self, cx: float, cy: float, yaw: float, length: float, width: float, z0: float, z1: float,
            label: int, inst: int, check: bool = False, floor: bool = False) -> bool:
        """Oriented box; voxels whose centre lies inside (half extents at least half a voxel).

        ``z0`` / ``z1`` are heights above the lowest ground under the footprint (:meth:`base`). ``floor``
        gives the ground voxels under the footprint the box's label (a building's slab), so the hollowed
        building is a closed shell standing on it.
        """
        hl, hw = max(length / 2, self.v / 2), max(width / 2, self.v / 2)
        off = self.base(cx, cy, np.hypot(hl, hw))
        z0, z1 = z0 + off, z1 + off
        si, sj, sk = self._window(cx, cy, np.hypot(hl, hw), z0, max(z1, z0 + self.v / 2))
        x, y = np.meshgrid(self.xs[si] - cx, self.ys[sj] - cy, indexing="ij")
        c, s = np.cos(yaw), np.sin(yaw)
        foot = (np.abs(c * x + s * y) <= hl) & (np.abs(-s * x + c * y) <= hw)
        if check:
            if self.taken[si, sj][foot].any() or not foot.any():
                return False
            self.taken[si, sj] |= foot
        zm = (self.zs[sk] >= z0) & (self.zs[sk] <= max(z1, z0 + self.v / 2))
        m = foot[:, :, None] & zm[None, None, :]
        self.labels[si, sj, sk][m] = label
        self.instance[si, sj, sk][m] = inst
        if floor:
            ii, jj = np.nonzero(foot)
            ii, jj = ii + si.start, jj + sj.start
            self.labels[ii, jj, self.surface_k()[ii, jj]] = label
        return True

    def ellipsoid(self, cx: float, cy: float, cz: float, rx: float, rz: float, label: int, inst: int) -> None:
        """Ellipsoid centred ``cz`` above the ground at its centre column."""
        rx, rz = max(rx, self.v / 2), max(rz, self.v / 2)
        cz = cz + self.base(cx, cy)
        si, sj, sk = self._window(cx, cy, rx, cz - rz, cz + rz)
        x, y, z = np.meshgrid(self.xs[si] - cx, self.ys[sj] - cy, self.zs[sk] - cz, indexing="ij")
        m = (x / rx) ** 2 + (y / rx) ** 2 + (z / rz) ** 2 <= 1.0
        self.labels[si, sj, sk][m] = label
        self.instance[si, sj, sk][m] = inst

    def new_id(self) -> int:
        self.next_id += 1
        return self.next_id


def hollow(labels: np.ndarray) -> np.ndarray:
    """Empty the voxels whose six neighbours are all occupied.

    SurroundOcc's labels are voxelised surface meshes, so building and crown interiors are empty;
    no camera sees them, so the images do not change.
    """
    occ = np.pad(labels != EMPTY, 1, constant_values=False)
    inner = occ[1:-1, 1:-1, 1:-1].copy()
    for a in range(3):
        for d in (-1, 1):
            inner &= np.roll(occ, d, axis=a)[1:-1, 1:-1, 1:-1]
    out = labels.copy()
    out[inner] = EMPTY
    return out
