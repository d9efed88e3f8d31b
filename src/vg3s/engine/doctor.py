"""``python -m vg3s doctor``: what this machine gives vg3s, and how long the demo will take on it.

Prints the host (CPU model, the ISA features that matter, usable cores, memory), the torch / CUDA / Triton
versions, whether the compiled CPU kernels built (and where), bf16 support and what ``compute_dtype=auto``
chooses, the thread settings, then a ~10 s micro-benchmark: float32 and bf16 GEMM throughput, one demo-size
splat, and the demo's expected duration on this host, from two timed demo training steps, one evaluation
forward and the generation of one synthetic sample (the demo generates 120 and trains 480 steps).
``--quick`` skips the timed part.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import torch

from vg3s.data.configs import to_data_config
from vg3s.data.nuscenes import SURROUNDOCC_LABELS
from vg3s.data.synthetic import SplitSpec, generate_split
from vg3s.engine.build import build_model
from vg3s.engine.model import adamw, trainable_parameters
from vg3s.engine.trainer import Criterion
from vg3s.interfaces import GaussianSet, MultiViewBatch, VoxelGrid
from vg3s.occupancy.rig import surround_rig
from vg3s.occupancy.splatting import splat_occupancy
from vg3s.ops.cpu import library_error, load_library
from vg3s.registry.compose import compose
from vg3s.system.host import host_info, host_line
from vg3s.system.precision import _gflops, _native, resolve_compute_dtype
from vg3s.system.threads import thread_settings
from vg3s.vfm.loading import RandomInitWarning

__all__ = ["main", "report", "benchmark"]


def _version(dist: str) -> str:
    try:
        return version(dist)
    except PackageNotFoundError:
        return "not installed"


def _section(title: str, rows: list[tuple[str, str]]) -> str:
    width = max(len(k) for k, _ in rows)
    return "\n".join([title, *(f"  {k.ljust(width)}  {v}" for k, v in rows)])


def report() -> str:
    """The facts part of ``doctor`` (no timing beyond the cached bf16 probe)."""

    h = host_info()
    cuda = torch.cuda.is_available()
    versions = [("python", sys.version.split()[0]), ("torch", torch.__version__),
                ("CUDA", f"{torch.version.cuda} ({torch.cuda.device_count()} device(s): "
                         f"{', '.join(torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count()))})"
                 if cuda else f"{torch.version.cuda or 'none'} (no CUDA device)"),
                ("triton", _version("triton")), ("vg3s", _version("vg3s"))]
    lib = load_library()
    built = f"built: {lib._name}" if lib is not None else f"unavailable: {library_error()}"
    kernels = [("compiled CPU kernels", built)]
    native, why = _native("cpu", None)
    precision = [("bf16 on this CPU", ("native: " if native else "emulated: ") + why),
                 ("compute_dtype=auto", f"{resolve_compute_dtype('auto', 'cpu')} on cpu"
                  + (f", {resolve_compute_dtype('auto', 'cuda')} on cuda" if cuda else ""))]
    threads = list(thread_settings().items())
    policy = thread_settings()["OMP_WAIT_POLICY"]
    if policy.upper() != "PASSIVE":
        threads.append(("note", "OpenMP threads spin-wait (OMP_WAIT_POLICY is not PASSIVE): on a shared machine a step "
                                "can run many times slower; the vg3s command sets PASSIVE unless you chose a policy"))
    host = [("CPU", h.cpu_model), ("ISA", f"{h.machine}: {h.isa_summary} (flags: {', '.join(h.features) or '-'})"),
            ("cores", f"{h.usable_cpus} usable of {h.logical_cpus}"), ("memory", f"{h.memory_gib:.1f} GiB")]
    return "\n\n".join([host_line(), _section("host", host), _section("software", versions),
                        _section("kernels", kernels), _section("precision", precision),
                        _section("threads", threads)])


def _gemm(dtype: Any, n: int = 512, budget_s: float = 0.5) -> float:
    return _gflops(dtype, n=n, budget_s=budget_s)


def _demo_estimate() -> dict[str, float]:
    """Seconds per demo training step / eval forward / generated sample, and the demo's step and sample counts."""

    cfg = compose(["+vfm=vggt", "+adapter=hgfa"])
    model, (h, w) = build_model(cfg)
    crit = Criterion(cfg.model.loss, cfg.decoder, model.grid, model.labels)
    opt = adamw(trainable_parameters(model), lr=1e-4, weight_decay=0.01)
    g = torch.Generator().manual_seed(0)
    s = 6
    batch = MultiViewBatch(images=torch.rand(1, 1, s, 3, h, w, generator=g),
                           lidar2img=surround_rig(1, s, (h, w))[:, None],
                           occupancy=torch.randint(1, 18, (1, *model.grid.shape), generator=g))
    steps = []
    model.train()
    for _ in range(3):
        t = time.perf_counter()
        out = model(batch.images, batch.lidar2img)
        opt.zero_grad(set_to_none=True)
        crit(out, batch)["loss"].backward()
        opt.step()
        steps.append(time.perf_counter() - t)
    model.eval()
    with torch.no_grad():
        t = time.perf_counter()
        model(batch.images, batch.lidar2img)
        fwd = time.perf_counter() - t
    data = to_data_config(cfg.data)
    synth = data.synthetic
    with tempfile.TemporaryDirectory() as tmp:
        spec = SplitSpec("train", 1, 1, int(synth.seed), tuple(data.grid.pc_range), float(data.grid.voxel_size),
                         tuple(synth.native_size))
        t = time.perf_counter()
        generate_split(tmp, spec)
        gen = time.perf_counter() - t
    n_train, n_val = int(synth.num_train), int(synth.num_val)
    total = int(cfg.train.epochs) * n_train // int(cfg.train.batch_size)
    evals = total // int(cfg.train.eval_every) + (total % int(cfg.train.eval_every) != 0)
    return {"step_s": statistics.median(steps[1:]), "eval_forward_s": fwd, "sample_gen_s": gen,
            "steps": total, "evals": evals, "num_train": n_train, "num_val": n_val}


def benchmark() -> str:
    """The timed part of ``doctor`` (about 10 s on a 2-core CPU)."""

    rows = [("GEMM float32 512^3", f"{_gemm(torch.float32):.1f} GFLOP/s"),
            ("GEMM bfloat16 512^3", f"{_gemm(torch.bfloat16, budget_s=0.3):.1f} GFLOP/s")]
    g = torch.Generator().manual_seed(0)
    j, grid = 1600, VoxelGrid((-24.0, -24.0, -5.0, 24.0, 24.0, 3.0), 1.0)
    gs = GaussianSet(means=(torch.rand(1, j, 3, generator=g) - 0.5) * torch.tensor([48.0, 48.0, 8.0]),
                     scales=torch.full((1, j, 3), 0.6), rotations=torch.tensor([1.0, 0, 0, 0]).expand(1, j, 4),
                     opacities=torch.full((1, j), 0.5),
                     semantics=torch.randn(1, j, SURROUNDOCC_LABELS.num_logits, generator=g))
    splat_occupancy(gs, grid)
    t = time.perf_counter()
    splat_occupancy(gs, grid)
    rows.append(("splat (demo: 1,600 Gaussians, 48x48x8)", f"{(time.perf_counter() - t) * 1e3:.1f} ms"))
    est = _demo_estimate()
    gen = est["sample_gen_s"] * (est["num_train"] + est["num_val"])
    train = est["steps"] * est["step_s"]
    evals = est["evals"] * est["num_val"] * est["eval_forward_s"]
    rows += [("demo training step", f"{est['step_s']:.2f} s"),
             ("demo eval forward", f"{est['eval_forward_s']:.2f} s per sample"),
             ("synthetic sample generation", f"{est['sample_gen_s']:.2f} s per sample"),
             ("expected `make demo`", f"~{(gen + train + evals) / 60:.1f} min (data {gen:.0f} s once, "
                                      f"{est['steps']} steps {train:.0f} s, {est['evals']} evaluations {evals:.0f} s)")]
    return _section("micro-benchmark", rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m vg3s doctor", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="skip the ~10 s micro-benchmark")
    args = p.parse_args(argv)
    print(report(), flush=True)
    if not args.quick:
        print("\nmeasuring ...", flush=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RandomInitWarning)
            warnings.simplefilter("ignore", UserWarning)  # the demo preset's own notes (e.g. HGFA groups)
            print(benchmark())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
