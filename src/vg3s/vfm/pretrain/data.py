"""Pretraining views: rendered surround-view images with per-pixel depth, points, labels and cameras.

Scenes come from the same synthetic world generator as the occupancy dataset
(:func:`vg3s.data.world.generate_scene`), but from the seed :data:`PRETRAIN_SEED`: the occupancy
splits use ``rng([data.synthetic.seed, i])`` for train and ``rng([seed + 1_000_003, i])`` for val
(:func:`vg3s.data.synthetic.scene_seed`), so for any base seed below ``PRETRAIN_SEED - 1_000_003``
(every seed anyone uses) no pretraining scene is an occupancy scene. :func:`check_disjoint` enforces it.

Each sample is one key frame: the six cameras rendered at the native size, resized and cropped to
the VFM input exactly as the occupancy data transforms do (:func:`vg3s.data.transforms.resize_crop_for`;
bicubic RGB, nearest-neighbour targets), with

* ``depth [S, H, W]``: z-depth in metres of each pixel's first hit (``0`` = sky, invalid);
* ``labels [S, H, W]``: the hit voxel's class ``1..16`` or ``17`` for sky;
* ``intrinsic [S, 3, 3]`` at the output size and ``cam_to_ref [S, 4, 4]``: camera ``i`` to camera 0
  (``CAM_FRONT``, VGGT's reference view) -- point maps are ``cam_to_ref @ (K^-1 [u, v, 1] * z)``;
* ``cam_to_ego [S, 4, 4]`` (the rig) and ``ego_to_first [4, 4]``: the ego pose of the key frame in the ego
  frame of its scene's first key frame -- DVGT's targets over ``T`` consecutive key frames of a scene
  (:func:`temporal_targets`).

A pool of samples is rendered once into a cache directory (one ``.npz`` per scene, written
atomically) keyed by a hash of the generation parameters, and reused by later runs.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from vg3s.data.geometry import CAMERA_NAMES, matrix_to_quat
from vg3s.data.render import render_view
from vg3s.data.synthetic import GENERATOR_VERSION, scene_seed
from vg3s.data.transforms import ResizeCrop, resize_crop_for
from vg3s.data.world import EMPTY, generate_scene
from vg3s.fileio import atomic_path

__all__ = ["PRETRAIN_SEED", "SKY_LABEL", "PoolSpec", "check_disjoint", "render_sample", "ensure_pool", "load_pool",
           "pose_encoding", "point_maps", "rigid_encoding", "temporal_targets"]

#: base scene seed of the pretraining pool (scenes ``rng([PRETRAIN_SEED, i])``)
PRETRAIN_SEED = 7_000_000_007
#: label of pixels that see no voxel (the renderer's empty label)
SKY_LABEL = EMPTY
_KEYS = ("images", "depth", "labels", "intrinsic", "cam_to_ref", "cam_to_ego", "ego_to_first")


@dataclass(frozen=True)
class PoolSpec:
    """What a pretraining pool is generated from (every field changes its files).

    ``pc_range`` / ``voxel_size`` fix the world lattice (the demo occupancy grid: 1 m voxels),
    ``native_size`` the rendered size and ``image_size`` the VFM input after resize + crop.
    """

    num_scenes: int = 48
    frames_per_scene: int = 4
    seed: int = PRETRAIN_SEED
    pc_range: tuple[float, ...] = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
    voxel_size: float = 1.0
    native_size: tuple[int, int] = (144, 256)
    image_size: tuple[int, int] = (112, 224)

    @property
    def key(self) -> str:
        payload = json.dumps({"generator": GENERATOR_VERSION, "pool": 3, **asdict(self)}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]

    @property
    def num_samples(self) -> int:
        return self.num_scenes * self.frames_per_scene


def check_disjoint(seed: int, max_base_seed: int = 1_000_000) -> None:
    """Raise a :class:`ValueError` if scenes of ``seed`` can coincide with occupancy splits of base seeds
    ``0..max_base_seed`` (train ``base``, val ``base + 1_000_003``)."""
    lo, hi = scene_seed(0, "train"), scene_seed(max_base_seed, "val")
    if lo <= seed <= hi:
        raise ValueError(f"pretraining seed {seed} lies in the seed range {lo}..{hi} of the occupancy train/val "
                         f"splits; use a seed above {hi} (default {PRETRAIN_SEED})")


def _resample_nearest(x: np.ndarray, rc: ResizeCrop) -> np.ndarray:
    """``x [H0, W0, ...]`` at the native size -> ``[H, W, ...]`` (the native pixel under each output centre)."""
    h, w = rc.target
    rows = np.clip(np.floor((np.arange(h) + 0.5 + rc.top) / rc.scale).astype(int), 0, rc.native[0] - 1)
    cols = np.clip(np.floor((np.arange(w) + 0.5 + rc.left) / rc.scale).astype(int), 0, rc.native[1] - 1)
    return x[rows][:, cols]


def render_sample(spec: PoolSpec, scene_index: int) -> dict[str, np.ndarray]:
    """Render every key frame of pretraining scene ``scene_index``.

    Returns arrays with a leading frame axis ``F``: ``images [F, S, H, W, 3]`` uint8, ``depth [F, S, H, W]``
    float32 metres (0 = sky), ``labels [F, S, H, W]`` uint8, ``intrinsic [F, S, 3, 3]``, ``cam_to_ref [F, S, 4, 4]``,
    ``cam_to_ego [F, S, 4, 4]``, ``ego_to_first [F, 4, 4]``.
    """
    scene = generate_scene(spec.seed, scene_index, spec.pc_range, spec.voxel_size, spec.native_size,
                           spec.frames_per_scene)
    rc = resize_crop_for(spec.native_size, spec.image_size)
    ida = rc.matrix[:3, :3]  # the image-space affine on homogeneous pixels: K' = ida @ K
    ref_inv = np.linalg.inv(scene.rig[0].cam2ego)
    first_inv = np.linalg.inv(scene.ego2world(0))
    out: dict[str, list] = {k: [] for k in _KEYS}
    for f in range(scene.num_frames):
        per_cam: dict[str, list] = {k: [] for k in _KEYS if k != "ego_to_first"}
        for c, rig in enumerate(scene.rig):
            view = render_view(scene, f, c)
            h0, w0 = spec.native_size
            v, u = np.meshgrid(np.arange(h0) + 0.5, np.arange(w0) + 0.5, indexing="ij")
            ray = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(rig.intrinsic).T  # z component 1
            zdepth = np.where(np.isfinite(view.depth), view.depth / np.linalg.norm(ray, axis=-1), 0.0)
            per_cam["images"].append(rc.apply(Image.fromarray(view.rgb)))
            per_cam["depth"].append(_resample_nearest(zdepth.astype(np.float32), rc))
            per_cam["labels"].append(_resample_nearest(view.labels, rc))
            per_cam["intrinsic"].append(ida @ rig.intrinsic)
            per_cam["cam_to_ref"].append(ref_inv @ rig.cam2ego)
            per_cam["cam_to_ego"].append(rig.cam2ego)
        for k, v in per_cam.items():
            out[k].append(np.stack(v))
        out["ego_to_first"].append(first_inv @ scene.ego2world(f))
    arrays = {k: np.stack(v) for k, v in out.items()}
    for k in ("intrinsic", "cam_to_ref", "cam_to_ego", "ego_to_first"):
        arrays[k] = arrays[k].astype(np.float32)
    return arrays


def ensure_pool(spec: PoolSpec, cache_dir: str | os.PathLike, show_progress: bool = True) -> Path:
    """Directory ``<cache_dir>/<spec.key>`` holding one ``scene_XXXXX.npz`` per scene, rendering missing ones.

    Scenes are written atomically, so an interrupted run resumes with the scenes it finished.
    """
    check_disjoint(spec.seed)
    root = Path(os.path.expanduser(str(cache_dir))) / spec.key
    try:
        root.mkdir(parents=True, exist_ok=True)
        (root / "spec.json").write_text(json.dumps(asdict(spec), indent=1))
    except OSError as e:
        raise OSError(f"cannot write the pretraining cache {root}: {e}; pass --cache-dir to a writable "
                      f"directory") from e
    todo = [i for i in range(spec.num_scenes) if not (root / f"scene_{i:05d}.npz").is_file()]
    for i in tqdm(todo, desc="pretraining scenes", unit="scene", disable=not show_progress or not todo):
        arrays = render_sample(spec, i)
        with atomic_path(root / f"scene_{i:05d}.npz") as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **{k: (v.astype(np.float16) if k == "depth" else v) for k, v in arrays.items()})
    return root


def load_pool(root: str | os.PathLike, spec: PoolSpec) -> dict[str, np.ndarray]:
    """All samples of a pool as arrays with a leading sample axis ``M = num_scenes * frames_per_scene``."""
    parts: dict[str, list] = {k: [] for k in _KEYS}
    for i in range(spec.num_scenes):
        path = Path(root) / f"scene_{i:05d}.npz"
        try:
            with np.load(path, allow_pickle=False) as z:
                for k in _KEYS:
                    parts[k].append(z[k])
        except (OSError, ValueError, KeyError) as e:
            raise OSError(f"pretraining cache file {path} is missing or corrupt ({e}); delete it and rerun "
                          f"to render it again") from e
    pool = {k: np.concatenate(v) for k, v in parts.items()}
    if pool["images"].shape[1] != len(CAMERA_NAMES) or pool["images"].shape[2:4] != tuple(spec.image_size):
        raise OSError(f"pretraining cache {root} holds images {pool['images'].shape[1:]}, expected "
                      f"{len(CAMERA_NAMES)} cameras at {tuple(spec.image_size)}; delete it and rerun")
    return pool


def pose_encoding(cam_to_ref: np.ndarray, intrinsic: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """VGGT's ``absT_quaR_FoV`` encoding ``[..., 9]`` of cameras ``cam_to_ref [..., 4, 4]``, ``intrinsic [..., 3, 3]``.

    VGGT's extrinsic maps the reference (first) camera's frame into camera ``i``: ``inv(cam_to_ref)``;
    the encoding is its translation (metres), its rotation as a quaternion (here ``(w, x, y, z)`` with
    ``w >= 0``; VGGT stores ``(x, y, z, w)``) and the vertical / horizontal field of view
    ``2 atan(H / 2 f_y)``, ``2 atan(W / 2 f_x)`` in radians.
    """
    h, w = image_size
    lead = cam_to_ref.shape[:-2]
    ext = np.linalg.inv(cam_to_ref.reshape(-1, 4, 4).astype(np.float64))
    k = intrinsic.reshape(-1, 3, 3).astype(np.float64)
    quat = np.stack([matrix_to_quat(e[:3, :3]) for e in ext])
    fov = np.stack([2 * np.arctan(h / (2 * k[:, 1, 1])), 2 * np.arctan(w / (2 * k[:, 0, 0]))], axis=-1)
    return np.concatenate([ext[:, :3, 3], quat, fov], axis=-1).reshape(*lead, 9).astype(np.float32)


def point_maps(depth: np.ndarray, intrinsic: np.ndarray, cam_to_ref: np.ndarray) -> np.ndarray:
    """Per-pixel points ``[..., H, W, 3]`` in the reference camera: ``cam_to_ref @ (K^-1 [u, v, 1] * z)``.

    ``depth [..., H, W]`` z-depth, ``intrinsic [..., 3, 3]``, ``cam_to_ref [..., 4, 4]``; pixel centres at
    ``(j + 0.5, i + 0.5)``. Sky pixels (depth 0) map to the camera centre and must be masked by the caller.
    """
    h, w = depth.shape[-2:]
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    pix = np.stack([u, v, np.ones_like(u)], -1).astype(np.float32)  # [H, W, 3]
    rays = np.einsum("...ij,hwj->...hwi", np.linalg.inv(intrinsic).astype(np.float32), pix)
    cam = rays * depth[..., None]
    rot, t = cam_to_ref[..., None, None, :3, :3], cam_to_ref[..., None, None, :3, 3]
    return (rot @ cam[..., None])[..., 0] + t


def rigid_encoding(pose: np.ndarray) -> np.ndarray:
    """``[..., 4, 4]`` rigid transforms -> ``[..., 7]``: translation (metres), quaternion ``(w, x, y, z)`` with
    ``w >= 0``."""
    flat = pose.reshape(-1, 4, 4).astype(np.float64)
    quat = np.stack([matrix_to_quat(m[:3, :3]) for m in flat])
    return np.concatenate([flat[:, :3, 3], quat], axis=-1).reshape(*pose.shape[:-2], 7).astype(np.float32)


def temporal_targets(depth: np.ndarray, intrinsic: np.ndarray, cam_to_ego: np.ndarray, ego_to_first: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """DVGT's targets for windows of ``T`` consecutive key frames of one scene.

    Args:
        depth: ``[B, S, H, W]`` z-depth of the window's last frame; ``intrinsic`` / ``cam_to_ego``: ``[B, S, 3|4, 3|4]``
            of that frame.
        ego_to_first: ``[B, T, 4, 4]`` ego poses of the window's frames in the scene's first ego frame.

    Returns:
        ``points [B, S, H, W, 3]``: the last frame's pixels in the ego frame of the window's *first* frame (DVGT's
        global point map in the first ego frame; it needs the ego motion, so the cross-frame attention), and
        ``ego_pose [B, T, 7]``: every frame's ego pose in that frame (:func:`rigid_encoding`; identity at ``t = 0``).
    """
    rel = np.linalg.inv(ego_to_first[:, :1].astype(np.float64)) @ ego_to_first  # [B, T, 4, 4]
    cam_to_first = (rel[:, -1:] @ cam_to_ego).astype(np.float32)  # [B, S, 4, 4]
    return point_maps(depth, intrinsic, cam_to_first), rigid_encoding(rel)
