"""``python -m vg3s data generate|show|infos|convert-infos`` (also ``python -m vg3s.data.cli ...``).

* ``generate``: write a synthetic dataset with a progress bar, in the nuScenes + SurroundOcc layout (images, info
  files, SurroundOcc labels; the default), or with ``--format NAME`` in another format's layout (Occ3D-nuScenes,
  SSCBench-KITTI-360: their fixed grids).
* ``show``: render one sample's camera images and a bird's-eye label map into a PNG (``--format`` as generate).
* ``infos``: build the info files of a raw nuScenes root (needs ``pip install vg3s[nuscenes]``), GaussianFormer's
  layout or with ``--format occ3d`` BEVDet's.

The formats are those of :func:`vg3s.data.formats.dataset_formats` (one package each), so a new format needs no
change here.
* ``convert-infos``: turn an mmdet3d / SurroundOcc info file into the GaussianFormer layout vg3s reads.

Bad data ends in one ``error: ...`` line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vg3s.errors import DataError

from .configs import GridConfig, SyntheticConfig
from .files import atomic_path
from .formats import DEFAULT_FORMAT, ShowOptions, dataset_formats, get_format
from .formats.nuscenes.infos import convert_infos_file
from .labels import LabelSpec

__all__ = ["main", "render_sample_figure", "bev_labels", "camera_layout"]

#: surround-camera display layout: front row left-to-right, back row as seen from behind the car
_SURROUND = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))


def camera_layout(names: tuple[str, ...]) -> tuple[tuple[str, ...], ...]:
    """Rows of camera names to draw: the nuScenes rig as 2 x 3 as a driver sees it, any other rig as one row."""
    return _SURROUND if sorted(names) == sorted(n for row in _SURROUND for n in row) else (tuple(names),)


def _parser() -> argparse.ArgumentParser:
    formats = dataset_formats()
    layouts = "; ".join(f"{f.name}: {f.summary}" for f in formats.values())
    p = argparse.ArgumentParser(prog="vg3s data", description="vg3s data tools")
    sub = p.add_subparsers(dest="command", required=True)
    g = sub.add_parser("generate", help="generate a synthetic surround-view dataset")
    d = SyntheticConfig()
    g.add_argument("--out", required=True, help="output directory (the dataset root)")
    g.add_argument("--num-train", type=int, default=d.num_train)
    g.add_argument("--num-val", type=int, default=d.num_val)
    g.add_argument("--frames-per-scene", type=int, default=d.frames_per_scene)
    g.add_argument("--seed", type=int, default=d.seed)
    g.add_argument("--format", choices=tuple(formats), default=DEFAULT_FORMAT,
                   help=f"layout (default {DEFAULT_FORMAT}): {layouts}")
    g.add_argument("--pc-range", type=float, nargs=6, default=None, metavar="M",
                   help=f"label grid of --format nuscenes (default {GridConfig().pc_range})")
    g.add_argument("--voxel-size", type=float, default=None,
                   help="metres, --format nuscenes (default 1.0 = demo grid; 0.5 = paper grid)")
    sizes = ", ".join(f"{f.name}: {list(f.native_size)}" for f in formats.values() if f.native_size)
    g.add_argument("--native-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help=f"rendered image size (default {d.native_size}; {sizes})")
    s = sub.add_parser("show", help="render a sample's cameras and bird's-eye labels to a PNG")
    s.add_argument("--root", required=True, help="dataset root (e.g. the --out of generate)")
    s.add_argument("--format", choices=tuple(formats), default=DEFAULT_FORMAT,
                   help="the dataset's layout (as generate)")
    s.add_argument("--split", choices=("train", "val"), default="val")
    s.add_argument("--index", type=int, default=0)
    s.add_argument("--info", default=None, help="info file (default: the split's standard name)")
    s.add_argument("--occ-dir", default=ShowOptions.occ_dir)
    s.add_argument("--pc-range", type=float, nargs=6, default=None, metavar="M")
    s.add_argument("--voxel-size", type=float, default=None, help="default: read from the dataset manifest, else 0.5")
    s.add_argument("-o", "--output", required=True, help="PNG to write")
    n = sub.add_parser("infos", help="build info files from a raw nuScenes root (nuscenes-devkit)")
    n.add_argument("--root", required=True)
    n.add_argument("--version", default="v1.0-trainval")
    n.add_argument("--out", default=None, help="directory for the info files (default: the root)")
    n.add_argument("--format", choices=tuple(f.infos for f in formats.values() if f.infos),
                   default=formats[DEFAULT_FORMAT].infos,
                   help="gaussianformer (data=nuscenes, the default) or occ3d (BEVDet pickles of data=occ3d_nuscenes)")
    c = sub.add_parser("convert-infos", help="convert an mmdet3d / SurroundOcc info file to the GaussianFormer layout")
    c.add_argument("--input", required=True, help="SurroundOcc / BEVFormer info pickle ({'infos': [...], ...})")
    c.add_argument("--output", required=True, help="GaussianFormer-layout info pickle to write")
    return p


def bev_labels(occupancy: np.ndarray, empty_label: int) -> np.ndarray:
    """``[X, Y]`` label of the highest class voxel of each column (``empty_label`` where there is none; ignored
    voxels, 255, count as empty)."""
    occ = np.asarray(occupancy)
    filled = occ < empty_label
    top = occ.shape[2] - 1 - np.argmax(filled[:, :, ::-1], axis=2)
    lab = np.take_along_axis(occ, top[..., None], axis=2)[..., 0]
    return np.where(filled.any(axis=2), lab, empty_label)


def render_sample_figure(sample: dict, spec: LabelSpec, pc_range: tuple[float, ...], path: str | Path,
                         dpi: int = 100) -> None:
    """Write ``sample`` (a dataset item with labels ``spec``) as a PNG: its cameras + bird's-eye label map with a
    legend."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch


    if sample.get("occupancy") is None:
        raise DataError(f"sample {sample['meta']['token']} has no occupancy labels to draw")
    images = sample["images"][-1].numpy().transpose(0, 2, 3, 1)  # current frame [S, H, W, 3]
    names = tuple(spec.camera_names) if len(spec.camera_names) == len(images) else tuple(map(str, range(len(images))))
    layout = camera_layout(names)
    rows, cols = len(layout), len(layout[0])
    h, w = images.shape[1:3]
    width = 12.0
    cam_h = width / cols * h / w  # inches per camera row
    bev_h = 0.45 * width
    total = rows * cam_h + bev_h + 0.5
    fig = Figure(figsize=(width, total), dpi=dpi)
    FigureCanvasAgg(fig)
    for r, row in enumerate(layout):
        for c, name in enumerate(row):
            ax = fig.add_axes((c / cols, 1 - (r + 1) * cam_h / total, 1 / cols - 0.003, cam_h / total - 0.004))
            ax.imshow(images[names.index(name)], interpolation="nearest", aspect="auto")
            ax.text(4, 4, name, color="w", fontsize=8, va="top", ha="left",
                    bbox={"facecolor": "k", "alpha": 0.5, "pad": 1, "linewidth": 0})
            ax.axis("off")
    palette = spec.palette()
    bev_w = bev_h / width
    ax = fig.add_axes((0.06, 0.04, bev_w, (bev_h - 0.3) / total))
    bev = bev_labels(sample["occupancy"].numpy(), spec.empty_label)
    # the grid's x to the right, its y up (nuScenes' LiDAR: x right, y forward; ego / Velodyne frames: x forward)
    ax.imshow(palette[bev.T[::-1]], extent=(pc_range[0], pc_range[3], pc_range[1], pc_range[4]),
              interpolation="nearest")
    ax.plot([0], [0], marker="^", color="k", markersize=6)
    ax.set_title(f"bird's-eye labels (top voxel per column), sample {sample['meta']['token']}", fontsize=8)
    ax.set_xlabel("x (m)", fontsize=7)
    ax.set_ylabel("y (m)", fontsize=7)
    ax.tick_params(labelsize=6)
    lax = fig.add_axes((0.12 + bev_w, 0.04, 0.3, (bev_h - 0.3) / total))
    lax.axis("off")
    handles = [Patch(color=np.asarray(spec.colors[c]) / 255, label=f"{c} {spec.class_names[c]}")
               for c in range(spec.empty_label)]
    lax.legend(handles=handles, loc="center left", fontsize=8, frameon=False, ncol=2)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)


def _generate(args: argparse.Namespace) -> int:
    fmt = get_format(args.format)
    if fmt.grid is None and (args.pc_range is not None or args.voxel_size is not None):
        raise DataError(f"--format {args.format} has a fixed label grid; drop --pc-range / --voxel-size")
    native = args.native_size or fmt.native_size or SyntheticConfig().native_size
    synth = SyntheticConfig(num_train=args.num_train, num_val=args.num_val, frames_per_scene=args.frames_per_scene,
                            seed=args.seed, native_size=list(native))
    write = fmt.load("writer")
    if fmt.grid is None:
        root = write(args.out, synth)
    else:
        grid = GridConfig(pc_range=list(args.pc_range or fmt.grid.pc_range),
                          voxel_size=fmt.grid.voxel_size if args.voxel_size is None else args.voxel_size)
        root = write(args.out, synth, grid)
    print(fmt.written.format(root=root, name=fmt.name))
    return 0


def _show(args: argparse.Namespace) -> int:
    root = Path(args.root)
    if not root.is_dir():
        raise DataError(f"dataset root {root} does not exist; generate one with "
                        f"`python -m vg3s data generate --out {root}`")
    options = ShowOptions(info=args.info, occ_dir=args.occ_dir, voxel_size=args.voxel_size,
                          pc_range=None if args.pc_range is None else tuple(args.pc_range))
    ds = get_format(args.format).load("reader")(root, args.split, options)
    if not 0 <= args.index < len(ds):
        raise DataError(f"--index {args.index} is outside the {len(ds)} samples of the {args.split} split of {root}")
    render_sample_figure(ds[args.index], ds.labels, ds.grid.pc_range, args.output)
    print(f"wrote {args.output}")
    return 0


def _infos(args: argparse.Namespace) -> int:
    fmt = next(f for f in dataset_formats().values() if f.infos == args.format)
    for split, path in fmt.load("info_builder")(args.root, args.version, args.out, args.format).items():
        print(f"{split}: {path}")
    return 0


def _convert_infos(args: argparse.Namespace) -> int:
    scenes, frames = convert_infos_file(args.input, args.output)
    print(f"wrote {args.output}: {scenes} scenes, {frames} key frames (use it as data.train_info / data.val_info)")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the data CLI (``python -m vg3s data ...``); returns the exit status."""
    args = _parser().parse_args(argv)
    commands = {"generate": _generate, "show": _show, "infos": _infos, "convert-infos": _convert_infos}
    return commands[args.command](args)  # a VG3SError reaches vg3s.__main__, which prints its message
