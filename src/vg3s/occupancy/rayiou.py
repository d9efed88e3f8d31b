"""RayIoU, the ray-based occupancy metric of SparseOcc, and the voxel ray marcher behind it (torch).

Follows SparseOcc (MCG-NJU/SparseOcc) ``loaders/ray_metrics.py``, ``loaders/ego_pose_dataset.py`` and the
ray-marching kernel ``lib/dvr/dvr.cu`` (``render_forward``, phase ``test``):

* **Rays.** From each of up to 8 origins, 14040 LiDAR-like rays are cast (:func:`lidar_ray_directions`:
  39 pitch angles, the first ten ``-atan(1 / k)`` for ``k = 1..10``, then in steps of the last difference up
  to the first angle >= 0.21 rad; 360 azimuths at 1 degree). The origins (:func:`scene_ray_origins`) are the
  LiDAR positions of every key frame of the scene (the current one included) in the current ego frame,
  kept if ``|x| < 39`` and ``|y| < 39`` m, subsampled to 8 at ``round(linspace(0, n - 1, 8))``.
* **Marching.** Amanatides-Woo voxel traversal from the voxel ``trunc(origin)`` (grid units), ties broken
  in the order z, y, x as the kernel does; voxel ``v`` along the ray gets the distance at which the ray
  *leaves* it. A ray ends at the first occupied voxel (``label != free``): its label and exit distance.
  A ray that leaves the grid without a hit takes the label (free) and exit distance of the last voxel it
  crossed; one that never enters the grid takes the label of voxel ``(0, 0, 0)`` and distance ``-1`` voxel
  (what the kernel's initial values give). At most 1001 voxels are visited (the kernel's ``MAX_STEP``).
  Voxel-unit origins and ray end points are rounded to float32 and the distance is stored in float32
  before it is scaled to metres, as in the reference; the marching itself is float64.
* **Metric.** Prediction and ground truth are marched with the same rays; only rays whose ground-truth
  label is not free count. Per class ``c`` (free included), summed over all samples: ``gt[c]`` rays with
  ground-truth label ``c``, ``pred[c]`` rays with predicted label ``c``, and per threshold
  ``t in (1, 2, 4)`` m ``tp[t, c]`` rays with both labels ``c`` and ``|d_pred - d_gt| < t``.
  ``IoU[t, c] = tp / (gt + pred - tp)`` for every class but free (NaN when the class never occurs);
  ``RayIoU@t`` is the NaN-mean over classes and ``RayIoU`` the NaN-mean over all ``(t, c)``.

Deviations: none in the computation. Values are returned in percent (the reference returns fractions),
as :class:`vg3s.occupancy.metrics.OccupancyMetrics` does; the free label and the grid are parameters
(the reference hard-codes Occ3D's ``free = 17``, ``[-40, -40, -1, 40, 40, 5.4]`` m and 0.4 m voxels, the
defaults here); labels outside ``[0, num_labels)`` are rejected rather than treated as occupied.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from vg3s.interfaces import ContractError

from .counts import CountAccumulator

__all__ = [
    "RAYIOU_THRESHOLDS", "OCC3D_PC_RANGE", "OCC3D_VOXEL_SIZE", "MAX_STEPS", "lidar_ray_directions",
    "scene_ray_origins", "cast_rays", "visible_voxels", "RayIoU",
]

#: L1 depth thresholds of RayIoU (metres)
RAYIOU_THRESHOLDS = (1.0, 2.0, 4.0)
#: the grid SparseOcc's ray metric hard-codes (Occ3D-nuScenes, ego frame)
OCC3D_PC_RANGE = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
OCC3D_VOXEL_SIZE = 0.4
#: the kernel stops a ray after this many voxel steps (it visits at most MAX_STEPS + 1 voxels)
MAX_STEPS = 1000


def lidar_ray_directions(device: torch.device | str | None = None) -> Tensor:
    """SparseOcc's ``generate_lidar_rays``: ``[14040, 3]`` float32 unit directions (pitch-major order)."""
    pitch = [-(math.pi / 2 - math.atan(k + 1)) for k in range(10)]
    while pitch[-1] < 0.21:  # nuScenes' LiDAR reaches about +0.21 rad
        pitch.append(pitch[-1] + (pitch[-1] - pitch[-2]))
    p, az = np.meshgrid(np.asarray(pitch), np.deg2rad(np.arange(0, 360, 1)), indexing="ij")
    rays = np.stack([np.cos(p) * np.cos(az), np.cos(p) * np.sin(az), np.sin(p)], axis=-1)
    return torch.from_numpy(rays.reshape(-1, 3).astype(np.float32)).to(device)


def scene_ray_origins(ego2global: np.ndarray, lidar2ego: np.ndarray, ref: int, max_origins: int = 8,
                      xy_limit: float = 39.0) -> np.ndarray:
    """Ray origins of key frame ``ref``: ``[T, 3]`` LiDAR positions of all frames in ``ref``'s ego frame.

    ``ego2global`` / ``lidar2ego``: ``[F, 4, 4]`` of the scene's key frames in time order (SparseOcc's
    ``EgoPoseDataset``). Origins with ``|x|`` or ``|y| >= xy_limit`` are dropped; more than ``max_origins``
    are subsampled at ``round(linspace(0, n - 1, max_origins))``. For a grid in the LiDAR frame pass the
    LiDAR poses as ``ego2global`` and identities as ``lidar2ego``.
    """
    e2g, l2e = np.asarray(ego2global, dtype=np.float64), np.asarray(lidar2ego, dtype=np.float64)
    if e2g.ndim != 3 or e2g.shape[1:] != (4, 4) or l2e.shape != e2g.shape or not 0 <= ref < len(e2g):
        raise ContractError(f"scene_ray_origins needs ego2global and lidar2ego [F, 4, 4] and 0 <= ref < F, got "
                            f"{list(e2g.shape)}, {list(l2e.shape)}, ref={ref}")
    lidar2global = e2g @ l2e
    ref_from_global = np.linalg.inv(lidar2global[ref])
    out = []
    for i in range(len(e2g)):
        # the reference keeps the LiDAR-frame offset in float32 and uses an exact zero for the frame itself
        t = np.zeros(3) if i == ref else (ref_from_global @ lidar2global[i])[:3, 3].astype(np.float32)
        o = l2e[ref][:3] @ np.append(np.asarray(t, dtype=np.float64), 1.0)
        if abs(o[0]) < xy_limit and abs(o[1]) < xy_limit:
            out.append(o)
    if len(out) > max_origins:
        out = [out[i] for i in np.round(np.linspace(0, len(out) - 1, max_origins)).astype(np.int64)]
    return np.stack(out) if out else np.zeros((0, 3))


# --------------------------------------------------------------------------- marching
def _to_grid_units(points: Tensor, pc_range: Sequence[float], voxel_size: float) -> Tensor:
    """Metres -> voxel units, rounded to float32 like the reference's ``.float()`` (then float64)."""
    lower = torch.tensor([float(x) for x in pc_range[:3]], dtype=torch.float32, device=points.device).double()
    scale = torch.tensor(float(voxel_size), dtype=torch.float32, device=points.device).double()
    return ((points.double() - lower) / scale).float().double()


def _march(occ: Tensor, shape: tuple[int, int, int], grid: Tensor, origin: Tensor, end: Tensor,
           max_steps: int, visited: Tensor | None, floor: bool = False
           ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Traverse rays ``origin -> end`` (voxel units, float64 ``[R, 3]``) through ``K`` occupancy grids.

    ``occ``: ``[K, G * X * Y * Z]`` bool, ray ``r`` uses grid block ``grid[r]`` (``[R]`` long). Returns per
    ray and grid the flat voxel index and exit distance (voxel units) of the first occupied voxel
    (``hit [R, K]``, ``hit_flat``, ``hit_d``), and per ray the last voxel inside the grid and its exit
    distance (``last_flat``, ``last_d``) and whether it entered the grid (``entered``). ``visited`` (``[K,
    G * X * Y * Z + 1]`` bool, or None) is set for every voxel a ray crosses up to and including its first
    hit (the extra last slot absorbs the writes of rays that mark nothing, so no boolean indexing is needed).
    The first voxel is ``trunc(origin)`` like the reference kernel's ``int()``, or ``floor(origin)`` with
    ``floor`` (they differ only for origins below the grid's lower corner, where ``floor`` is right).
    """
    n, k = origin.shape[0], occ.shape[0]
    dev = origin.device
    dims = torch.tensor(shape, device=dev)
    stride = torch.tensor([shape[1] * shape[2], shape[2], 1], device=dev)
    trash = occ.shape[1]  # index of the spare slot of ``visited``
    d = (end - origin) / (end - origin).norm(dim=1, keepdim=True)
    inf = torch.tensor(math.inf, dtype=torch.float64, device=dev)
    # per-ray state, compacted to the live rays from time to time; ``ids`` maps it back to the output rows
    v = (torch.floor(origin) if floor else torch.trunc(origin)).long()  # trunc: C++ int(), toward zero
    step = torch.where(d >= 0, 1, -1)
    tmax = torch.where(d != 0, (v + (step > 0).long() - origin) / d, inf)
    tdelta = torch.where(d != 0, step / d, inf)
    block = grid * (shape[0] * shape[1] * shape[2])
    ids = torch.arange(n, device=dev)
    hit = torch.zeros(n, k, dtype=torch.bool, device=dev)
    hit_flat = torch.zeros(n, k, dtype=torch.long, device=dev)
    hit_d = torch.zeros(n, k, dtype=torch.float64, device=dev)
    last_flat = torch.zeros(n, dtype=torch.long, device=dev)
    last_d = torch.zeros(n, dtype=torch.float64, device=dev)
    entered = torch.zeros(n, dtype=torch.bool, device=dev)
    active = torch.ones(n, dtype=torch.bool, device=dev)
    out = [torch.empty_like(x) for x in (hit, hit_flat, hit_d, last_flat, last_d, entered)]

    def flush(rows: Tensor) -> None:
        for dst, src in zip(out, (hit, hit_flat, hit_d, last_flat, last_d, entered)):
            dst[ids[rows]] = src[rows]

    for _ in range(max_steps + 1):
        inside = ((v >= 0) & (v < dims)).all(dim=1)
        active &= inside | ~entered  # a ray that was inside and left is done
        if not bool(active.any()):
            break
        live = int(active.sum())
        if live < 0.5 * len(active):  # compact: write out the finished rays, keep the live ones
            flush(~active)
            keep = active.nonzero()[:, 0]
            ids, v, step, tmax, tdelta, block, hit, hit_flat, hit_d, last_flat, last_d, entered, inside = (
                x[keep] for x in (ids, v, step, tmax, tdelta, block, hit, hit_flat, hit_d, last_flat, last_d,
                                  entered, inside))
            active = torch.ones(live, dtype=torch.bool, device=dev)
        tx, ty, tz = tmax.unbind(1)
        axis = torch.where((tx < ty) & (tx < tz), 0, torch.where((tx >= ty) & (ty < tz), 1, 2))
        exit_d = tmax.gather(1, axis[:, None])[:, 0]
        cur = inside & active
        flat = block + (v.clamp(min=0) * stride).sum(dim=1).clamp(max=stride[0] * shape[0] - 1)
        last_flat = torch.where(cur, flat, last_flat)
        last_d = torch.where(cur, exit_d, last_d)
        entered |= cur
        open_ = cur[:, None] & ~hit  # [R, K] rays still looking in grid k
        if visited is not None:
            for g in range(k):
                visited[g, torch.where(open_[:, g], flat, trash)] = True
        new = open_ & occ[:, flat].T
        hit_flat = torch.where(new, flat[:, None], hit_flat)
        hit_d = torch.where(new, exit_d[:, None], hit_d)
        hit |= new
        active &= ~hit.all(dim=1)
        sel = torch.nn.functional.one_hot(axis, 3).bool()
        v = v + torch.where(sel, step, 0)
        tmax = torch.where(sel, tmax + tdelta, tmax)
    flush(torch.ones(len(ids), dtype=torch.bool, device=dev))
    return tuple(out)  # type: ignore[return-value]


def _check_grid(labels: Tensor, num_labels: int, name: str) -> None:
    if labels.is_floating_point() or labels.dtype == torch.bool:
        raise ContractError(f"{name} must hold integer labels, got {labels.dtype}")
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= num_labels):
        raise ContractError(f"{name} labels must lie in [0, {num_labels}), got [{int(labels.min())}, "
                            f"{int(labels.max())}]")


def cast_rays(labels: Tensor, origins: Tensor, directions: Tensor, free_label: int,
              pc_range: Sequence[float] = OCC3D_PC_RANGE, voxel_size: float = OCC3D_VOXEL_SIZE,
              max_steps: int = MAX_STEPS) -> tuple[Tensor, Tensor]:
    """Cast every direction from every origin through label grids, as SparseOcc's ``process_one_sample``.

    Args:
        labels: ``[B, K, X, Y, Z]`` integer labels; the ``K`` grids of a sample share its rays (e.g. the
            prediction and the ground truth), voxel ``[i, j, k]`` covers ``pc_range[:3] + [i, j, k] * voxel_size``.
        origins: ``[B, T, 3]`` ray origins in metres (grid frame).
        directions: ``[N, 3]`` ray directions (e.g. :func:`lidar_ray_directions`).
        free_label: the label of empty space; every other label is occupied.

    Returns:
        ``(labels [B, K, T, N] long, distances [B, K, T, N] float32 metres)``: label and exit distance of the
        first occupied voxel of each ray (see the module docstring for rays without a hit).
    """
    if labels.dim() != 5 or origins.dim() != 3 or origins.shape[0] != labels.shape[0] or origins.shape[2] != 3 \
            or directions.dim() != 2 or directions.shape[1] != 3:
        raise ContractError(f"cast_rays needs labels [B, K, X, Y, Z], origins [B, T, 3] and directions [N, 3], got "
                            f"{list(labels.shape)}, {list(origins.shape)}, {list(directions.shape)}")
    b, k = labels.shape[:2]
    shape = tuple(int(s) for s in labels.shape[2:])
    t, n = origins.shape[1], directions.shape[0]
    dev = labels.device
    origins, directions = origins.to(dev), directions.to(dev)
    # the reference adds float32 unit rays to the (float64) origins, then converts both to float32 grid units
    o_m = origins.double()[:, :, None, :].expand(b, t, n, 3)
    e_m = directions.float().double()[None, None] + o_m
    o_v, e_v = _to_grid_units(o_m, pc_range, voxel_size), _to_grid_units(e_m, pc_range, voxel_size)
    flat_labels = labels.movedim(1, 0).reshape(k, -1)
    grid = torch.arange(b, device=dev).repeat_interleave(t * n)
    hit, hit_flat, hit_d, last_flat, last_d, entered = _march(
        flat_labels != free_label, shape, grid, o_v.reshape(-1, 3), e_v.reshape(-1, 3), max_steps, None)
    corner = grid * (shape[0] * shape[1] * shape[2])  # voxel (0, 0, 0) of the ray's grid
    flat = torch.where(hit, hit_flat, torch.where(entered, last_flat, corner)[:, None])
    dist = torch.where(hit, hit_d, torch.where(entered, last_d, -1.0)[:, None])
    out = torch.stack([flat_labels[g].gather(0, flat[:, g]) for g in range(k)], dim=1)
    metres = dist.float() * torch.tensor(float(voxel_size), dtype=torch.float32, device=dev)
    return (out.view(b, t, n, k).permute(0, 3, 1, 2).long(), metres.view(b, t, n, k).permute(0, 3, 1, 2))


def visible_voxels(occupied: Tensor, origins: Tensor, directions: Tensor, pc_range: Sequence[float],
                   voxel_size: float, max_steps: int | None = None) -> Tensor:
    """Voxels crossed by at least one ray up to and including its first occupied voxel (a visibility mask).

    Args:
        occupied: ``[X, Y, Z]`` bool grid.
        origins: ``[T, 3]`` metres (e.g. camera centres or LiDAR positions in the grid frame).
        directions: ``[T, N, 3]`` per-origin directions, or ``[N, 3]`` shared by all origins.

    Returns:
        ``[X, Y, Z]`` bool. Rays use the traversal of :func:`cast_rays` (starting from ``floor`` of the origin, so
        origins outside the grid on any side are right); ``max_steps`` defaults to ``X + Y + Z + 3``, enough
        to cross the grid from inside it.
    """
    if occupied.dim() != 3 or origins.dim() != 2 or origins.shape[1] != 3:
        raise ContractError(f"visible_voxels needs occupied [X, Y, Z] and origins [T, 3], got "
                            f"{list(occupied.shape)}, {list(origins.shape)}")
    dev = occupied.device
    t = origins.shape[0]
    dirs = directions.to(dev)
    if dirs.dim() == 2:
        dirs = dirs[None].expand(t, *dirs.shape)
    if dirs.dim() != 3 or dirs.shape[0] != t or dirs.shape[2] != 3:
        raise ContractError(f"visible_voxels: directions must be [T, N, 3] or [N, 3], got {list(directions.shape)}")
    shape = tuple(int(s) for s in occupied.shape)
    o_m = origins.to(dev).double()[:, None, :].expand_as(dirs)
    o_v = _to_grid_units(o_m, pc_range, voxel_size).reshape(-1, 3)
    e_v = _to_grid_units(o_m + dirs.double(), pc_range, voxel_size).reshape(-1, 3)
    visited = torch.zeros(1, occupied.numel() + 1, dtype=torch.bool, device=dev)
    steps = sum(shape) + 3 if max_steps is None else int(max_steps)
    _march(occupied.reshape(1, -1).bool(), shape, torch.zeros(len(o_v), dtype=torch.long, device=dev), o_v, e_v,
           steps, visited, floor=True)
    return visited[0, :-1].view(shape)


# --------------------------------------------------------------------------- the metric
class RayIoU(CountAccumulator):
    """Streaming RayIoU (SparseOcc) over a data set.

    Args:
        class_names: names of the labels ``0 .. num_labels - 1`` (Occ3D: ``'others' .. 'vegetation', 'free'``).
        free_label: the empty-space label (Occ3D: 17); it is marched through and gets no IoU.
        pc_range / voxel_size: the label grid (defaults: Occ3D-nuScenes).
        thresholds: L1 depth thresholds in metres.
        directions: ``[N, 3]`` ray directions; default :func:`lidar_ray_directions`.

    ``state()`` is an int64 tensor ``[2 + len(thresholds), num_labels]`` (rows: ground-truth rays, predicted
    rays, true positives per threshold) that sums across processes (:meth:`all_reduce`) and data splits.
    """

    def __init__(self, class_names: Sequence[str], free_label: int,
                 pc_range: Sequence[float] = OCC3D_PC_RANGE, voxel_size: float = OCC3D_VOXEL_SIZE,
                 thresholds: Sequence[float] = RAYIOU_THRESHOLDS, directions: Tensor | None = None) -> None:
        self.class_names = tuple(class_names)
        self.num_labels = len(self.class_names)
        if not 0 <= free_label < self.num_labels:
            raise ContractError(f"RayIoU: free_label {free_label} is not one of the {self.num_labels} labels")
        if not thresholds or any(float(x) <= 0 for x in thresholds):
            raise ContractError(f"RayIoU: thresholds must be positive metres, got {list(thresholds)}")
        self.free_label = int(free_label)
        self.pc_range, self.voxel_size = tuple(float(x) for x in pc_range), float(voxel_size)
        self.thresholds = tuple(float(x) for x in thresholds)
        self.directions = lidar_ray_directions() if directions is None else directions.detach().float().cpu()
        self._counts = torch.zeros(2 + len(self.thresholds), self.num_labels, dtype=torch.int64)

    def reset(self) -> None:
        self._counts.zero_()

    @torch.no_grad()
    def update(self, pred: Tensor, gt: Tensor, origins: Tensor | Sequence[Tensor]) -> None:
        """Add a batch: ``pred`` / ``gt`` labels ``[B, X, Y, Z]``; ``origins`` ``[B, T, 3]`` metres or a list of
        ``[T_b, 3]`` (samples may have different numbers of origins, e.g. from :func:`scene_ray_origins`)."""
        if pred.shape != gt.shape or pred.dim() != 4:
            raise ContractError(f"RayIoU.update: pred {list(pred.shape)} and gt {list(gt.shape)} must both be "
                                "[B, X, Y, Z] label grids")
        _check_grid(pred, self.num_labels, "RayIoU.update: pred")
        _check_grid(gt, self.num_labels, "RayIoU.update: gt")
        per_sample = list(origins) if not isinstance(origins, Tensor) else list(origins.unbind(0))
        if len(per_sample) != pred.shape[0]:
            raise ContractError(f"RayIoU.update: {len(per_sample)} origin sets for {pred.shape[0]} samples")
        thr = torch.tensor(self.thresholds, dtype=torch.float32, device=pred.device)
        for i, o in enumerate(per_sample):
            o = torch.as_tensor(o, dtype=torch.float64).reshape(-1, 3).to(pred.device)
            if len(o) == 0:
                continue
            grids = torch.stack([pred[i], gt[i]])[None]
            lab, dist = cast_rays(grids, o[None], self.directions, self.free_label, self.pc_range, self.voxel_size)
            lp, lg = lab[0, 0].reshape(-1), lab[0, 1].reshape(-1)
            dp, dg = dist[0, 0].reshape(-1), dist[0, 1].reshape(-1)
            valid = lg != self.free_label  # evaluate rays that hit something in the ground truth
            lp, lg, dp, dg = lp[valid], lg[valid], dp[valid], dg[valid]
            n = self.num_labels
            rows = [torch.bincount(lg, minlength=n), torch.bincount(lp, minlength=n)]
            close = (dp - dg).abs()[None, :] < thr[:, None]  # [n_thr, R]
            same = lp == lg
            rows += [torch.bincount(lg[same & c], minlength=n) for c in close]
            self._counts += torch.stack(rows).cpu()

    def compute(self) -> dict:
        """``{"rayiou", "rayiou@<t>" per threshold, "per_class": {name: {"@<t>": iou}}}`` in percent (NaN-means
        over the classes that occur; NaN when none does)."""
        gt, pr, tp = self._counts[0].double(), self._counts[1].double(), self._counts[2:].double()
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = (tp / (gt + pr - tp)).numpy()  # [n_thr, L], NaN where 0 / 0
        keep = [c for c in range(self.num_labels) if c != self.free_label]
        iou = iou[:, keep]
        out: dict = {}
        out["rayiou"] = 100.0 * _nanmean(iou)
        for j, t in enumerate(self.thresholds):
            out[f"rayiou@{t:g}"] = 100.0 * _nanmean(iou[j])
        out["per_class"] = {self.class_names[c]: {f"@{t:g}": 100.0 * float(iou[j, i])
                                                  for j, t in enumerate(self.thresholds)}
                            for i, c in enumerate(keep)}
        return out


def _nanmean(a: np.ndarray) -> float:
    """Mean of the non-NaN entries (NaN if there are none), as ``np.nanmean`` without its empty-slice warning."""
    ok = ~np.isnan(a)
    return float(a[ok].mean()) if ok.any() else math.nan
