"""``task=predict``: occupancy files in the SurroundOcc format plus PNG pictures for a few samples.

Output, under the run directory (``<token>`` with ``/`` replaced by ``_``)::

    predictions/<token>.npy          # int64 [n, 4] = ix, iy, iz, label of every non-empty voxel, in the
                                     # dataset's own label ids (LabelSpec.file_ids; SSCBench: 0 empty, 1..18)
    pictures/<token>_cameras.png     # the input cameras
    pictures/<token>_bev.png         # bird's-eye semantic map, prediction vs ground truth
    pictures/<token>_voxels.png      # 3D voxel rendering of the prediction
    pictures/iou_per_class.png       # per-class IoU over the predicted samples
    predictions/<token>_gaussians.ply    # the last block's Gaussians, 3D Gaussian Splatting layout (predict.ply)
    predictions/<token>_voxels_pred.ply  # predicted / ground-truth voxels as culled, coloured quad meshes
    predictions/<token>_voxels_gt.ply
    predictions/<token>_scene.npz    # what the viewer shows (python -m vg3s view rebuilds it from this)
    viewer/<token>.html              # the interactive viewer (predict.viewer)

Prediction runs on rank 0 only (it is a small inference job; the other ranks wait).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from torch.utils.data import Subset

from vg3s.data.files import save_labels
from vg3s.engine.data import eval_loader
from vg3s.engine.distributed import DistInfo, barrier
from vg3s.engine.evaluate import autocast_for, metrics_summary
from vg3s.engine.visualize import save_bev_comparison, save_cameras, save_iou_bars, save_voxel_rendering
from vg3s.errors import DataError
from vg3s.occupancy.metrics import OccupancyMetrics
from vg3s.viz.ply import require_plyfile, write_gaussian_ply, write_voxel_ply
from vg3s.viz.scene import SCENE_SUFFIX, SampleGaussians, Scene, camera_thumbnails, driving_direction
from vg3s.viz.viewer import write_viewer

__all__ = ["predict"]

log = logging.getLogger("vg3s")


@torch.no_grad()
def predict(cfg: DictConfig, model: torch.nn.Module, ds, run_dir: Path, dist: DistInfo,
            device: torch.device) -> dict[str, Any]:
    """Predict the first ``predict.num_samples`` samples of ``ds`` (all when null); returns the metrics fields."""
    out: dict[str, Any] = {}
    if dist.is_main:
        if cfg.predict.ply:
            require_plyfile()  # before anything is written
        n = cfg.predict.num_samples
        subset = Subset(ds, range(min(len(ds), int(n)) if n is not None else len(ds)))
        loader = eval_loader(subset, batch_size=1, dist=DistInfo(), num_workers=0)
        pred_dir, pic_dir = run_dir / "predictions", run_dir / "pictures"
        pred_dir.mkdir(parents=True, exist_ok=True)
        pic_dir.mkdir(parents=True, exist_ok=True)
        grid, spec = model.grid, model.labels
        empty_file_id = spec.file_ids[spec.empty_label] if spec.file_ids is not None else spec.empty_label
        metrics = OccupancyMetrics(spec)
        model.eval()
        files, viewers = [], []
        for batch in loader:
            batch = batch.to(device)
            with autocast_for(device, str(cfg.train.precision)):
                output = model(batch.images, batch.lidar2img)
            pred = output.prediction()
            for b in range(batch.batch_size):
                token = str(batch.meta[b].get("token", f"sample{len(files)}")).replace("/", "_")
                labels = pred[b].cpu().numpy()
                save_labels(spec.to_file_ids(labels), pred_dir / f"{token}.npy", empty_label=empty_file_id)
                files.append(str(pred_dir / f"{token}.npy"))
                scored = batch.scored_occupancy()
                gt = None if scored is None else scored[b].cpu().numpy()
                if cfg.predict.pictures:
                    save_cameras(batch.images[b, -1].float().cpu().numpy(), pic_dir / f"{token}_cameras.png",
                                 spec.camera_names)
                    save_bev_comparison(labels, gt, spec, grid.pc_range, pic_dir / f"{token}_bev.png")
                    save_voxel_rendering(labels, spec, grid.pc_range, grid.voxel_size,
                                         pic_dir / f"{token}_voxels.png")
                if cfg.predict.ply or cfg.predict.viewer:
                    sample_metrics = {}
                    if gt is not None:
                        one = OccupancyMetrics(spec)
                        one.update(pred[b:b + 1].cpu(), scored[b:b + 1].cpu())
                        sample_metrics = metrics_summary(one)
                    scene = Scene(token, spec, grid, labels, gt, SampleGaussians.of(output, b),
                                  camera_thumbnails(batch.images[b, -1].float().cpu().numpy(), spec.camera_names),
                                  sample_metrics,
                                  driving_direction(batch.lidar2img[b, -1].float().cpu().numpy(), spec.camera_names))
                    viewers += _export(scene, cfg.predict, pred_dir, run_dir / "viewer")
            if batch.occupancy is not None:
                metrics.update(pred.cpu(), batch.scored_occupancy().cpu())
        out["predictions"] = files
        if viewers:
            out["viewers"] = viewers
        if cfg.predict.pictures and int(metrics.state()[0].sum()) > 0:  # some labelled voxels were seen
            summary = metrics_summary(metrics)
            out.update(summary)
            save_iou_bars(summary["per_class_iou"], spec, pic_dir / "iou_per_class.png",
                          title=f"per-class IoU over {len(files)} predicted samples "
                                f"(SC IoU {100 * summary['sc_iou']:.1f}, mIoU {100 * summary['ssc_miou']:.1f})")
        log.info("wrote %d predictions to %s and pictures to %s", len(files), pred_dir, pic_dir)
    barrier()
    return out



def _export(scene: Scene, opts: DictConfig, pred_dir: Path, viewer_dir: Path) -> list[str]:
    """The PLYs, the scene bundle and the viewer of one sample, as ``predict.*`` asks; returns the viewer's path
    (none when the sample is beyond the viewer's limits: ``python -m vg3s view`` says which and how to go on)."""
    t = scene.token
    if opts.ply:
        assert scene.gaussians is not None
        write_gaussian_ply(scene.gaussians, scene.spec, pred_dir / f"{t}_gaussians.ply", float(opts.min_opacity))
        write_voxel_ply(scene.prediction, scene.spec, scene.grid, pred_dir / f"{t}_voxels_pred.ply")
        if scene.ground_truth is not None:
            write_voxel_ply(scene.ground_truth, scene.spec, scene.grid, pred_dir / f"{t}_voxels_gt.ply")
    if not opts.viewer:
        return []
    scene.save(pred_dir / f"{t}{SCENE_SUFFIX}")
    try:
        return [str(write_viewer(scene, viewer_dir / f"{t}.html"))]
    except DataError as e:
        log.warning("no viewer for %s: %s", t, e)
        return []
