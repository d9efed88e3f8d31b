"""``python -m vg3s pretrain`` (also ``python -m vg3s.vfm.pretrain.cli``): pretrain a small VFM on synthetic views.

Examples::

    python -m vg3s pretrain --vfm vggt --variant deep --steps 1500 --out runs/pt-vggt    # 3D-supervised (geometry)
    python -m vg3s pretrain --vfm dvgt --variant deep --out runs/pt-dvgt                 # ego geometry over 2 frames
    python -m vg3s pretrain --vfm dinov2 --variant deep --lr 4e-4 --out runs/pt-dinov2   # self-supervised, no labels
    python -m vg3s pretrain --vfm dinov2 --objective supervised-2d --out runs/pt-sup2d   # the label-supervised control
    python -m vg3s pretrain ... --resume      # continue after Ctrl-C / kill (same settings; others are refused)
    python -m vg3s pretrain ... --ship        # also copy the backbone into vg3s/weights/ + manifest
"""

from __future__ import annotations

import argparse
import shlex
import signal
import sys
from collections.abc import Sequence

import torch

from vg3s.vfm.pretrain.data import PRETRAIN_SEED, PoolSpec
from vg3s.vfm.pretrain.export import ship
from vg3s.vfm.pretrain.loop import DEFAULT_OBJECTIVE, FAMILIES, PretrainConfig, pretrain
from vg3s.vfm.pretrain.registry import objectives
from vg3s.weights import WEIGHTS_DIR

__all__ = ["parser", "main"]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m vg3s pretrain",
                                description="Pretrain a small VFM on synthetic multi-view data (demo weights).")
    p.add_argument("--vfm", dest="family", default="vggt", help="family: " + ", ".join(FAMILIES))
    p.add_argument("--variant", default="tiny", help="size variant (tiny, deep, small)")
    p.add_argument("--objective", default=None, choices=tuple(objectives()),
                   help="default: the family's own (" + ", ".join(f"{f} {o}" for f, o in DEFAULT_OBJECTIVE.items())
                   + "); supervised-2d is the label-supervised control")
    p.add_argument("--window", type=int, default=2,
                   help="ego-geometry (dvgt): consecutive key frames per sample, T >= 2 (at most --frames)")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--grad-weight", type=float, default=0.0,
                   help="geometry objective: weight of VGGT's gradient term (0 = off, see docs/pretraining.md)")
    p.add_argument("--seed", type=int, default=0, help="training seed (sample order, augmentation, head init)")
    p.add_argument("--precision", default="float32", choices=("float32", "bfloat16"))
    p.add_argument("--no-photometric", action="store_true", help="disable the photometric distortion")
    p.add_argument("--out", required=True, help="run directory (checkpoint.pt, run.json, exported backbone)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--ckpt-every", type=int, default=100)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--scenes", type=int, default=48, help="scenes in the pretraining pool (x --frames samples)")
    p.add_argument("--frames", type=int, default=4, help="key frames per scene")
    p.add_argument("--scene-seed", type=int, default=PRETRAIN_SEED,
                   help="base seed of the pool's scenes (must be disjoint from the occupancy splits)")
    p.add_argument("--image-size", type=int, nargs=2, default=(112, 224), metavar=("H", "W"))
    p.add_argument("--native-size", type=int, nargs=2, default=(144, 256), metavar=("H", "W"))
    p.add_argument("--voxel-size", type=float, default=1.0, help="world voxel size in metres (demo grid: 1.0)")
    p.add_argument("--cache-dir", default="~/.cache/vg3s/pretrain")
    p.add_argument("--ship", action="store_true", help="copy the backbone into vg3s/weights and update its manifest")
    p.add_argument("--weights-dir", default=None, help="ship into this directory instead of vg3s/weights")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (1 avoids OpenMP oversubscription when other jobs share the cores)")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(max(1, args.threads))
    # `kill PID` checkpoints like Ctrl-C, so a background run can be stopped and resumed in pieces
    signal.signal(signal.SIGTERM, signal.default_int_handler)

    try:
        pool = PoolSpec(num_scenes=args.scenes, frames_per_scene=args.frames, seed=args.scene_seed,
                        voxel_size=args.voxel_size, native_size=tuple(args.native_size),
                        image_size=tuple(args.image_size))
        cfg = PretrainConfig(family=args.family, variant=args.variant, objective=args.objective, steps=args.steps,
                             batch_size=args.batch_size, lr=args.lr, grad_weight=args.grad_weight, window=args.window,
                             precision=args.precision,
                             photometric=not args.no_photometric, seed=args.seed, out=args.out,
                             cache_dir=args.cache_dir, ckpt_every=args.ckpt_every, log_every=args.log_every,
                             pool=pool)
        result = pretrain(cfg, resume=args.resume, show_progress=not args.no_progress)
    except (ValueError, TypeError, FileNotFoundError, OSError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted; checkpoint saved in {args.out} -- continue with --resume", file=sys.stderr)
        return 130
    last = result.history[-1]
    print(f"pretrained {cfg.family}-{cfg.variant} ({cfg.objective}) for {result.steps} steps in "
          f"{result.wall_s:.0f} s; final loss {last['loss']:.4f}; backbone: {result.backbone}")
    if args.ship:
        final = {k: v for k, v in last.items() if k not in ("step", "lr", "wall_s")}
        where = args.weights_dir or WEIGHTS_DIR
        entry = ship(result.backbone, family=cfg.family, variant=cfg.variant, objective=cfg.objective,
                     command="python -m vg3s pretrain " + shlex.join(argv),
                     seeds={"train_seed": cfg.seed, "scene_seed": pool.seed,
                            "scene_indices": [0, pool.num_scenes - 1], "frames_per_scene": pool.frames_per_scene},
                     steps=result.steps, final_losses=final, wall_s=result.wall_s, labels_used=result.labels_used,
                     weights_dir=where)
        print(f"shipped as {where}/{entry['file']} (sha256 {entry['sha256'][:12]}...)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
