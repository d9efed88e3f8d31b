"""The synthetic world in the nuScenes + SurroundOcc layout (``data=synthetic``), and the cache of generated roots.

The files are those of the nuScenes + SurroundOcc pipeline, so synthetic data goes through exactly
the loader real data uses:

* ``samples/<CAM>/<token>__<CAM>__<timestamp>.png`` camera images (nuScenes naming);
* ``nuscenes_infos_{train,val}_sweeps_occ.pkl`` info files in the GaussianFormer / SelfOcc format
  (:mod:`.infos`);
* ``surroundocc/samples/<basename of the LIDAR_TOP file>.npy`` labels ``[n, 4] = ix, iy, iz, label``.

No point clouds are written; the ``LIDAR_TOP`` entry only names the file the labels are keyed by.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import multiprocessing
import os
import shutil
import time
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vg3s.data.configs import DataConfig, GridConfig, SyntheticConfig
from vg3s.data.export import frame_timestamp, scene_seed
from vg3s.data.files import atomic_path, save_image, save_labels, save_pickle
from vg3s.data.geometry import CAMERA_NAMES, rotation_quat
from vg3s.data.render import render_view
from vg3s.data.scene import Scene
from vg3s.data.world import generate_scene
from vg3s.errors import DataError
from vg3s.system.host import usable_cpus

from .infos import OCC_DIR, frame_record, info_file
from .labels import SURROUNDOCC_LABELS

__all__ = ["GENERATOR_VERSION", "SplitSpec", "generate_split", "generate_dataset", "ensure_synthetic",
           "cache_key", "scene_seed", "render_frame"]

#: bump when the generator's output changes, so caches are rebuilt
GENERATOR_VERSION = 4


@dataclass(frozen=True)
class SplitSpec:
    """What one split is generated from (everything that changes its files)."""

    name: str
    num_samples: int
    frames_per_scene: int
    seed: int
    pc_range: tuple[float, ...]
    voxel_size: float
    native_size: tuple[int, int]


def render_frame(scene: Scene, frame: int, pc_range: tuple[float, ...], voxel_size: float
                 ) -> tuple[list[np.ndarray], np.ndarray]:
    """The six ``[H, W, 3]`` uint8 images (``CAMERA_NAMES`` order) and the dense labels of a key frame."""
    images = [render_view(scene, frame, c).rgb for c in range(len(CAMERA_NAMES))]
    return images, scene.frame_labels(frame, pc_range, voxel_size)


def _write_scene(scene: Scene, root: Path, spec: SplitSpec, scene_index: int, progress) -> list[dict]:
    frames = []
    for f in range(scene.num_frames):
        ts = frame_timestamp(spec.seed, scene_index, f)
        token = f"{scene.token}{f:03d}"
        images, labels = render_frame(scene, f, spec.pc_range, spec.voxel_size)
        ego2global = scene.ego2global(f)
        pose = {"translation": [float(x) for x in ego2global[:3, 3]], "rotation": rotation_quat(ego2global)}
        sensors = {}
        for rig, img in zip(scene.rig, images):
            rel = f"samples/{rig.name}/{token}__{rig.name}__{ts}.png"
            save_image(img, root / rel)
            sensors[rig.name] = {"filename": rel, "timestamp": ts, "pose": pose,
                                 "calib": {"translation": [float(x) for x in rig.cam2ego[:3, 3]],
                                           "rotation": rotation_quat(rig.cam2ego),
                                           "camera_intrinsic": rig.intrinsic.tolist()}}
        lidar_rel = f"samples/LIDAR_TOP/{token}__LIDAR_TOP__{ts}.pcd.bin"
        sensors["LIDAR_TOP"] = {"filename": lidar_rel, "timestamp": ts, "pose": pose,
                                "calib": {"translation": [float(x) for x in scene.lidar2ego[:3, 3]],
                                          "rotation": rotation_quat(scene.lidar2ego)}}
        save_labels(labels, root / OCC_DIR / (os.path.basename(lidar_rel) + ".npy"),
                    empty_label=SURROUNDOCC_LABELS.empty_label)
        frames.append(frame_record(token, ts, scene.token, sensors))
        progress(1)
    return frames


def _generate_scene(root: Path, spec: SplitSpec, index: int, progress=None) -> tuple[str, list[dict]]:
    """Generate and write scene ``index`` of a split: ``(scene token, its frame records)``."""
    frames = min(spec.frames_per_scene, spec.num_samples - index * spec.frames_per_scene)
    scene = generate_scene(scene_seed(spec.seed, spec.name), index, spec.pc_range, spec.voxel_size,
                           spec.native_size, frames)
    return scene.token, _write_scene(scene, root, spec, index, progress or (lambda n: None))


def generate_split(root: str | os.PathLike, spec: SplitSpec, progress=None, pool: Executor | None = None) -> Path:
    """Generate ``spec.num_samples`` key frames into ``root``; returns the info file written last.

    ``progress(n)`` is called after each written sample (e.g. ``tqdm.update``; per scene with a ``pool``).
    Scenes are independent (each has its own seed), so with a ``pool`` they are generated in parallel; the
    files and the info file are the same either way.
    """
    root = Path(root)
    progress = progress or (lambda n: None)
    scenes = range(math.ceil(spec.num_samples / spec.frames_per_scene))
    if pool is None:
        results = (_generate_scene(root, spec, s, progress) for s in scenes)
    else:
        results = pool.map(_generate_scene, *zip(*((root, spec, s) for s in scenes)))
    infos: dict[str, list[dict]] = {}
    metadata = []
    for token, frames in results:  # in scene order either way
        infos[token] = frames
        metadata += [(token, i) for i in range(len(frames))]
        if pool is not None:
            progress(len(frames))
    path = info_file(root, spec.name)
    save_pickle({"infos": infos, "metadata": metadata}, path)
    return path


def _specs(synth: SyntheticConfig, grid: GridConfig) -> list[SplitSpec]:
    common = dict(frames_per_scene=int(synth.frames_per_scene), seed=int(synth.seed),
                  pc_range=tuple(float(x) for x in grid.pc_range), voxel_size=float(grid.voxel_size),
                  native_size=(int(synth.native_size[0]), int(synth.native_size[1])))
    return [SplitSpec("train", int(synth.num_train), **common), SplitSpec("val", int(synth.num_val), **common)]


def cache_key(synth: SyntheticConfig, grid: GridConfig) -> str:
    """Hash of every generation parameter (and :data:`GENERATOR_VERSION`): the cache sub-directory name."""
    payload = json.dumps({"version": GENERATOR_VERSION, "splits": [asdict(s) for s in _specs(synth, grid)]},
                         sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def generate_dataset(root: str | os.PathLike, synth: SyntheticConfig, grid: GridConfig,
                     show_progress: bool = True) -> Path:
    """Generate the train and val splits into ``root`` and write ``manifest.json`` (last)."""
    from tqdm import tqdm

    root = Path(root)
    specs = _specs(synth, grid)
    t0 = time.perf_counter()
    # one forked process per usable core, as DataLoader workers are; where fork is unavailable (macOS and
    # Windows spawn, which would re-run an unguarded user script in every child) generation stays serial
    workers = min(usable_cpus(), sum(math.ceil(s.num_samples / s.frames_per_scene) for s in specs))
    if "fork" not in multiprocessing.get_all_start_methods():
        workers = 1
    with contextlib.ExitStack() as stack:
        pool = (stack.enter_context(ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")))
                if workers > 1 else None)
        bar = stack.enter_context(tqdm(total=sum(s.num_samples for s in specs), desc="synthetic scenes",
                                       unit="sample", disable=not show_progress))
        for spec in specs:
            generate_split(root, spec, bar.update, pool)
    manifest = {"generator_version": GENERATOR_VERSION, "key": cache_key(synth, grid),
                "splits": [asdict(s) for s in specs], "seconds": round(time.perf_counter() - t0, 2)}
    with atomic_path(root / "manifest.json") as tmp:
        tmp.write_text(json.dumps(manifest, indent=1))
    return root


def ensure_synthetic(cfg: DataConfig, show_progress: bool = True) -> Path:
    """Root of the cached synthetic dataset for ``cfg``, generating it on first use.

    The cache lives in ``<synthetic.cache_dir>/<cache_key>``. A split is generated into a temporary
    sibling directory and renamed into place only when complete, so an interrupted run is never reused
    (its temporary directory is left for inspection and ignored).
    """
    if cfg.root is not None:  # an explicit root: use (or fill) it directly
        root = Path(cfg.resolved_root())
        manifest = root / "manifest.json"
        if not manifest.is_file():
            generate_dataset(root, cfg.synthetic, cfg.grid, show_progress)
            return root
        made = json.loads(manifest.read_text())["splits"][0]
        want = (tuple(float(x) for x in cfg.grid.pc_range), float(cfg.grid.voxel_size))
        if (tuple(made["pc_range"]), float(made["voxel_size"])) != want:
            raise DataError(f"the synthetic dataset in {root} was generated for data.grid pc_range "
                            f"{made['pc_range']}, voxel_size {made['voxel_size']}, but data.grid is {want[0]}, "
                            f"{want[1]}; set data.grid to match or regenerate with `python -m vg3s data generate`")
        return root
    cache = Path(os.path.expanduser(cfg.synthetic.cache_dir))
    key = cache_key(cfg.synthetic, cfg.grid)
    final = cache / key
    if (final / "manifest.json").is_file():
        return final
    cache.mkdir(parents=True, exist_ok=True)
    tmp = cache / f".{key}.partial-{os.getpid()}-{time.time_ns()}"
    try:
        generate_dataset(tmp, cfg.synthetic, cfg.grid, show_progress)
        if final.exists():  # an incomplete leftover without manifest, or a concurrent writer finished first
            if (final / "manifest.json").is_file():
                shutil.rmtree(tmp, ignore_errors=True)
                return final
            shutil.rmtree(final)
        os.replace(tmp, final)
    except OSError as e:
        raise DataError(f"could not write the synthetic dataset cache {final}: {e}; set "
                        "data.synthetic.cache_dir to a writable directory") from e
    return final

