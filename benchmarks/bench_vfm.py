"""Seconds per forward and peak memory of every frozen VFM, against the official inference recipe.

Inputs (1 sample, 6 cameras, 1 frame):

* ``paper`` -- the official sizes (``vggt-1b``, ``dggt``, ``dvgt-1``, ``vitl14_reg``, ``vitl16``) at
  the official "crop" size of a 900 x 1600 nuScenes image: 294 x 518 (patch 14) or 288 x 512 (patch 16);
  the GaussianFormer-2 baseline ``resnet101`` at its full-width input (its reference mode is plain
  float32: a ResNet has no cast-once path);
* ``demo`` -- the ``tiny`` variants at 112 x 224.

Modes, measured in the same run:

* ``vg3s`` -- the default build: frozen, ``compute_dtype=bfloat16``, matmul weights cast to bf16 once,
  SDPA attention, only the current frame's patch tokens kept per layer;
* ``reference`` -- the official inference recipe on the same module: float32 weights under
  ``torch.autocast(bfloat16)`` (what VGGT's README and DVGT do), so every weight is re-cast on every
  forward. ``--reference fp32`` measures plain float32 instead.

Every case runs in its own subprocess on ``--threads`` threads. After building, the process resets its
peak-RSS counter (``/proc/self/clear_refs``), runs one warm-up forward (oneDNN kernel set-up) and then
``--reps`` timed forwards; "peak" is the process's peak resident memory over those forwards (weights
included), "wall" the best wall time and "cpu" the matching process CPU time / threads. The machine is
shared, so the load average is printed with the results: wall times grow with it, CPU times much less.

Run ``python benchmarks/bench_vfm.py`` (paper inputs take ~10 minutes on 2 idle cores) or ``--only demo``;
``--ab-fused`` times the default build with and without its fused bias + activation linears
(``vg3s.vfm.layers.linear.fused_linears``), interleaved in one process; ``--ab-channels-last`` times the
trainable ResNet's forward + backward (the baseline's training pass: ``ResNetConfig`` defaults for
``resnet101`` on one full-width camera, the demo preset for ``tiny`` on 6 cameras) with NCHW and with
channels-last convolutions (``vfm.memory_format``), interleaved in one process.
The issue's target: VGGT at the paper input <= 16 s and <= 6 GB in bf16 on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings

import torch

from vg3s.system.host import host_line

FAMILIES = {  # name -> (builder path, official variant)
    "vggt": ("vg3s.vfm.vggt:build_vggt", "vggt-1b"),
    "dggt": ("vg3s.vfm.dggt:build_dggt", "dggt"),
    "dvgt": ("vg3s.vfm.dvgt:build_dvgt", "dvgt-1"),
    "dinov2": ("vg3s.vfm.dinov2:build_dinov2", "vitl14_reg"),
    "dinov3": ("vg3s.vfm.dinov3:build_dinov3", "vitl16"),
    # the trainable baseline, timed here as an inference forward (frozen build, no autograd graph)
    "resnet101": ("vg3s.vfm.resnet:build_resnet", "resnet101"),
}
NATIVE = (900, 1600)  # nuScenes camera images
DEMO_SIZE = (112, 224)
TARGET_S, TARGET_GB = 16.0, 6.0


def _peak_rss_gb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 2**20
    raise RuntimeError("no VmHWM in /proc/self/status")


def build_case(family: str, scale: str, mode: str, threads: int):
    """The VFM of one case (``mode`` ``vg3s``: the default frozen build) and its input images."""
    import importlib

    torch.set_num_threads(threads)
    target, official = FAMILIES[family]
    module, fn = target.split(":")
    build = getattr(importlib.import_module(module), fn)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        extra = {"frozen": True} if family == "resnet101" else {}
        vfm = build(variant=official if scale == "paper" else "tiny",
                    compute_dtype="bfloat16" if mode == "vg3s" else "float32", **extra)
    if mode == "reference" and family != "resnet101":  # the ResNet has no cast-once path: compare with fp32
        vfm.compute_dtype = "bfloat16"  # float32 weights under bf16 autocast, the official recipe
    h, w = vfm.preferred_image_size(NATIVE) if scale == "paper" else DEMO_SIZE
    return vfm, torch.rand(1, 1, 6, 3, h, w, generator=torch.Generator().manual_seed(0))


def run_case(family: str, scale: str, mode: str, reps: int, threads: int) -> dict:
    """Build one VFM, time it and return the figures (runs inside the child process)."""
    vfm, images = build_case(family, scale, mode, threads)
    with open("/proc/self/clear_refs", "w") as f:  # reset the peak-RSS counter: measure the forwards only
        f.write("5")
    vfm(images)  # warm-up
    walls, cpus = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        tokens = vfm(images)
        walls.append(time.perf_counter() - t0)
        cpus.append((time.process_time() - c0) / threads)
    best = min(range(reps), key=walls.__getitem__)
    return {"family": family, "variant": vfm.variant, "scale": scale, "mode": mode,
            "size": list(images.shape[-2:]), "layers": len(tokens.layers), "dim": tokens.layers[0].shape[-1],
            "wall_s": walls[best], "cpu_s": cpus[best], "peak_gb": _peak_rss_gb(), "load": os.getloadavg()[0]}


def ab_fused(family: str, scale: str, reps: int, threads: int) -> None:
    """Fused vs unfused linears of the default build, interleaved in one process (the host's speed drifts
    between processes by more than the difference)."""
    from vg3s.vfm.layers.linear import fused_linears

    vfm, images = build_case(family, scale, "vg3s", threads)
    vfm(images)  # warm-up
    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(reps):
        for fused in (True, False):
            with fused_linears(fused):
                t0 = time.perf_counter()
                vfm(images)
                times[fused].append(time.perf_counter() - t0)
    f, u = (sorted(times[k]) for k in (True, False))
    h, w = images.shape[-2:]
    print(f"{family} `{vfm.variant}` 1x6x{h}x{w}, {reps} interleaved pairs: fused "
          f"{', '.join(f'{t:.2f}' for t in times[True])} s; unfused {', '.join(f'{t:.2f}' for t in times[False])} s; "
          f"median ratio {u[len(u) // 2] / f[len(f) // 2]:.2f}x", flush=True)


def ab_channels_last(scale: str, reps: int, threads: int) -> None:
    """NCHW vs channels-last forward + backward of the trainable ResNet, interleaved in one process."""
    from vg3s.vfm.configs import ResNetConfig
    from vg3s.vfm.resnet import build_resnet

    torch.set_num_threads(threads)
    paper = scale == "paper"
    settings = {} if paper else ResNetConfig.presets["demo"]
    variant, cams = ("resnet101", 1) if paper else (settings["variant"], 6)
    h, w = (864, 1600) if paper else DEMO_SIZE
    images = torch.rand(1, 1, cams, 3, h, w, generator=torch.Generator().manual_seed(0))
    models = {}
    for fmt in ("contiguous", "channels_last"):
        torch.manual_seed(0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            models[fmt] = build_resnet(**({"variant": variant} | settings), memory_format=fmt)

    def step(model) -> None:
        sum(x.mean() for x in model(images).layers).backward()
        model.zero_grad(set_to_none=True)

    times: dict[str, list[float]] = {fmt: [] for fmt in models}
    for model in models.values():
        step(model)  # warm-up (oneDNN kernel set-up)
    for _ in range(reps):
        for fmt, model in models.items():
            t0 = time.perf_counter()
            step(model)
            times[fmt].append(time.perf_counter() - t0)
    c, cl = (sorted(times[k])[reps // 2] for k in models)
    print(f"resnet `{variant}` 1x{cams}x{h}x{w} forward + backward, {reps} interleaved pairs: NCHW "
          f"{', '.join(f'{t:.3f}' for t in times['contiguous'])} s; channels-last "
          f"{', '.join(f'{t:.3f}' for t in times['channels_last'])} s; median NCHW / channels-last {c / cl:.2f}x",
          flush=True)


def spawn(family: str, scale: str, mode: str, reps: int, threads: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    cmd = [sys.executable, __file__, "--case", family, scale, mode, "--reps", str(reps), "--threads", str(threads)]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode:
        raise RuntimeError(f"case {family} {scale} {mode} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=("demo", "paper"), help="run one input scale only")
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES))
    ap.add_argument("--reference", choices=("autocast", "fp32"), default="autocast")
    ap.add_argument("--reps", type=int, default=0,
                    help="timed forwards per case (default: demo 10, paper 1; RESULTS.md uses 3)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ab-fused", action="store_true",
                    help="fused vs unfused linears, interleaved in one process per family (--only picks the scale)")
    ap.add_argument("--ab-channels-last", action="store_true",
                    help="the trainable ResNet's forward + backward, NCHW vs channels-last (--only picks the scale)")
    ap.add_argument("--case", nargs=3, metavar=("FAMILY", "SCALE", "MODE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    print(host_line(), flush=True)
    if args.ab_fused:
        for fam in args.families:
            if fam != "resnet101":  # no transformer linears
                ab_fused(fam, args.only or "paper", max(args.reps, 4), args.threads)
        return
    if args.ab_channels_last:
        for scale in [args.only] if args.only else ["demo", "paper"]:
            ab_channels_last(scale, max(args.reps, 3), args.threads)
        return
    if args.case:
        print(json.dumps(run_case(*args.case, reps=max(args.reps, 1), threads=args.threads)))
        return
    ref_mode = "reference" if args.reference == "autocast" else "fp32"
    scales = [args.only] if args.only else ["demo", "paper"]
    print(f"torch {torch.__version__}, {args.threads} threads, reference = "
          f"{'fp32 weights + bf16 autocast' if ref_mode == 'reference' else 'plain fp32'}")
    print("| VFM | input | N x D_V | vg3s wall / cpu | vg3s peak | reference wall / cpu | reference peak "
          "| speed-up (wall / cpu) | load |")
    print("|---|---|---|---|---|---|---|---|---|")
    for scale in scales:
        reps = args.reps or (10 if scale == "demo" else 1)
        for fam in args.families:
            ours = spawn(fam, scale, "vg3s", reps, args.threads)
            ref = spawn(fam, scale, ref_mode, reps, args.threads)
            h, w = ours["size"]
            print(f"| {fam} `{ours['variant']}` | 1x6x{h}x{w} | {ours['layers']} x {ours['dim']} "
                  f"| {ours['wall_s']:.3f} s / {ours['cpu_s']:.3f} s | {ours['peak_gb']:.2f} GB "
                  f"| {ref['wall_s']:.3f} s / {ref['cpu_s']:.3f} s | {ref['peak_gb']:.2f} GB "
                  f"| {ref['wall_s'] / ours['wall_s']:.2f}x / {ref['cpu_s'] / ours['cpu_s']:.2f}x "
                  f"| {max(ours['load'], ref['load']):.1f} |", flush=True)
            if fam == "vggt" and scale == "paper":
                ok = ours["wall_s"] <= TARGET_S and ours["peak_gb"] <= TARGET_GB
                print(f"VGGT target (<= {TARGET_S:.0f} s, <= {TARGET_GB:.0f} GB): {'met' if ok else 'NOT met'}",
                      flush=True)


if __name__ == "__main__":
    main()
