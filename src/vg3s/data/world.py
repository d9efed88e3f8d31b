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
The world's types (:class:`World`, :class:`Scene`, the camera rig) are :mod:`vg3s.data.scene`'s, the lattice it is
painted into :mod:`vg3s.data.lattice`'s; both are re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vg3s.errors import DataError

from .formats.nuscenes.labels import SURROUNDOCC_LABELS
from .geometry import yaw_matrix
from .lattice import WorldBuilder, hollow
from .scene import EMPTY, LIDAR2EGO_T, LIDAR2EGO_YAW, CameraCalib, Scene, World, nuscenes_rig

__all__ = ["EMPTY", "World", "CameraCalib", "Scene", "generate_scene", "nuscenes_rig", "LIDAR2EGO_T",
           "LIDAR2EGO_YAW", "WorldBuilder"]

NOISE_FRACTION = 0.004
#: extra world height above the label grid so buildings and trees are not cut off in the images
SKY_MARGIN = 10.0
#: horizontal world margin beyond the union of the key frames' grids
SIDE_MARGIN = 8.0
FRAME_STEP = 4.0  # metres the ego drives between key frames (0.5 s at ~8 m/s)
#: ground relief: side slopes beyond the street corridor, street grades, height limits (metres)
SLOPE_RANGE = (-0.15, 0.3)
GRADE_RANGE = (-0.1, 0.1)  # of the street ahead of and behind the stretch the ego drives
MAX_RISE, MAX_DROP = 3.0, 2.0

_L = {name: i for i, name in enumerate(SURROUNDOCC_LABELS.class_names)}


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


def _object(b: WorldBuilder, cls: str, cx: float, cy: float, yaw: float, check: bool = True) -> bool:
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
def _place(b: WorldBuilder, cls: str, xr: tuple[float, float], yr: tuple[float, float], yaw: float,
           tries: int = 40) -> bool:
    for _ in range(tries):
        x, y = b.rng.uniform(*xr), b.rng.uniform(*yr)
        if _object(b, cls, x, y, yaw + b.rng.normal(0.0, 0.08)):
            return True
    return False


def _ensure(b: WorldBuilder, cls: str, xr: tuple[float, float], yrs: list[tuple[float, float]], yaw: float) -> None:
    """Place a mandatory instance: try each y range in turn, finally overlap whatever is in the last one
    (callers end the list with a sidewalk, so the ego's lane stays free)."""
    for yr in yrs:
        if _place(b, cls, xr, yr, yaw, tries=60):
            return
    _object(b, cls, b.rng.uniform(*xr), b.rng.uniform(*yrs[-1]), yaw, check=False)



@dataclass(frozen=True)
class _Street:
    """The street's layout across it (world y, metres; the ego lane centred on y = 0) and the cross street along
    it (world x): what every later step places things by."""

    lane: float
    lanes_left: int
    road_l: float
    road_r: float
    walk: float
    grass: float
    cross: bool
    cx: float
    cw: float

    @property
    def in_y(self) -> tuple[float, float]:
        return self.road_r + 1.0, self.road_l - 1.0

    @property
    def kerb_l(self) -> tuple[float, float]:
        return self.road_l - 1.3, self.road_l - 1.0

    @property
    def kerb_r(self) -> tuple[float, float]:
        return self.road_r + 1.0, self.road_r + 1.3

    @property
    def walk_l(self) -> tuple[float, float]:
        return self.road_l + 0.5, self.road_l + self.walk - 0.5

    @property
    def walk_r(self) -> tuple[float, float]:
        return self.road_r - self.walk + 0.5, self.road_r - 0.5


def _pick(rng: np.random.Generator, a: tuple[float, float], c: tuple[float, float]) -> tuple[float, float]:
    return a if rng.random() < 0.5 else c


def _world_box(r: list[float], v: float, ego: np.ndarray, lidar2ego: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int], np.ndarray]:
    """``(lower, upper, shape, corners)``: the world box, the union of the key frames' grids + margins on a lattice
    through the grid corners, and those grids' corners ``[8 F, 3]`` in the world frame."""
    corners = np.array(np.meshgrid(*[[r[a], r[a + 3]] for a in range(3)], indexing="ij")).reshape(3, -1).T
    wc = np.concatenate([corners @ lidar2ego[:3, :3].T + lidar2ego[:3, 3] + e for e in ego])
    anchor = wc.min(axis=0)  # a grid corner: lattice-aligned for every frame
    margin = np.ceil(SIDE_MARGIN / v) * v  # whole voxels keep the lattice aligned
    lo = anchor - np.array([margin, margin, 0.0])
    hi = wc.max(axis=0) + np.array([SIDE_MARGIN, SIDE_MARGIN, SKY_MARGIN])
    shape = tuple(int(np.ceil((hi[a] - lo[a]) / v - 1e-6)) for a in range(3))
    return lo, hi, shape, wc


def _street(b: WorldBuilder, rng: np.random.Generator, r: list[float], ego: np.ndarray,
            common_x: tuple[float, float]) -> _Street:
    """Lay the ground: terrain everywhere, road, median, sidewalks, other-flat patches, cross street; keep the ego's
    lane free where it drives."""
    lane = rng.uniform(3.0, 3.6)
    # lanes left of the ego lane; narrow grids get fewer so the roadside (walk + grass + building) stays inside
    half_y = min(-r[0], r[3])
    max_lanes = int(np.clip((half_y - 12.0 - lane / 2) // lane, 1, 3))
    lanes_left = int(rng.integers(1, max_lanes + 1))
    road_r, road_l = -lane / 2 - rng.uniform(0.0, 2.5), lane / 2 + lanes_left * lane  # right: a parking lane
    walk = rng.uniform(2.0, 3.5)
    grass = rng.uniform(1.0, 3.0)
    b.set_relief(_relief(b, rng, road_l + walk + grass, road_r - walk - grass, (ego[0, 0] - 6.0, ego[-1, 0] + 10.0)))
    b.ground(np.ones(b.shape[:2], dtype=bool), _L["terrain"])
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

    b.taken |= b.xy_mask(lambda x, y: (x > ego[0, 0] - 6) & (x < ego[-1, 0] + 10) & (np.abs(y) < lane / 2 + 0.3))
    return _Street(lane, lanes_left, road_l, road_r, walk, grass, cross, cx, cw)


def _buildings(b: WorldBuilder, rng: np.random.Generator, st: _Street, lo: np.ndarray, hi: np.ndarray) -> None:
    """Per side: a kerb-side row of buildings, then a back street (or none) and a second row behind it."""
    rows = []
    for sgn, edge in ((1, st.road_l + st.walk + st.grass), (-1, st.road_r - st.walk - st.grass)):
        rows.append((sgn, edge))
        back = edge + sgn * rng.uniform(24.0, 27.0)  # just beyond the deepest kerb-side building
        if rng.random() < 0.8:
            bw = rng.uniform(7.0, 10.0)
            lo_y, hi_y = sorted((back, back + sgn * (bw + 2 * st.walk)))
            band = b.xy_mask(lambda x, y, a=lo_y, c=hi_y: (y > a) & (y < c))
            b.ground(band, _L["sidewalk"])
            road = b.xy_mask(lambda x, y, a=lo_y + st.walk, c=hi_y - st.walk: (y > a) & (y < c))
            b.ground(road, _L["driveable_surface"])
            b.taken |= band
            back += sgn * (bw + 2 * st.walk + 1.0)
        rows.append((sgn, back))
    for sgn, edge in rows:
        x = lo[0]
        while x < hi[0]:
            blen, depth, gap = rng.uniform(8, 25), rng.uniform(8, 20), rng.uniform(0, 8)
            height = rng.uniform(4.0, 16.0)
            near = edge + sgn * rng.uniform(0.0, 3.0)
            yc = near + sgn * depth / 2
            if not (st.cross and abs(x + blen / 2 - st.cx) < st.cw / 2 + st.walk + blen / 2):
                b.box(x + blen / 2, yc, 0.0, blen, depth, 0.0, height, _L["manmade"], b.new_id(), check=True,
                      floor=True)
            if gap > 3 and rng.random() < 0.5:  # a hedge or a wall in the gap
                cls = "vegetation" if rng.random() < 0.5 else "manmade"
                b.box(x + blen + gap / 2, near + sgn * 0.5, 0.0, gap, 0.8, 0.0, rng.uniform(1.0, 2.0), _L[cls],
                      b.new_id(), check=True)
            x += blen + gap


def _required_objects(b: WorldBuilder, rng: np.random.Generator, st: _Street, xr: tuple[float, float]) -> None:
    """One instance of every object class in ``xr``, the x range all key frames see, and a road work zone."""
    kerbs = st.kerb_l, st.kerb_r
    vehicles = [("car", _pick(rng, *kerbs)), ("truck", _pick(rng, *kerbs)), ("bus", st.in_y),
                ("trailer", _pick(rng, *kerbs)), ("construction_vehicle", _pick(rng, *kerbs))]
    for cls, yr in vehicles:
        _ensure(b, cls, xr, [yr, st.in_y, st.walk_l], 0.0 if rng.random() < 0.5 else np.pi)
    for cls in ("pedestrian", "bicycle", "motorcycle"):
        _ensure(b, cls, xr, [st.walk_l, st.walk_r], rng.uniform(-np.pi, np.pi))
    # road work zone: a row of barriers with cones, on one kerb
    wz_x, wz_y = rng.uniform(xr[0] + 3, xr[1] - 8), _pick(rng, st.kerb_l, st.kerb_r)
    for i in range(int(rng.integers(2, 5))):
        _object(b, "barrier", wz_x + i * 2.3, float(np.mean(wz_y)), 0.0)
    for _ in range(int(rng.integers(2, 6))):
        _place(b, "traffic_cone", (wz_x - 2, wz_x + 10), st.in_y, 0.0, tries=20)
    _ensure(b, "traffic_cone", xr, [st.in_y, st.walk_r, st.walk_l], 0.0)
    _ensure(b, "barrier", xr, [st.kerb_l, st.kerb_r, st.walk_l, st.walk_r], 0.0)


def _traffic(b: WorldBuilder, rng: np.random.Generator, st: _Street, lo: np.ndarray, hi: np.ndarray) -> None:
    """Optional extra traffic and people over the whole world."""
    area = (hi[0] - lo[0]) / 100.0
    extra = {"car": 14, "truck": 2, "bus": 1, "motorcycle": 2, "pedestrian": 12, "bicycle": 3}
    for cls, n in extra.items():
        for _ in range(int(rng.poisson(n * area))):
            if cls == "pedestrian":
                yr = _pick(rng, st.walk_l, st.walk_r)
            elif cls in ("bicycle", "motorcycle"):
                yr = _pick(rng, st.walk_l, st.kerb_r)
            else:
                yr = st.in_y if rng.random() < 0.5 else _pick(rng, st.kerb_l, st.kerb_r)
            yaw = rng.uniform(-np.pi, np.pi) if cls == "pedestrian" else (0.0 if rng.random() < 0.5 else np.pi)
            _place(b, cls, (lo[0], hi[0]), yr, yaw, tries=3)


def _vegetation(b: WorldBuilder, rng: np.random.Generator, st: _Street, lo: np.ndarray, hi: np.ndarray,
                xr: tuple[float, float]) -> None:
    """Street trees on the sidewalk / grass edge, poles (manmade), park trees and bushes on the open terrain, and a
    tree and a building corner guaranteed in ``xr``."""
    for sgn, y_tree in ((1, st.road_l + st.walk + st.grass / 2), (-1, st.road_r - st.walk - st.grass / 2)):
        x = lo[0] + rng.uniform(0, 8)
        while x < hi[0]:
            in_crossing = st.cross and abs(x - st.cx) < st.cw / 2 + st.walk
            if not in_crossing and not (rng.random() < 0.65 and _tree(b, x, y_tree, rng.uniform(1.5, 3.0), True)):
                b.box(x, y_tree - sgn * st.grass / 2, 0.0, 0.3, 0.3, 0.0, rng.uniform(4.0, 6.0), _L["manmade"],
                          b.new_id(), check=True)
            x += rng.uniform(6, 11)
    # park trees on the remaining open terrain
    terrain = np.take_along_axis(b.labels, b.surface_k()[..., None], axis=2)[..., 0] == _L["terrain"]
    for _ in range(int(rng.poisson(0.03 * terrain.sum() * b.v * b.v))):
        i, j = int(rng.integers(b.shape[0])), int(rng.integers(b.shape[1]))
        if terrain[i, j] and not b.taken[i, j]:
            if rng.random() < 0.6:
                _tree(b, b.xs[i], b.ys[j], rng.uniform(1.5, 3.5), check=True)
            else:  # a bush
                b.ellipsoid(b.xs[i], b.ys[j], 0.3, rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.2), _L["vegetation"],
                            b.new_id())
    # one tree guaranteed in the common region
    tx = rng.uniform(*xr)
    ty = st.road_l + st.walk + st.grass / 2 if rng.random() < 0.5 else st.road_r - st.walk - st.grass / 2
    _tree(b, tx, ty, 1.8, check=False)
    # one building corner guaranteed inside the grid laterally
    by = st.road_l + st.walk + st.grass if rng.random() < 0.5 else st.road_r - st.walk - st.grass - 4.0
    b.box(rng.uniform(*xr), by + 2.0, 0.0, 6.0, 4.0, 0.0, rng.uniform(4, 10), _L["manmade"], b.new_id())



def generate_scene(seed: int, index: int, pc_range: tuple[float, ...], voxel_size: float,
                   native_size: tuple[int, int], frames: int = 1) -> Scene:
    """Generate scene ``index`` of the dataset with base ``seed`` (identical for identical arguments).

    ``pc_range`` / ``voxel_size`` describe the LiDAR label grid (the world is built at that voxel size);
    ``frames`` key frames are spaced :data:`FRAME_STEP` metres apart along the ego lane. The steps draw from one
    generator in a fixed order: the street, the buildings, the required objects, the traffic, the vegetation, the
    noise, the placement in the global frame and the rig's jitter.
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
    lo, hi, shape, wc = _world_box(r, v, ego, lidar2ego)
    b = WorldBuilder(lo, shape, v, rng)
    common_x = (wc[:, 0].max() - (r[4] - r[1]) + 2.0, wc[:, 0].min() + (r[4] - r[1]) - 2.0)  # seen by all frames
    st = _street(b, rng, r, ego, common_x)
    _buildings(b, rng, st, lo, hi)
    _required_objects(b, rng, st, common_x)
    _traffic(b, rng, st, lo, hi)
    _vegetation(b, rng, st, lo, hi, common_x)
    # the ego body is not part of the labels (SurroundOcc removes it) and the cameras must sit in free space
    for e in ego:
        b.box(e[0] + 1.4, e[1], 0.0, 5.0, 2.2, 0.0, 2.2, EMPTY, 0)
    labels = hollow(b.labels)
    noise = _noise_mask(labels, rng)
    lines = tuple(st.lane / 2 + k * st.lane for k in range(st.lanes_left))
    gap = (st.cx - st.cw / 2, st.cx + st.cw / 2) if st.cross else None
    world = World(labels, noise, b.instance, lo, v, lines, gap, b.surface_k())
    yaw_g = rng.uniform(-np.pi, np.pi)
    w2g = np.eye(4)
    w2g[:3, :3] = yaw_matrix(yaw_g)
    w2g[:3, 3] = [rng.uniform(300, 2000), rng.uniform(300, 2000), 0.0]
    az = rng.uniform(-np.pi, np.pi)
    sun = np.array([0.5 * np.cos(az), 0.5 * np.sin(az), 0.866], dtype=np.float32)
    return Scene(f"synth{seed:04d}{index:06d}", world, nuscenes_rig(native_size, rng), lidar2ego, ego, w2g,
                 (int(native_size[0]), int(native_size[1])), sun)



def _relief(b: WorldBuilder, rng: np.random.Generator, edge_l: float, edge_r: float,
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


def _tree(b: WorldBuilder, x: float, y: float, radius: float, check: bool) -> bool:
    """A trunk and a crown (both vegetation, as in nuScenes); False if the trunk's spot is taken."""
    trunk = b.rng.uniform(1.2, 2.2)
    if not b.box(x, y, 0.0, 0.4, 0.4, 0.0, trunk, _L["vegetation"], b.new_id(), check=check):
        return False
    b.ellipsoid(x, y, trunk + radius * 0.6, radius, radius * 0.8, _L["vegetation"], b.new_id())
    return True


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
