"""The dataset conformance check: :func:`check_dataset`."""

from __future__ import annotations

import dataclasses
import os
import tempfile
from typing import Any

import torch

from vg3s.data import (
    builder,  # called through the module, so a test can stand in for build_datasets
    collate_batch,
)
from vg3s.data.configs import DataConfig
from vg3s.data.labels import IGNORE_INDEX, LabelSpec
from vg3s.errors import DataError
from vg3s.interfaces import VoxelGrid

from .report import Checker, ConformanceError, describe, first_line, shape

__all__ = ["check_dataset"]


def check_dataset(cfg: Any, bad_root: bool = True) -> Any:
    """Verify a dataset plugin's config (a :class:`~vg3s.data.configs.DataConfig` on a small dataset, e.g. its
    ``conformance_config(tmp_dir)``); returns the collated :class:`~vg3s.interfaces.MultiViewBatch` of two samples.

    Checks: the label spec is a consistent :class:`~vg3s.data.labels.LabelSpec`; the builder returns ``(train,
    val)`` datasets that carry that spec, ``num_frames`` and ``set_epoch``; one item of each follows
    :mod:`vg3s.data.dataset` (``images [T, S, 3, H, W]`` float32 in [0, 1] with ``S`` the spec's cameras and
    ``(H, W) = data.image_size``, finite ``lidar2img [T, S, 4, 4]``, labels on the grid within the spec's ids,
    a bool ``mask`` of the grid's shape if any, a ``meta`` dict with a ``token``); ``label_grid`` (if defined)
    equals the item's labels with the mask applied; items collate into a ``MultiViewBatch``; with ``bad_root``,
    a root that does not exist raises :class:`~vg3s.errors.DataError` naming it (unless the dataset generates a
    missing root: ``generates_missing_root``, the synthetic data).
    """
    if not isinstance(cfg, DataConfig):
        raise ConformanceError("check_dataset", "is a DataConfig", f"a {type(cfg).__name__}",
                               "a vg3s.data.configs.DataConfig (e.g. MyDataConfig.conformance_config(tmp_path))",
                               f"a {type(cfg).__name__}")
    name = type(cfg).__name__
    c = Checker(name)
    cfg = c.step("config check", f"{name}.check('data')", "a valid config", lambda: cfg.check("data"))
    labels = c.step("label spec", f"{name}.label_spec()", "a vg3s.data.labels.LabelSpec", cfg.label_spec)
    c.expect(isinstance(labels, LabelSpec), "label spec", f"{name}.label_spec()", "a vg3s.data.labels.LabelSpec",
             f"a {type(labels).__name__}")
    c.expect(not labels.problems(), "label spec is consistent", f"{name}.label_spec()", "no problems",
             lambda: "; ".join(labels.problems()))
    c.expect(len(labels.camera_names) >= 1, "label spec names cameras", f"{name}.label_spec()",
             "at least one camera name", "no camera names")
    c.expect(cfg.image_size is not None, "conformance config sets image_size", f"{name} as given",
             "data.image_size set: give the conformance config a data.image_size (the size the items must have)",
             "image_size=None")
    grid = c.step("voxel grid", f"grid {cfg.grid}", "a valid vg3s.interfaces.VoxelGrid",
                  lambda: builder.voxel_grid(cfg))
    h, w = (int(v) for v in cfg.image_size)
    built = f"build_datasets({name}, image_size=({h}, {w}), seed=0)"
    splits = c.step("builds (train, val)", built, "a (train, val) pair of datasets",
                    lambda: builder.build_datasets(cfg, (h, w), seed=0))
    c.expect(isinstance(splits, (tuple, list)) and len(splits) == 2, "builds (train, val)", built,
             "a (train, val) pair of datasets", lambda: describe(splits))
    train, val = splits
    items = []
    for split, ds in (("train", train), ("val", val)):
        items.append(_check_split(c, cfg, labels, grid, split, ds, built))
    batch = c.step("items collate into a MultiViewBatch", "train item 0 and val item 0 to vg3s.data.collate_batch",
                   "a vg3s.interfaces.MultiViewBatch", lambda: collate_batch(items))
    if bad_root and not cfg.generates_missing_root:
        _check_missing_root(c, cfg, (h, w))
    return batch


def _check_split(c: Checker, cfg: DataConfig, labels: LabelSpec, grid: VoxelGrid, split: str, ds: Any,
                 built: str) -> dict[str, Any]:
    """The checks of one split and of its item 0 (returned)."""
    name = type(cfg).__name__
    h, w = (int(v) for v in cfg.image_size)
    where = f"the {split} split of {built}"
    size = c.step(f"{split} split has a length", f"len() of {where}", "an int >= 1", lambda ds=ds: len(ds))
    c.expect(size >= 1, f"{split} split is not empty", f"len() of {where}", "at least 1 item", f"{size} items")
    c.expect(getattr(ds, "labels", None) == labels, f"{split} split carries the label spec", where,
             f"dataset.labels must be the config's label spec, {name}.label_spec() ({labels.name})",
             lambda ds=ds: f"dataset.labels = {getattr(getattr(ds, 'labels', None), 'name', None)!r}")
    c.expect(getattr(ds, "num_frames", None) == cfg.num_frames, f"{split} split carries num_frames", where,
             f"dataset.num_frames == data.num_frames ({cfg.num_frames})",
             lambda ds=ds: f"dataset.num_frames = {getattr(ds, 'num_frames', None)!r}")
    c.expect(callable(getattr(ds, "set_epoch", None)), f"{split} split has set_epoch", where,
             "a method set_epoch(epoch)", "no set_epoch")
    item = c.step(f"{split} item 0", f"{where}[0]", "a dict with images, lidar2img, occupancy, meta",
                  lambda ds=ds: ds[0])
    c.expect(isinstance(item, dict) and all(k in item for k in ("images", "lidar2img", "occupancy")),
             f"{split} item 0 is a dict", f"{where}[0]", "a dict with images, lidar2img, occupancy, meta",
             lambda item=item: f"keys {sorted(item)}" if isinstance(item, dict) else describe(item))
    fed = f"{where}[0]"
    t, s = cfg.num_frames, len(labels.camera_names)
    img = item["images"]
    c.expect(isinstance(img, torch.Tensor) and tuple(img.shape) == (t, s, 3, h, w) and img.dtype == torch.float32,
             "images shape and dtype", fed, f"images [{t}, {s}, 3, {h}, {w}] float32 (T, S, 3, H, W)",
             lambda img=img: f"images {shape(img)}")
    c.expect(float(img.min()) >= 0.0 and float(img.max()) <= 1.0, "images in [0, 1]", fed, "values in [0, 1]",
             lambda img=img: f"values in [{float(img.min()):.3g}, {float(img.max()):.3g}]")
    l2i = item["lidar2img"]
    c.expect(isinstance(l2i, torch.Tensor) and tuple(l2i.shape) == (t, s, 4, 4) and bool(torch.isfinite(l2i).all()),
             "lidar2img shape, finite", fed, f"finite lidar2img [{t}, {s}, 4, 4]",
             lambda l2i=l2i: f"lidar2img {shape(l2i)}" + ("" if not isinstance(l2i, torch.Tensor) or
                                                           bool(torch.isfinite(l2i).all()) else " with NaN/inf"))
    occ = torch.as_tensor(item["occupancy"]).long()
    c.expect(tuple(occ.shape) == grid.shape, "occupancy on the grid", fed, f"occupancy {list(grid.shape)}",
             f"occupancy {list(occ.shape)}")
    valid = (occ >= 0) & ((occ < labels.num_labels) | (occ == labels.ignore_label) | (occ == IGNORE_INDEX))
    c.expect(bool(valid.all()), "occupancy ids in the label spec", fed,
             f"ids 0..{labels.num_labels - 1}, {labels.ignore_label} or {IGNORE_INDEX}",
             lambda occ=occ, valid=valid: f"ids {occ[~valid].unique()[:5].tolist()}")
    mask = item.get("mask")
    if mask is not None:
        c.expect(isinstance(mask, torch.Tensor) and tuple(mask.shape) == grid.shape and mask.dtype == torch.bool,
                 "mask on the grid", fed, f"a bool mask {list(grid.shape)}",
                 lambda mask=mask: f"mask {shape(mask)}")
    meta = item.get("meta")
    c.expect(isinstance(meta, dict) and "token" in meta, "meta has a token", fed, "meta: a dict with a 'token'",
             lambda meta=meta: f"meta keys {sorted(meta)}" if isinstance(meta, dict) else f"meta {describe(meta)}")
    if callable(getattr(ds, "label_grid", None)):
        scored = occ if mask is None else occ.masked_fill(~mask, IGNORE_INDEX)
        lg = c.step(f"{split} label_grid(0)", f"{where}.label_grid(0)", "item 0's labels (mask applied)",
                    lambda ds=ds: ds.label_grid(0))
        c.expect(torch.equal(torch.as_tensor(lg).long(), scored), "label_grid equals the item's labels",
                 f"{where}.label_grid(0)", "item 0's occupancy with the mask applied",
                 lambda lg=lg, scored=scored: f"{int((torch.as_tensor(lg).long() != scored).sum())} voxels differ"
                 if torch.as_tensor(lg).shape == scored.shape else f"shape {list(torch.as_tensor(lg).shape)}")
    return item


def _check_missing_root(c: Checker, cfg: DataConfig, image_size: tuple[int, int]) -> None:
    """A root that does not exist must be a :class:`~vg3s.errors.DataError` naming it."""
    name = type(cfg).__name__
    with tempfile.TemporaryDirectory() as tmp:
        where = os.path.join(tmp, "missing-root")
        fed = f"build_datasets({name} with root={where!r}) (a root that does not exist)"
        expected = "a vg3s.errors.DataError naming the root"
        try:
            builder.build_datasets(dataclasses.replace(cfg, root=where), image_size)
        except DataError as e:
            c.expect(where in str(e), "a missing root is a DataError naming it", fed, expected,
                     f"DataError without the root: {e}")
        except Exception as e:  # noqa: BLE001 - the wrong exception is this check's failure
            raise ConformanceError(name, "a missing root is a DataError naming it", fed, expected,
                                   f"it raised {first_line(e)}") from e
        else:
            c.fail("a missing root is a DataError naming it", fed, expected, "no error")
