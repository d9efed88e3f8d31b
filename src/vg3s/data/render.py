"""Vectorised numpy ray casting of a voxel world into camera images.

Each pixel centre ``(i + 0.5, j + 0.5)`` shoots a ray ``cam2world @ K^-1 [u, v, 1]``; all rays of
a camera march together through the voxel lattice with the Amanatides-Woo DDA (one voxel
boundary per step, finished rays compacted away), so the first occupied voxel, the entry face and
the distance are exact. Colour = per-class albedo x per-instance tint x per-voxel texture, shaded by
the entry-face normal against a sun direction, blended with haze by distance; rays that leave the
world see a sky gradient. Because the ray of a pixel comes from the same ``K`` and ``cam2ego`` the
info file stores, what a pixel shows is what ``lidar2img`` says is there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .formats.nuscenes.labels import SURROUNDOCC_LABELS
from .scene import EMPTY, Scene, World

__all__ = ["Hits", "cast_rays", "camera_rays", "render_view", "RenderedView", "ALBEDO"]

_BASE = {  # realistic colours (RGB in [0, 1]), not the paper's display colours
    "barrier": (0.80, 0.42, 0.16), "bicycle": (0.20, 0.22, 0.30), "bus": (0.85, 0.72, 0.20),
    "car": (0.55, 0.57, 0.62), "construction_vehicle": (0.90, 0.68, 0.10), "motorcycle": (0.35, 0.08, 0.08),
    "pedestrian": (0.30, 0.28, 0.40), "traffic_cone": (0.98, 0.40, 0.05), "trailer": (0.70, 0.68, 0.62),
    "truck": (0.75, 0.75, 0.78), "driveable_surface": (0.24, 0.24, 0.26), "other_flat": (0.46, 0.42, 0.37),
    "sidewalk": (0.63, 0.61, 0.58), "terrain": (0.34, 0.45, 0.20), "manmade": (0.72, 0.62, 0.50),
    "vegetation": (0.14, 0.38, 0.10),
}
#: base albedo ``[18, 3]`` per label (noise and empty never occur as world voxels)
ALBEDO = np.array([(0.5, 0.5, 0.5), *(_BASE[name] for name in SURROUNDOCC_LABELS.class_names[1:-1]), (0.0, 0.0, 0.0)],
                  dtype=np.float32)

# per-instance paint of some classes (the instance id picks one); the others only get a brightness tint
_PAINTS = {SURROUNDOCC_LABELS.label_of(name): paints for name, paints in {
    "car": [(0.85, 0.86, 0.88), (0.08, 0.08, 0.09), (0.55, 0.57, 0.62), (0.60, 0.08, 0.08), (0.10, 0.20, 0.50),
            (0.30, 0.32, 0.34)],
    "bus": [(0.85, 0.72, 0.20), (0.90, 0.90, 0.88), (0.70, 0.12, 0.10), (0.15, 0.35, 0.65)],
    "truck": [(0.90, 0.90, 0.90), (0.65, 0.15, 0.10), (0.15, 0.30, 0.60), (0.20, 0.45, 0.25)],
    "pedestrian": [(0.10, 0.12, 0.25), (0.08, 0.08, 0.08), (0.60, 0.12, 0.12), (0.70, 0.62, 0.48),
                   (0.25, 0.40, 0.25)],
    "manmade": [(0.72, 0.62, 0.50), (0.55, 0.25, 0.18), (0.60, 0.60, 0.62), (0.85, 0.83, 0.78), (0.40, 0.38, 0.36)],
    "trailer": [(0.70, 0.68, 0.62), (0.85, 0.85, 0.85), (0.40, 0.28, 0.18)],
    "barrier": [(0.80, 0.42, 0.16), (0.60, 0.60, 0.58), (0.85, 0.85, 0.85)],
}.items()}
_MANMADE = SURROUNDOCC_LABELS.label_of("manmade")
_ROAD = SURROUNDOCC_LABELS.label_of("driveable_surface")
_SKY_HORIZON = np.array([0.80, 0.85, 0.90], dtype=np.float32)
_SKY_ZENITH = np.array([0.33, 0.52, 0.82], dtype=np.float32)
_HAZE_DISTANCE = 120.0  # metres for 1 - 1/e haze


@dataclass
class Hits:
    """First occupied voxel along each ray (``-1`` / ``inf`` for rays that leave the world).

    Attributes:
        voxel: ``[N, 3]`` int world voxel index.
        depth: ``[N]`` float distance along the (unit) ray in metres.
        axis: ``[N]`` int8 axis (0, 1, 2) of the entry face.
        sign: ``[N]`` int8 direction the ray stepped along ``axis`` (+1 / -1); the face normal is ``-sign``.
    """

    voxel: np.ndarray
    depth: np.ndarray
    axis: np.ndarray
    sign: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.axis >= 0


def cast_rays(world: World, origins: np.ndarray, dirs: np.ndarray) -> Hits:
    """March rays ``origins [N, 3]`` + t ``dirs [N, 3]`` (world metres, unit dirs) through ``world``.

    Origins must lie inside the world and in empty voxels (cameras are). Per-axis arrays and
    ``where=`` updates avoid fancy indexing; finished rays are masked and compacted away in batches.
    """
    shape = world.labels.shape
    flat_occ = (world.labels != EMPTY).ravel()
    strides = (shape[1] * shape[2], shape[2], 1)
    n = len(dirs)
    p = (origins - world.lower) / world.voxel_size
    if (p < 0).any() or (p >= np.asarray(shape)).any():
        raise ValueError("cast_rays: every ray origin must lie inside the world")
    base = np.floor(p).astype(np.int64)
    pos = dirs >= 0
    with np.errstate(divide="ignore"):
        inv = (1.0 / np.abs(dirs)).astype(np.float32)
    # per axis: voxel index, step, distance (in voxels) to the next boundary, distance between boundaries
    idx = [base[:, a].copy() for a in range(3)]
    step = [np.where(pos[:, a], 1, -1) for a in range(3)]
    tmax = [np.where(pos[:, a], base[:, a] + 1 - p[:, a], p[:, a] - base[:, a]).astype(np.float32) * inv[:, a]
            for a in range(3)]
    tdel = [inv[:, a] for a in range(3)]
    fstep = [step[a] * strides[a] for a in range(3)]
    flat = base @ np.asarray(strides)
    ids = np.arange(n)
    alive = np.ones(n, dtype=bool)
    voxel = np.full((n, 3), -1, dtype=np.int64)
    depth = np.full(n, np.inf, dtype=np.float64)
    axis = np.full(n, -1, dtype=np.int8)
    sign = np.zeros(n, dtype=np.int8)
    for _ in range(sum(shape) + 3):
        m0 = (tmax[0] <= tmax[1]) & (tmax[0] <= tmax[2])
        m1 = ~m0 & (tmax[1] <= tmax[2])
        m2 = ~(m0 | m1)
        masks = (m0, m1, m2)
        t = np.where(m0, tmax[0], np.where(m1, tmax[1], tmax[2]))
        out = np.zeros(len(ids), dtype=bool)
        for a in range(3):
            m = masks[a]
            np.add(tmax[a], tdel[a], out=tmax[a], where=m)
            np.add(idx[a], step[a], out=idx[a], where=m)
            np.add(flat, fstep[a], out=flat, where=m)
            out |= m & ((idx[a] < 0) | (idx[a] >= shape[a]))
        out &= alive
        hit = alive & ~out & flat_occ[np.where(out | ~alive, 0, flat)]
        if hit.any():
            hid = ids[hit]
            voxel[hid] = np.stack([idx[a][hit] for a in range(3)], axis=1)
            depth[hid] = t[hit] * world.voxel_size
            axis[hid] = np.where(m0[hit], 0, np.where(m1[hit], 1, 2))
            sign[hid] = np.where(m0, step[0], np.where(m1, step[1], step[2]))[hit]
        alive &= ~(hit | out)
        live = int(alive.sum())
        if live == 0:
            break
        if live < 0.7 * len(ids):  # compact
            keep = alive
            ids, flat, alive = ids[keep], flat[keep], alive[keep]
            idx, step, tmax, tdel, fstep = ([x[keep] for x in xs] for xs in (idx, step, tmax, tdel, fstep))
    return Hits(voxel, depth, axis, sign)


def camera_rays(k: np.ndarray, cam2world: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions ``[H * W, 3]`` (row-major) through pixel centres, and the camera centre ``[3]``."""
    h, w = size
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    pix = np.stack([u.ravel(), v.ravel(), np.ones(h * w)], axis=1)
    d = pix @ np.linalg.inv(k).T @ cam2world[:3, :3].T
    return d / np.linalg.norm(d, axis=1, keepdims=True), cam2world[:3, 3].copy()


def _hash01(x: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer (a cheap integer hash)."""
    h = (x.astype(np.uint64) * np.uint64(2654435761) + np.uint64(salt * 40503 + 17)) % np.uint64(4294967291)
    h = (h ^ (h >> np.uint64(13))) * np.uint64(1274126177) % np.uint64(4294967291)
    return (h % np.uint64(10007)).astype(np.float32) / 10007.0


def _albedo(world: World, hits: Hits, labels: np.ndarray) -> np.ndarray:
    """``[M, 3]`` colour of the hit voxels: class albedo, per-instance paint / tint, per-voxel texture."""
    inst = world.instance[tuple(hits.voxel[hits.hit].T)]
    col = ALBEDO[labels].copy()
    for lab, paints in _PAINTS.items():
        m = labels == lab
        if m.any():
            pick = (_hash01(inst[m], 1) * len(paints)).astype(int)
            col[m] = np.asarray(paints, dtype=np.float32)[pick]
    col *= (0.85 + 0.3 * _hash01(inst, 2))[:, None]  # per-instance brightness
    flat = np.ravel_multi_index(tuple(hits.voxel[hits.hit].T), world.labels.shape)
    col *= (0.92 + 0.16 * _hash01(flat, 3))[:, None]  # per-voxel texture
    return col


def _windows(col: np.ndarray, labels: np.ndarray, axis: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Darken a window pattern (storeys of 3 m, bays of 2.5 m) onto the walls of manmade voxels."""
    wall = (labels == _MANMADE) & (axis != 2) & (points[:, 2] > 1.0)
    along = np.where(axis == 0, points[:, 1], points[:, 0])  # coordinate along the wall
    fz, fa = np.mod(points[:, 2] / 3.0, 1.0), np.mod(along / 2.5, 1.0)
    win = wall & (fz > 0.35) & (fz < 0.75) & (fa > 0.25) & (fa < 0.75)
    col[win] = col[win] * 0.35 + np.array([0.10, 0.14, 0.20], dtype=np.float32)
    return col


def _lane_marks(world: World, col: np.ndarray, labels: np.ndarray, axis: np.ndarray,
                points: np.ndarray) -> np.ndarray:
    """Paint 0.15 m wide dashed lane lines (3 m dash, 3 m gap) onto the top faces of the road."""
    if not world.lane_lines:
        return col
    top = (labels == _ROAD) & (axis == 2)
    near = np.min(np.abs(points[:, 1:2] - np.asarray(world.lane_lines)[None]), axis=1) < 0.075
    mark = top & near & (np.mod(points[:, 0], 6.0) < 3.0)
    if world.marking_gap is not None:
        mark &= (points[:, 0] < world.marking_gap[0]) | (points[:, 0] > world.marking_gap[1])
    col[mark] = 0.9
    return col


@dataclass
class RenderedView:
    """One rendered camera: ``rgb [H, W, 3]`` uint8, ``labels [H, W]`` uint8 (17 = sky), ``depth [H, W]`` metres
    (``inf`` = sky) and ``voxel [H, W, 3]`` the hit world voxel (``-1`` = sky)."""

    rgb: np.ndarray
    labels: np.ndarray
    depth: np.ndarray
    voxel: np.ndarray


def render_view(scene: Scene, frame: int, cam: int) -> RenderedView:
    """Render camera ``cam`` (index into ``CAMERA_NAMES``) of key frame ``frame`` of ``scene``."""
    h, w = scene.native_size
    rig = scene.rig[cam]
    dirs, origin = camera_rays(rig.intrinsic, scene.ego2world(frame) @ rig.cam2ego, (h, w))
    hits = cast_rays(scene.world, np.broadcast_to(origin, dirs.shape), dirs)
    hit = hits.hit
    labels = np.full(len(dirs), EMPTY, dtype=np.uint8)
    labels[hit] = scene.world.labels[tuple(hits.voxel[hit].T)]
    # sky gradient by elevation
    elev = np.clip(dirs[:, 2] * 3.0, 0.0, 1.0)[:, None].astype(np.float32)
    rgb = _SKY_HORIZON * (1 - elev) + _SKY_ZENITH * elev
    if hit.any():
        col = _albedo(scene.world, hits, labels[hit])
        normal = np.zeros((int(hit.sum()), 3), dtype=np.float32)
        normal[np.arange(len(normal)), hits.axis[hit]] = -hits.sign[hit]
        points = origin + hits.depth[hit, None] * dirs[hit]
        col = _windows(col, labels[hit], hits.axis[hit], points)
        col = _lane_marks(scene.world, col, labels[hit], hits.axis[hit], points)
        shade = 0.5 + 0.5 * np.clip(normal @ scene.sun, 0.0, 1.0)
        fog = (1.0 - np.exp(-hits.depth[hit] / _HAZE_DISTANCE)).astype(np.float32)[:, None]
        rgb[hit] = (col * shade[:, None]) * (1 - fog) + _SKY_HORIZON * fog
    rgb8 = (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8).reshape(h, w, 3)
    return RenderedView(rgb8, labels.reshape(h, w), hits.depth.reshape(h, w), hits.voxel.reshape(h, w, 3))
