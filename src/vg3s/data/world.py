"""Procedural surround-view driving scenes as labelled voxel worlds (numpy, deterministic per seed).

A scene is a straight street along the world x axis (2-4 lanes with markings, a parking lane,
optional cross street, median and back streets) with sidewalks, other-flat patches, terrain with
park trees and bushes, rows of buildings, poles and walls (manmade), street trees and hedges
(vegetation), vehicles in lanes and parked at the kerb with headings (car, truck, bus, trailer,
construction vehicle), pedestrians, bicycles and motorcycles on sidewalks, and a road work zone with
barriers and traffic cones. The ground has relief: the street is level where the ego drives and
climbs or descends ahead and behind, and beyond the street corridor (road, sidewalks, grass strip)
each side rises or falls with its own slope (an embankment, a hillside or a cutting; at most
:data:`MAX_RISE` up or :data:`MAX_DROP` down), so the height of the ground is something the cameras
must show rather than a fixed layer a per-voxel prior gets for free; objects stand on the local
ground. The ego drives along its lane for ``frames`` key frames. Like
SurroundOcc's voxelised surface meshes, the labels are surfaces: voxels enclosed on all six sides
(building and crown interiors) are empty.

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

from vg3s.errors import DataError

from .formats.nuscenes.labels import SURROUNDOCC_LABELS
from .geometry import CAMERA_NAMES, yaw_matrix

__all__ = ["EMPTY", "World", "CameraCalib", "Scene", "generate_scene", "nuscenes_rig", "LIDAR2EGO_T"]

#: the synthetic world uses the nuScenes-SurroundOcc labels (0 noise, 1..16 classes, 17 empty)
EMPTY = SURROUNDOCC_LABELS.empty_label
NOISE_FRACTION = 0.004
LIDAR2EGO_T = (0.985793, 0.0, 1.84019)
LIDAR2EGO_YAW = -np.pi / 2
#: extra world height above the label grid so buildings and trees are not cut off in the images
SKY_MARGIN = 10.0
#: horizontal world margin beyond the union of the key frames' grids
SIDE_MARGIN = 8.0
FRAME_STEP = 4.0  # metres the ego drives between key frames (0.5 s at ~8 m/s)
#: ground relief: side slopes beyond the street corridor, street grades, height limits (metres)
SLOPE_RANGE = (-0.15, 0.3)
GRADE_RANGE = (-0.1, 0.1)  # of the street ahead of and behind the stretch the ego drives
MAX_RISE, MAX_DROP = 3.0, 2.0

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

_L = {name: i for i, name in enumerate(SURROUNDOCC_LABELS.class_names)}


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


# --------------------------------------------------------------------------- rasterisation
class _Builder:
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


# one entry per object class: (length, width, height) ranges in metres
_SIZES = {
    "car": ((4.0, 4.9), (1.7, 2.0), (1.4, 1.7)),
    "truck": ((6.5, 9.0), (2.3, 2.6), (2.8, 3.4)),
    "bus": ((10.5, 12.0), (2.5, 2.7), (3.0, 3.4)),
    "trailer": ((7.0, 10.0), (2.4, 2.6), (3.2, 3.8)),
    "construction_vehicle": ((5.5, 7.0), (2.5, 3.0), (2.8, 3.4)),
    "pedestrian": ((0.5, 0.8), (0.5, 0.7), (1.6, 1.85)),
    "bicycle": ((1.6, 1.8), (0.5, 0.7), (1.1, 1.3)),
    "motorcycle": ((1.9, 2.2), (0.7, 0.9), (1.3, 1.5)),
    "barrier": ((1.8, 2.5), (0.4, 0.6), (0.9, 1.1)),
    "traffic_cone": ((0.35, 0.45), (0.35, 0.45), (0.6, 0.8)),
}


def _object(b: _Builder, cls: str, cx: float, cy: float, yaw: float, check: bool = True) -> bool:
    """Place one object of class ``cls`` with a class-specific silhouette; False if the spot is taken."""
    rng = b.rng
    (l0, l1), (w0, w1), (h0, h1) = _SIZES[cls]
    length, width, height = rng.uniform(l0, l1), rng.uniform(w0, w1), rng.uniform(h0, h1)
    lab, inst = _L[cls], b.new_id()
    if cls == "car":  # body + narrower cabin
        if not b.box(cx, cy, yaw, length, width, 0.25, 0.55 * height, lab, inst, check):
            return False
        b.box(cx - 0.1 * length * np.cos(yaw), cy - 0.1 * length * np.sin(yaw), yaw, 0.55 * length,
              0.9 * width, 0.55 * height, height, lab, inst)
        return True
    if cls == "truck":  # cab in front of a taller cargo box
        if not b.box(cx, cy, yaw, length, width, 0.4, 0.75 * height, lab, inst, check):
            return False
        back = -0.12 * length
        b.box(cx + back * np.cos(yaw), cy + back * np.sin(yaw), yaw, 0.76 * length, width, 0.75 * height,
              height, lab, inst)
        return True
    if cls == "trailer":  # box on a raised chassis
        return b.box(cx, cy, yaw, length, width, 1.0, height, lab, inst, check)
    if cls == "construction_vehicle":  # body + boom arm
        if not b.box(cx, cy, yaw, length, width, 0.3, 0.7 * height, lab, inst, check):
            return False
        arm = 0.4 * length
        b.box(cx + arm * np.cos(yaw), cy + arm * np.sin(yaw), yaw, 0.35 * length, 0.4, 0.7 * height, height + 0.8,
              lab, inst)
        return True
    z0 = 0.3 if cls in ("bicycle", "motorcycle") else 0.0
    return b.box(cx, cy, yaw, length, width, z0, height, lab, inst, check)


# --------------------------------------------------------------------------- scene layout
def _place(b: _Builder, cls: str, xr: tuple[float, float], yr: tuple[float, float], yaw: float,
           tries: int = 40) -> bool:
    for _ in range(tries):
        x, y = b.rng.uniform(*xr), b.rng.uniform(*yr)
        if _object(b, cls, x, y, yaw + b.rng.normal(0.0, 0.08)):
            return True
    return False


def _ensure(b: _Builder, cls: str, xr: tuple[float, float], yrs: list[tuple[float, float]], yaw: float) -> None:
    """Place a mandatory instance: try each y range in turn, finally overlap whatever is in the last one
    (callers end the list with a sidewalk, so the ego's lane stays free)."""
    for yr in yrs:
        if _place(b, cls, xr, yr, yaw, tries=60):
            return
    _object(b, cls, b.rng.uniform(*xr), b.rng.uniform(*yrs[-1]), yaw, check=False)


def generate_scene(seed: int, index: int, pc_range: tuple[float, ...], voxel_size: float,
                   native_size: tuple[int, int], frames: int = 1) -> Scene:
    """Generate scene ``index`` of the dataset with base ``seed`` (identical for identical arguments).

    ``pc_range`` / ``voxel_size`` describe the LiDAR label grid (the world is built at that voxel size);
    ``frames`` key frames are spaced :data:`FRAME_STEP` metres apart along the ego lane.
    """
    v = float(voxel_size)
    r = [float(c) for c in pc_range]
    if min(r[3] - r[0], r[4] - r[1]) < 40.0 or min(-r[0], r[3]) < 18.0 or r[2] > -2.0 - v or r[5] < 0.5:
        raise DataError(f"synthetic scenes need a grid at least 40 m wide and long, reaching 18 m to each side and "
                        f"from below the ground (z < {-2.0 - v}) to above it (z > 0.5) in the LiDAR frame; got "
                        f"pc_range {r}")
    rng = np.random.default_rng([int(seed), int(index)])
    step = max(1, round(FRAME_STEP / v)) * v
    ego = np.array([[f * step, 0.0, 0.0] for f in range(frames)])
    lidar2ego = np.eye(4)
    lidar2ego[:3, :3] = yaw_matrix(LIDAR2EGO_YAW)
    lidar2ego[:3, 3] = LIDAR2EGO_T

    # world box = union of the key frames' grids + margins, on a lattice through the grid corners
    corners = np.array(np.meshgrid(*[[r[a], r[a + 3]] for a in range(3)], indexing="ij")).reshape(3, -1).T
    wc = np.concatenate([corners @ lidar2ego[:3, :3].T + lidar2ego[:3, 3] + e for e in ego])
    anchor = wc.min(axis=0)  # a grid corner: lattice-aligned for every frame
    margin = np.ceil(SIDE_MARGIN / v) * v  # whole voxels keep the lattice aligned
    lo = anchor - np.array([margin, margin, 0.0])
    hi = wc.max(axis=0) + np.array([SIDE_MARGIN, SIDE_MARGIN, SKY_MARGIN])
    shape = tuple(int(np.ceil((hi[a] - lo[a]) / v - 1e-6)) for a in range(3))
    b = _Builder(lo, shape, v, rng)

    common_x = (wc[:, 0].max() - (r[4] - r[1]) + 2.0, wc[:, 0].min() + (r[4] - r[1]) - 2.0)  # seen by all frames

    # --- ground: terrain everywhere, road, median, sidewalks, other-flat patches, cross street
    lane = rng.uniform(3.0, 3.6)
    # lanes left of the ego lane; narrow grids get fewer so the roadside (walk + grass + building) stays inside
    half_y = min(-r[0], r[3])
    max_lanes = int(np.clip((half_y - 12.0 - lane / 2) // lane, 1, 3))
    lanes_left = int(rng.integers(1, max_lanes + 1))
    road_r, road_l = -lane / 2 - rng.uniform(0.0, 2.5), lane / 2 + lanes_left * lane  # right: a parking lane
    walk = rng.uniform(2.0, 3.5)
    grass = rng.uniform(1.0, 3.0)
    b.set_relief(_relief(b, rng, road_l + walk + grass, road_r - walk - grass, (ego[0, 0] - 6.0, ego[-1, 0] + 10.0)))
    b.ground(np.ones(shape[:2], dtype=bool), _L["terrain"])
    b.ground(b.xy_mask(lambda x, y: (y > road_r - walk) & (y < road_l + walk)), _L["sidewalk"])
    b.ground(b.xy_mask(lambda x, y: (y > road_r) & (y < road_l)), _L["driveable_surface"])
    if lanes_left >= 2 and rng.random() < 0.6:  # median strip between the two directions
        mid = lane / 2 + lane * (lanes_left // 2)
        b.ground(b.xy_mask(lambda x, y: np.abs(y - mid) < 0.6), _L["other_flat"])
    cross = rng.random() < 0.65
    cx = rng.uniform(*common_x)
    cw = rng.uniform(8.0, 12.0)
    if cross:
        b.ground(b.xy_mask(lambda x, y: np.abs(x - cx) < cw / 2 + walk), _L["sidewalk"])
        b.ground(b.xy_mask(lambda x, y: np.abs(x - cx) < cw / 2), _L["driveable_surface"])
    # mandatory other-flat patch (a traffic island / parking bay) on the kerb side, inside the common region
    px = rng.uniform(common_x[0] + 4, common_x[1] - 4)
    side = road_l + walk if rng.random() < 0.5 else road_r - walk - 4.0
    b.ground(b.xy_mask(lambda x, y: (np.abs(x - px) < 4.0) & (y > side) & (y < side + 4.0)), _L["other_flat"])
    b.taken |= b.xy_mask(lambda x, y: (np.abs(x - px) < 4.0) & (y > side) & (y < side + 4.0))

    # keep the ego's lane free where it drives, and keep objects off the cross street's centre
    b.taken |= b.xy_mask(lambda x, y: (x > ego[0, 0] - 6) & (x < ego[-1, 0] + 10) & (np.abs(y) < lane / 2 + 0.3))

    in_y = (road_r + 1.0, road_l - 1.0)
    kerb_l, kerb_r = (road_l - 1.3, road_l - 1.0), (road_r + 1.0, road_r + 1.3)
    walk_l, walk_r = (road_l + 0.5, road_l + walk - 0.5), (road_r - walk + 0.5, road_r - 0.5)

    def pick(a, c):
        return a if rng.random() < 0.5 else c

    # --- per side: a kerb-side row of buildings, then a back street (or none) and a second row behind it
    rows = []
    for sgn, edge in ((1, road_l + walk + grass), (-1, road_r - walk - grass)):
        rows.append((sgn, edge))
        back = edge + sgn * rng.uniform(24.0, 27.0)  # just beyond the deepest kerb-side building
        if rng.random() < 0.8:
            bw = rng.uniform(7.0, 10.0)
            lo_y, hi_y = sorted((back, back + sgn * (bw + 2 * walk)))
            band = b.xy_mask(lambda x, y, a=lo_y, c=hi_y: (y > a) & (y < c))
            b.ground(band, _L["sidewalk"])
            b.ground(b.xy_mask(lambda x, y, a=lo_y + walk, c=hi_y - walk: (y > a) & (y < c)), _L["driveable_surface"])
            b.taken |= band
            back += sgn * (bw + 2 * walk + 1.0)
        rows.append((sgn, back))
    for sgn, edge in rows:
        x = lo[0]
        while x < hi[0]:
            blen, depth, gap = rng.uniform(8, 25), rng.uniform(8, 20), rng.uniform(0, 8)
            height = rng.uniform(4.0, 16.0)
            near = edge + sgn * rng.uniform(0.0, 3.0)
            yc = near + sgn * depth / 2
            if not (cross and abs(x + blen / 2 - cx) < cw / 2 + walk + blen / 2):
                b.box(x + blen / 2, yc, 0.0, blen, depth, 0.0, height, _L["manmade"], b.new_id(), check=True,
                      floor=True)
            if gap > 3 and rng.random() < 0.5:  # a hedge or a wall in the gap
                cls = "vegetation" if rng.random() < 0.5 else "manmade"
                b.box(x + blen + gap / 2, near + sgn * 0.5, 0.0, gap, 0.8, 0.0, rng.uniform(1.0, 2.0), _L[cls],
                      b.new_id(), check=True)
            x += blen + gap

    # --- mandatory instances of every object class in the region all key frames see
    xr = common_x
    vehicles = [("car", pick(kerb_l, kerb_r)), ("truck", pick(kerb_l, kerb_r)), ("bus", in_y),
                ("trailer", pick(kerb_l, kerb_r)), ("construction_vehicle", pick(kerb_l, kerb_r))]
    for cls, yr in vehicles:
        _ensure(b, cls, xr, [yr, in_y, walk_l], 0.0 if rng.random() < 0.5 else np.pi)
    for cls in ("pedestrian", "bicycle", "motorcycle"):
        _ensure(b, cls, xr, [walk_l, walk_r], rng.uniform(-np.pi, np.pi))
    # road work zone: a row of barriers with cones, on one kerb
    wz_x, wz_y = rng.uniform(xr[0] + 3, xr[1] - 8), pick(kerb_l, kerb_r)
    for i in range(int(rng.integers(2, 5))):
        _object(b, "barrier", wz_x + i * 2.3, float(np.mean(wz_y)), 0.0)
    for _ in range(int(rng.integers(2, 6))):
        _place(b, "traffic_cone", (wz_x - 2, wz_x + 10), in_y, 0.0, tries=20)
    _ensure(b, "traffic_cone", xr, [in_y, walk_r, walk_l], 0.0)
    _ensure(b, "barrier", xr, [kerb_l, kerb_r, walk_l, walk_r], 0.0)

    # --- optional extra traffic and people over the whole world
    area = (hi[0] - lo[0]) / 100.0
    extra = {"car": 14, "truck": 2, "bus": 1, "motorcycle": 2, "pedestrian": 12, "bicycle": 3}
    for cls, n in extra.items():
        for _ in range(int(rng.poisson(n * area))):
            if cls == "pedestrian":
                yr = pick(walk_l, walk_r)
            elif cls in ("bicycle", "motorcycle"):
                yr = pick(walk_l, kerb_r)
            else:
                yr = in_y if rng.random() < 0.5 else pick(kerb_l, kerb_r)
            yaw = rng.uniform(-np.pi, np.pi) if cls == "pedestrian" else (0.0 if rng.random() < 0.5 else np.pi)
            _place(b, cls, (lo[0], hi[0]), yr, yaw, tries=3)

    # --- vegetation: street trees on the sidewalk / grass edge, poles (manmade)
    for sgn, y_tree in ((1, road_l + walk + grass / 2), (-1, road_r - walk - grass / 2)):
        x = lo[0] + rng.uniform(0, 8)
        while x < hi[0]:
            in_crossing = cross and abs(x - cx) < cw / 2 + walk
            if not in_crossing and not (rng.random() < 0.65 and _tree(b, x, y_tree, rng.uniform(1.5, 3.0), True)):
                b.box(x, y_tree - sgn * grass / 2, 0.0, 0.3, 0.3, 0.0, rng.uniform(4.0, 6.0), _L["manmade"],
                          b.new_id(), check=True)
            x += rng.uniform(6, 11)
    # park trees on the remaining open terrain
    terrain = np.take_along_axis(b.labels, b.surface_k()[..., None], axis=2)[..., 0] == _L["terrain"]
    for _ in range(int(rng.poisson(0.03 * terrain.sum() * v * v))):
        i, j = int(rng.integers(shape[0])), int(rng.integers(shape[1]))
        if terrain[i, j] and not b.taken[i, j]:
            if rng.random() < 0.6:
                _tree(b, b.xs[i], b.ys[j], rng.uniform(1.5, 3.5), check=True)
            else:  # a bush
                b.ellipsoid(b.xs[i], b.ys[j], 0.3, rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.2), _L["vegetation"],
                            b.new_id())
    # one tree guaranteed in the common region
    tx = rng.uniform(*xr)
    ty = road_l + walk + grass / 2 if rng.random() < 0.5 else road_r - walk - grass / 2
    _tree(b, tx, ty, 1.8, check=False)
    # one building corner guaranteed inside the grid laterally
    by = road_l + walk + grass if rng.random() < 0.5 else road_r - walk - grass - 4.0
    b.box(rng.uniform(*xr), by + 2.0, 0.0, 6.0, 4.0, 0.0, rng.uniform(4, 10), _L["manmade"], b.new_id())

    # the ego body is not part of the labels (SurroundOcc removes it) and the cameras must sit in free space
    for e in ego:
        b.box(e[0] + 1.4, e[1], 0.0, 5.0, 2.2, 0.0, 2.2, EMPTY, 0)
    labels = _hollow(b.labels)
    noise = _noise_mask(labels, rng)
    lines = tuple(lane / 2 + k * lane for k in range(lanes_left))
    world = World(labels, noise, b.instance, lo, v, lines, (cx - cw / 2, cx + cw / 2) if cross else None,
                  b.surface_k())
    yaw_g = rng.uniform(-np.pi, np.pi)
    w2g = np.eye(4)
    w2g[:3, :3] = yaw_matrix(yaw_g)
    w2g[:3, 3] = [rng.uniform(300, 2000), rng.uniform(300, 2000), 0.0]
    az = rng.uniform(-np.pi, np.pi)
    sun = np.array([0.5 * np.cos(az), 0.5 * np.sin(az), 0.866], dtype=np.float32)
    return Scene(f"synth{seed:04d}{index:06d}", world, nuscenes_rig(native_size, rng), lidar2ego, ego, w2g,
                 (int(native_size[0]), int(native_size[1])), sun)


def _relief(b: _Builder, rng: np.random.Generator, edge_l: float, edge_r: float,
            drive: tuple[float, float]) -> np.ndarray:
    """Ground height in voxels ``[WX, WY]``, clipped to ``[-MAX_DROP, MAX_RISE]``.

    The street is level where the ego drives (``drive``, its x range, plus a few metres) and then climbs
    or descends with a grade of its own ahead and behind (:data:`GRADE_RANGE`; the ego stays level, so
    this is a change of grade the front and back cameras see); beyond each edge of the street corridor
    ``edge_r < y < edge_l`` the ground has a side slope of its own (:data:`SLOPE_RANGE`), waving gently
    along the street."""
    x, y = b.xy_mask(lambda x, y: (x, y))
    ahead, behind = drive[1] + rng.uniform(2.0, 10.0), drive[0] - rng.uniform(2.0, 10.0)
    height = (rng.uniform(*GRADE_RANGE) * np.maximum(x - ahead, 0.0)
              + rng.uniform(*GRADE_RANGE) * np.maximum(behind - x, 0.0))
    for sgn, edge in ((1, edge_l), (-1, edge_r)):
        slope = rng.uniform(*SLOPE_RANGE)
        wave = 1.0 + 0.4 * np.sin(2 * np.pi * x / rng.uniform(40.0, 80.0) + rng.uniform(0, 2 * np.pi))
        dist = np.maximum(sgn * (y - edge), 0.0)
        height += slope * wave * dist
    return np.round(np.clip(height, -MAX_DROP, MAX_RISE) / b.v)


def _tree(b: _Builder, x: float, y: float, radius: float, check: bool) -> bool:
    """A trunk and a crown (both vegetation, as in nuScenes); False if the trunk's spot is taken."""
    trunk = b.rng.uniform(1.2, 2.2)
    if not b.box(x, y, 0.0, 0.4, 0.4, 0.0, trunk, _L["vegetation"], b.new_id(), check=check):
        return False
    b.ellipsoid(x, y, trunk + radius * 0.6, radius, radius * 0.8, _L["vegetation"], b.new_id())
    return True


def _hollow(labels: np.ndarray) -> np.ndarray:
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


def _noise_mask(labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Flag ~0.4 % of the occupied voxels as noise, only in classes with many voxels so none disappears."""
    counts = np.bincount(labels.ravel(), minlength=18)
    big = counts > 200
    big[EMPTY] = False
    cand = np.flatnonzero(big[labels.ravel()])
    pick = rng.choice(cand, size=int(len(cand) * NOISE_FRACTION), replace=False) if len(cand) else cand
    noise = np.zeros(labels.size, dtype=bool)
    noise[pick] = True
    return noise.reshape(labels.shape)
