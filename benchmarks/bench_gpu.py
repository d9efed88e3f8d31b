"""The prepared GPU check: the ``gpu`` tests, then the custom ops, the frozen VGGT-1B forward, one training
step and one inference step at paper scale on one GPU, timed with CUDA events (figures for RESULTS.md).

Run ``python benchmarks/bench_gpu.py`` (or ``make bench-gpu``) on a machine with one CUDA GPU, ``torch``
with CUDA and ``triton``; it builds everything itself (random VGGT-1B weights, one synthetic paper-scale
sample) and is meant to finish in a few minutes on an H100. It prints one table and writes a JSON file
(``--out``, default ``bench_gpu.json``):

1. ``pytest -m gpu tests``: the Triton kernel tests, the dispatch test and a tiny training run in float32 and in
   bf16 autocast (``tests/engine/test_cuda.py``) on the GPU; each skipped test is printed with its reason;
2. calibration in the same run: bf16 GEMM throughput (8192^3), fp32 CUDA-core throughput (a 4096^3 matmul
   without TF32) and copy bandwidth (1 GiB), the rates behind the "expected" column;
3. each custom op at paper scale, forward + backward, through ``kernels.backend=native`` (the Triton
   kernels) and ``kernels.backend=torch`` (the PyTorch reference), with their ratio and each one's peak
   memory above its inputs (``torch.cuda.max_memory_allocated``): splatting of 25,600 Gaussians of
   ~0.9 m into 200 x 200 x 16 voxels; one decoder block's deformable sampling (25,600 x 13 key points,
   6 cameras, 4 levels of HGFA-on-VGGT size, D = 128); one block's sparse convolution (3 x SubMConv3d
   k = 5, D = 128); exact FPS 37,296 -> 19,200 points; the FFN dropout on ``[1, 25600, 512]``;
4. the frozen VGGT-1B forward on 6 x 294 x 518 in bf16; one full training step (``Trainer.train_step``:
   VGGT-1B + HGFA + decoder + splatting + loss + backward + clipping + AdamW, ``train.precision=bfloat16``,
   the ``bench_train.py --paper`` setup) with its peak memory and its host synchronisations (counted under
   ``torch.cuda.set_sync_debug_mode("warn")``, with the lines they come from); one inference step (VFM to
   voxels);
5. the GaussianFormer-2 baseline's trainable ResNet-101, forward + backward on 6 x 864 x 1600 under bf16
   autocast, with channels-last convolutions (``vfm.memory_format=channels_last``, the CUDA default) in the
   "native" column and NCHW in the "torch" one.

"Expected" is a lower bound from operation counts and the calibrated rates of the same run:
``max(FLOP / rate, bytes / bandwidth)``, with the FLOP of the VFM and of the steps counted by
``torch.utils.flop_counter.FlopCounterMode`` (matmuls, convolutions, attention; the custom ops are not in
that count, their own rows have it) and per-op counts written out below for the custom ops (bytes: each
tensor read / written once per pass, so a kernel that reads taps from L2 can beat it). Targets (issue 16,
one H100) are printed beside the measurements.

``--dry-run`` runs all of it on the CPU at tiny sizes: the custom ops on their Triton path under Triton's
interpreter (``TRITON_INTERPRET=1``, so the custom-op marshalling, fakes and autograd of the CUDA path
run), the steps on the default CPU path, ``pytest --collect-only`` for the test phase, ``time.perf_counter``
instead of CUDA events. It checks the script, not the GPU (tests/ops/test_bench_gpu.py runs it).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MIB = 2**20


@dataclass
class Sizes:
    """Problem sizes: ``PAPER`` on a GPU, ``TINY`` for ``--dry-run``."""

    gaussians: int
    scale: float  # splatting: Gaussian scales ~ scale * U(0.9, 1.1) metres
    grid: tuple[float, ...]  # splatting grid pc_range (voxels of 0.5 m)
    anchors: int  # deformable sampling: Gaussians, 13 key points each, 6 cameras
    cams: int
    dim: int
    groups: int
    levels: list[tuple[int, int]]
    spconv_grid: tuple[float, ...]  # pc_range on the 1 m sparse-conv grid
    spconv_kernel: int
    spconv_layers: int
    fps_points: int
    fps_picks: int
    dropout_shape: tuple[int, ...]
    calib: tuple[int, int, int]  # bf16 GEMM size, fp32 GEMM size, copy MiB
    resnet: tuple[str, int, int, int]  # the baseline's ResNet: variant, cameras, H, W
    repeats: int
    pipeline: list[str] = field(default_factory=list)


PAPER_LEVELS = [(84, 148), (42, 74), (21, 37), (11, 19)]  # HGFA taus 4/2/1/0.5 on VGGT's 21 x 37 patch grid
PAPER = Sizes(25_600, 0.9, (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), 25_600, 6, 128, 4, PAPER_LEVELS,
              (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), 5, 3, 37_296, 19_200, (1, 25_600, 512), (8192, 4096, 1024),
              ("resnet101", 6, 864, 1600), 5)
TINY = Sizes(12, 0.3, (-2.0, -2.0, -1.0, 2.0, 2.0, 1.0), 4, 2, 8, 2, [(4, 6), (2, 3)],
             (-4.0, -4.0, -2.0, 4.0, 4.0, 2.0), 3, 1, 200, 8, (1, 16, 32), (128, 128, 4), ("tiny", 2, 32, 64), 1)
TINY.pipeline = [  # the engine tests' tiny configuration (tests/engine/conftest.py)
    "+vfm=vggt", "+adapter=hgfa", "data.synthetic.num_train=1", "data.synthetic.num_val=1",
    "data.synthetic.frames_per_scene=1", "data.synthetic.native_size=[56,112]", "data.image_size=[28,56]",
    "data.grid.pc_range=[-20,-20,-4,20,20,4]", "data.grid.voxel_size=2.0", "data.num_workers=0",
    "decoder.num_gaussians=48", "decoder.num_random=16", "decoder.num_blocks=1", "decoder.dim=32", "decoder.ffn_dim=64",
    "decoder.depth_bins=16", "adapter.groups=2", "adapter.hidden_dims_schedule=[16,16,16,16]",
    "train.precision=bfloat16"]

#: issue 16's targets on one H100: (ms, MiB or None)
TARGETS = {"splatting": (15, 1024), "deformable sampling (one block)": (10, None),
           "sparse conv (one block)": (10, None), "FPS": (20, None), "VGGT-1B forward (bf16)": (60, None),
           "training step": (350, 24 * 1024), "inference step": (120, None)}


class Clock:
    """Times a callable on the device: CUDA events on a GPU, ``perf_counter`` on the CPU (``--dry-run``, where
    the warm-up call is skipped: the interpreter compiles nothing, and the dry run checks the script, not time)."""

    def __init__(self, device, repeats: int) -> None:
        import torch

        self.torch, self.device, self.repeats = torch, device, repeats
        self.cuda = device.type == "cuda"

    def sync(self) -> None:
        if self.cuda:
            self.torch.cuda.synchronize(self.device)

    def run(self, fn: Callable[[], object]) -> tuple[float, float | None]:
        """Median milliseconds of ``repeats`` calls after a warm-up, and the peak MiB above what was allocated
        before (CUDA only; ``None`` on the CPU)."""
        torch = self.torch
        base = 0
        if self.cuda:
            fn()  # warm-up: Triton compiles, the allocator caches
            self.sync()
            torch.cuda.empty_cache()
            base = torch.cuda.memory_allocated(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
        times = []
        for _ in range(self.repeats):
            if self.cuda:
                start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                start.record()
                fn()
                end.record()
                end.synchronize()
                times.append(start.elapsed_time(end))
            else:
                t = time.perf_counter()
                fn()
                times.append(1e3 * (time.perf_counter() - t))
        peak = (torch.cuda.max_memory_allocated(self.device) - base) / MIB if self.cuda else None
        return statistics.median(times), peak


@dataclass
class Row:
    name: str
    ms: float
    peak_mib: float | None = None
    torch_ms: float | None = None
    torch_peak_mib: float | None = None
    flops: float = 0.0
    bytes: float = 0.0
    expected_ms: float | None = None
    note: str = ""
    syncs: int | None = None  # host synchronisations in one call (CUDA only)
    sync_sites: list[str] = field(default_factory=list)


@dataclass
class Rates:
    """Measured throughput of this device: bf16 GEMM, fp32 FMA (no TF32) and copy bandwidth, per second."""

    bf16_flops: float
    fp32_flops: float
    bytes: float
    sms: int = 1

    def expected_ms(self, flops: float, nbytes: float, fp32: bool, serial: bool = False) -> float:
        """``max(FLOP / rate, bytes / bandwidth)`` in ms; ``serial``: one program per sample (one SM)."""
        rate = (self.fp32_flops if fp32 else self.bf16_flops) / (self.sms if serial else 1)
        return 1e3 * max(flops / rate, nbytes / self.bytes)


def calibrate(clock: Clock, sizes: Sizes) -> Rates:
    torch = clock.torch
    dev = clock.device
    g, f, mib = sizes.calib
    a = torch.randn(g, g, device=dev, dtype=torch.bfloat16)
    t_bf16, _ = clock.run(lambda: a @ a)
    tf32 = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False  # fp32 on the CUDA cores, as the Triton kernels compute
    try:
        b = torch.randn(f, f, device=dev)
        t_fp32, _ = clock.run(lambda: b @ b)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = tf32
    src = torch.empty(mib * MIB // 4, device=dev)
    dst = torch.empty_like(src)
    t_copy, _ = clock.run(lambda: dst.copy_(src))
    sms = torch.cuda.get_device_properties(dev).multi_processor_count if clock.cuda else 1
    return Rates(2 * g**3 / (t_bf16 / 1e3), 2 * f**3 / (t_fp32 / 1e3), 2 * mib * MIB / (t_copy / 1e3), sms)


def run_tests(dry_run: bool) -> dict:
    """``pytest -m gpu tests`` (a dry run only collects one file's); returns its exit status and summary line."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "gpu", "-p", "no:cacheprovider", "tests"]
    if dry_run:
        cmd[-1:] = ["--collect-only", "tests/ops/test_dispatch.py"]
    t = time.perf_counter()
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    lines = [ln for ln in res.stdout.strip().splitlines() if ln.strip()]
    summary = lines[-1] if lines else res.stderr.strip()[-500:]
    print(f"tests: {' '.join(cmd[1:])}: {summary} ({time.perf_counter() - t:.0f} s)", flush=True)
    skipped = [ln for ln in lines if ln.startswith("SKIPPED")]  # pytest -ra: each skip with its reason
    for ln in skipped:
        print(f"  {ln}", flush=True)
    if res.returncode != 0:
        print(res.stdout[-6000:], res.stderr[-3000:], sep="\n")
    return {"command": " ".join(cmd[1:]), "returncode": res.returncode, "summary": summary, "skipped": skipped}


# --------------------------------------------------------------------------- the custom ops
def op_rows(clock: Clock, sizes: Sizes, rates: Rates, native) -> list[Row]:
    """Every custom op forward + backward, native (``native()`` context) vs ``kernels.backend=torch``."""
    import torch

    from vg3s.interfaces import GaussianSet, VoxelGrid
    from vg3s.occupancy.deformable import Pairs, aggregate
    from vg3s.occupancy.sparse_conv import SparseConvEncoder, build_rulebook, voxelize
    from vg3s.occupancy.splatting import _gaussian_terms, splat_occupancy
    from vg3s.ops import farthest_point_sampling, kernel_backend
    from vg3s.ops.dropout import dropout

    dev = clock.device
    gen = torch.Generator().manual_seed(0)
    rows = []

    def both(name: str, fn: Callable[[], object], flops: float, nbytes: float, fp32: bool = True,
             serial: bool = False, note: str = "") -> None:
        with native():
            ms, peak = clock.run(fn)
        with kernel_backend("torch"):
            t_ms, t_peak = clock.run(fn)
        rows.append(Row(name, ms, peak, t_ms, t_peak, flops, nbytes, rates.expected_ms(flops, nbytes, fp32, serial),
                        note))
        print(f"  {name}: native {ms:.2f} ms, torch {t_ms:.2f} ms", flush=True)

    # splatting: 200 x 200 x 16 voxels of 0.5 m at paper scale
    grid = VoxelGrid(sizes.grid, 0.5)
    lo, hi = torch.tensor(grid.pc_range[:3]), torch.tensor(grid.pc_range[3:])
    j = sizes.gaussians
    leaves = [lo + torch.rand(1, j, 3, generator=gen) * (hi - lo),
              sizes.scale * (0.9 + 0.2 * torch.rand(1, j, 3, generator=gen)),
              torch.nn.functional.normalize(torch.randn(1, j, 4, generator=gen), dim=-1), torch.full((1, j), 0.5),
              torch.randn(1, j, 17, generator=gen)]
    leaves = [t.to(dev).requires_grad_() for t in leaves]
    bounds = _gaussian_terms(GaussianSet(*leaves), grid)[0].bounds.long()
    pairs = float((bounds[:, 1::2] - bounds[:, 0::2]).clamp(min=0).prod(-1).sum())
    vox = grid.shape[0] * grid.shape[1] * grid.shape[2]

    def splat() -> None:
        out = splat_occupancy(GaussianSet(*leaves), grid)
        torch.autograd.grad(out, leaves, torch.ones_like(out))

    # ~75 FLOP per Gaussian-voxel pair forward, ~130 backward; state / adjoint / output traffic per voxel
    both("splatting", splat, 205 * pairs, 4 * vox * 5 * 19, note=f"{pairs:.2g} pairs")

    # deformable sampling of one block: the valid (key point, camera) pairs, ~1.2 of 6 cameras per point
    a, s, d = sizes.anchors, sizes.cams, sizes.dim
    levels = [torch.randn(1, s, d, h, w, generator=gen).to(dev).requires_grad_() for h, w in sizes.levels]
    uv = torch.rand(1, s, a, 13, 2, generator=gen).to(dev).requires_grad_()
    valid = (torch.rand(1, s, a, 13, generator=gen) < 0.2).to(dev)
    pr = Pairs.from_projection(uv, valid)
    n = pr.uv.shape[0]
    w = torch.rand(n, len(levels), sizes.groups, generator=gen).to(dev).requires_grad_()

    def sample() -> None:
        out = aggregate(levels, Pairs.from_projection(uv, valid), w, a)
        torch.autograd.grad(out, [*levels, uv, w], torch.ones_like(out))

    taps = n * len(levels) * 4 * d  # 4 bilinear taps of D channels per pair and level
    maps = sum(x.numel() for x in levels)
    both("deformable sampling (one block)", sample, 7 * taps, 4 * (3 * maps + n * (2 + 3 * len(levels) * sizes.groups)),
         note=f"{n} pairs")

    # sparse conv of one block: voxelization, rulebook, 3 x [SubMConv3d, LN, ReLU] + Linear
    enc = SparseConvEncoder(d, sizes.spconv_grid, 1.0, sizes.spconv_kernel, sizes.spconv_layers).to(dev)
    lo, hi = torch.tensor(sizes.spconv_grid[:3]), torch.tensor(sizes.spconv_grid[3:])
    means = (lo + torch.rand(1, j, 3, generator=gen) * (hi - lo)).to(dev)
    feat = torch.randn(1, j, d, generator=gen).to(dev).requires_grad_()
    sites = voxelize(means, enc.lower, enc.voxel_size, enc.shape)
    m = float(build_rulebook(sites, sizes.spconv_kernel).out_rows.numel())
    params = list(enc.parameters())

    def spconv() -> None:
        out = enc(feat, means)
        torch.autograd.grad(out, [feat, *params], torch.ones_like(out))

    # forward, input gradient and weight gradient: three gather-GEMM-scatter passes of 2 M C^2 per layer
    both("sparse conv (one block)", spconv, 3 * sizes.spconv_layers * 2 * m * d * d,
         3 * sizes.spconv_layers * m * d * 8, note=f"{sites.num_sites} sites, {m:.3g} pairs")

    # exact FPS: one sample, one program walks every pick
    pts = (torch.randn(1, sizes.fps_points, 3, generator=gen) * 20).to(dev)
    counts = torch.tensor([sizes.fps_points], device=dev)
    both("FPS", lambda: farthest_point_sampling(pts, counts, sizes.fps_picks),
         8.0 * sizes.fps_points * sizes.fps_picks, 0.0, serial=True,
         note=f"{sizes.fps_points} -> {sizes.fps_picks}, one SM")

    # the FFN dropout, float32 and bfloat16
    for dtype in (torch.float32, torch.bfloat16):
        x = torch.randn(*sizes.dropout_shape, generator=gen).to(dev, dtype).requires_grad_()
        grad = torch.ones_like(x)
        both(f"dropout {str(dtype).removeprefix('torch.')}",
             lambda x=x, grad=grad: torch.autograd.grad(dropout(x, 0.1), x, grad),
             0.0, 4.0 * x.numel() * x.element_size())
    return rows


# --------------------------------------------------------------------------- the VFM and the full steps
def flop_count(fn: Callable[[], object]) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


def count_syncs(fn: Callable[[], object], cuda: bool) -> tuple[int | None, list[str]]:
    """The host synchronisations of one call of ``fn`` and the ``file:line`` they come from, most frequent first
    (``torch.cuda.set_sync_debug_mode("warn")``: one warning per synchronising CUDA call); ``None`` on the CPU."""
    if not cuda:
        return None, []
    import warnings
    from collections import Counter

    import torch

    torch.cuda.synchronize()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    hits = [w for w in caught if "synchroniz" in str(w.message)]
    sites = Counter(f"{Path(w.filename).name}:{w.lineno}" for w in hits)
    return len(hits), [f"{site} x{n}" for site, n in sites.most_common(10)]


def resnet_row(clock: Clock, sizes: Sizes, rates: Rates) -> Row:
    """The baseline's trainable ResNet, forward + backward under bf16 autocast: channels-last vs NCHW."""
    import warnings

    import torch

    from vg3s.vfm.resnet import build_resnet

    variant, cams, h, w = sizes.resnet
    images = torch.rand(1, 1, cams, 3, h, w, device=clock.device)
    timings = {}
    for fmt in ("channels_last", "contiguous"):
        torch.manual_seed(0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = build_resnet(variant, memory_format=fmt).to(clock.device)

        def step(model=model) -> None:
            with torch.autocast(clock.device.type, torch.bfloat16):
                loss = sum(x.mean() for x in model(images).layers)
            loss.backward()
            model.zero_grad(set_to_none=True)

        flops = flop_count(step)
        timings[fmt] = clock.run(step)
        del model
    (ms, peak), (nchw_ms, nchw_peak) = timings["channels_last"], timings["contiguous"]
    row = Row("ResNet forward + backward", ms, peak, nchw_ms, nchw_peak, flops=flops,
              expected_ms=rates.expected_ms(flops, 0.0, fp32=False),
              note=f"{variant}, 1x{cams}x{h}x{w}, bf16; native: channels-last, torch: NCHW")
    print(f"  {row.name}: channels-last {ms:.1f} ms, NCHW {nchw_ms:.1f} ms", flush=True)
    return row


def model_rows(clock: Clock, sizes: Sizes, rates: Rates, workdir: Path, native) -> list[Row]:
    """The frozen VFM forward, one training step and one inference step of the whole pipeline."""
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_train import _trainer, paper_overrides

    from vg3s.data import collate_batch
    from vg3s.engine.evaluate import autocast_for
    from vg3s.ops.checks import finite_checks

    overrides = sizes.pipeline or paper_overrides("bfloat16")
    overrides = [*overrides, f"data.synthetic.cache_dir={workdir / 'synthetic'}", "device=" + str(clock.device)]
    t0 = time.perf_counter()
    with native():
        cfg, pipe, trainer = _trainer(overrides, workdir / "run", str(clock.device))
    model = pipe.model
    batch = collate_batch([pipe.train_ds[0]]).to(clock.device)
    print(f"  pipeline set-up {time.perf_counter() - t0:.0f} s: VFM {model.vfm.variant} "
          f"({sum(p.numel() for p in model.vfm.parameters()) / 1e6:.0f} M, {model.vfm.compute_dtype}), images "
          f"{tuple(batch.images.shape[-2:])}, J = {cfg.decoder.num_gaussians}, grid {model.grid.shape}", flush=True)
    rows = []

    def vfm() -> None:
        with torch.no_grad():
            model.vfm(batch.images)

    # timed as the steps between two finiteness checks (kernels.check_finite_every): without their host syncs
    trainer.state.step = 1

    def step() -> None:
        trainer.train_step(batch)

    def infer() -> None:
        model.eval()
        with torch.no_grad(), autocast_for(clock.device, "bfloat16"), finite_checks(False):
            model(batch.images, batch.lidar2img)
        model.train()

    vfm_fp32 = model.vfm.compute_dtype != "bfloat16"
    step_fp32 = cfg.train.precision != "bfloat16"
    cases = (("VGGT-1B forward (bf16)", vfm, vfm_fp32, f"{model.vfm.variant}, {model.vfm.compute_dtype}"),
             ("training step", step, step_fp32, f"train.precision={cfg.train.precision}"),
             ("inference step", infer, step_fp32, "VFM to voxels"))
    with native():
        for name, fn, fp32, note in cases:
            flops = flop_count(fn)  # one untimed run under the counter (the step also updates the weights)
            ms, peak = clock.run(fn)
            if name == "training step" and clock.cuda:  # the step's absolute peak, its inputs and weights included
                peak = torch.cuda.max_memory_allocated(clock.device) / MIB
            row = Row(name, ms, peak, flops=flops, expected_ms=rates.expected_ms(flops, 0.0, fp32), note=note)
            if name == "training step":  # between two finiteness checks the step should not wait for the GPU
                row.syncs, row.sync_sites = count_syncs(fn, clock.cuda)
                if row.syncs is not None:
                    row.note += f", {row.syncs} host syncs"
                    print(f"  training step host synchronisations: {row.syncs} ({', '.join(row.sync_sites)})")
            rows.append(row)
            print(f"  {name}: {ms:.1f} ms ({flops / 1e12:.3g} TFLOP in matmuls / convolutions / attention)",
                  flush=True)
    rows.append(resnet_row(clock, sizes, rates))
    return rows


def _fmt(v: float | None, unit: str = "", digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}{unit}"


def table(rows: list[Row], gpu: bool) -> str:
    head = ("| what | native ms | torch ms | torch / native | peak MiB (native / torch) | expected ms | target |\n"
            "|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        target = TARGETS.get(r.name)
        ok = ""
        if target and gpu:
            ok = " met" if r.ms <= target[0] and (target[1] is None or (r.peak_mib or 0) <= target[1]) else " MISSED"
        tgt = "-" if not target else f"<= {target[0]} ms" + (f", <= {target[1]} MiB" if target[1] else "") + ok
        ratio = f"{r.torch_ms / r.ms:.1f}x" if r.torch_ms else "-"
        peaks = f"{_fmt(r.peak_mib, digits=0)} / {_fmt(r.torch_peak_mib, digits=0)}"
        lines.append(f"| {r.name}{f' ({r.note})' if r.note else ''} | {_fmt(r.ms)} | {_fmt(r.torch_ms)} | {ratio} | "
                     f"{peaks} | {_fmt(r.expected_ms, digits=3)} | {tgt} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dry-run", action="store_true", help="tiny sizes on the CPU, Triton under its interpreter")
    ap.add_argument("--skip-tests", action="store_true", help="do not run the gpu tests first")
    ap.add_argument("--out", default="bench_gpu.json", help="the JSON file written at the end")
    ap.add_argument("--workdir", default="/tmp/vg3s-bench-gpu", help="synthetic data cache and run directory")
    args = ap.parse_args(argv)
    if args.dry_run:
        os.environ["TRITON_INTERPRET"] = "1"  # before anything imports triton
    import torch

    from vg3s.fileio import atomic_write_text
    from vg3s.ops import kernel_backend
    from vg3s.ops.dispatch import forced_impl
    from vg3s.system.host import host_line

    print(host_line(), flush=True)
    if not args.dry_run and not torch.cuda.is_available():
        print("no CUDA device: this check needs one GPU (use --dry-run to check the script on the CPU)")
        return 2
    device = torch.device("cpu" if args.dry_run else "cuda")
    sizes = TINY if args.dry_run else PAPER
    name = "CPU (dry run, Triton interpreter)" if args.dry_run else torch.cuda.get_device_name(device)
    print(f"device: {name}; torch {torch.__version__}, CUDA {torch.version.cuda}", flush=True)
    report: dict = {"host": host_line(), "device": name, "dry_run": args.dry_run, "torch": torch.__version__}
    if not args.skip_tests:
        report["tests"] = run_tests(args.dry_run)
    clock = Clock(device, sizes.repeats)
    rates = calibrate(clock, sizes)
    report["rates"] = asdict(rates)
    print(f"calibration: bf16 GEMM {rates.bf16_flops / 1e12:.2f} TFLOP/s, fp32 {rates.fp32_flops / 1e12:.2f} "
          f"TFLOP/s, copy {rates.bytes / 1e9:.1f} GB/s", flush=True)
    # on the GPU the ops run what kernels.backend=native picks (Triton); the dry run forces the Triton path
    ops_native = (lambda: forced_impl("triton")) if args.dry_run else (lambda: kernel_backend("native"))
    steps_native = (lambda: kernel_backend("auto")) if args.dry_run else (lambda: kernel_backend("native"))
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    print("custom ops, forward + backward:", flush=True)
    rows = op_rows(clock, sizes, rates, ops_native)
    print("pipeline:", flush=True)
    rows += model_rows(clock, sizes, rates, workdir, steps_native)
    text = table(rows, clock.cuda)
    print("\n" + text)
    report["rows"] = [asdict(r) for r in rows]
    atomic_write_text(Path(args.out), json.dumps(report, indent=2))
    print(f"\nwritten: {args.out}")
    return 1 if report.get("tests", {}).get("returncode", 0) else 0


if __name__ == "__main__":
    sys.exit(main())
