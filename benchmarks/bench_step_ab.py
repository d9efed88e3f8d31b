"""Same-run A/B of the demo training step between two source trees (RESULTS.md ``## Demo step``).

Each round runs one fresh process per side, A then B (then B then A on the next round, so neither side always
runs first after the other's cache and thermal state), each timing ``--steps`` calls of ``Trainer.train_step``
(forward, loss, backward, clipping, AdamW) on the demo pipeline's first training samples after ``--warmup``
untimed ones; a side's figure is its median step. A shared host drifts by ~2x within the hour, so the figure
to quote is the median over rounds of the per-round ratio B / A: both sides of one round see the same phase.

``--loop`` times the training loop instead (``Trainer.fit`` over ``--warmup + --steps`` steps with evaluation and
checkpoints off): a step's figure is then its step time plus its wait for the loader, so work the loader's workers
take over from the step (``train.vfm_in_workers``) counts; its CPU figure is left out (the workers' CPU is not
the process's).

``--callgrind`` instead counts the instructions of ``--steps`` steps once per side under
``valgrind --tool=callgrind`` (instrumentation switched on only around the steps, one thread): a count does not
depend on the machine's load. That run asks every library for SSE4.2 code without FMA (``ATEN_CPU_CAPABILITY``,
``ONEDNN_MAX_CPU_ISA``, ``MKL_ENABLE_INSTRUCTIONS``, ``VG3S_CPU_MARCH=x86-64-v2`` for vg3s's kernels) and turns
oneDNN off: valgrind emulates each FMA lane by a helper call, which made the deep VGGT's forward alone take 5
minutes with AVX2 code against 13 s with SSE4.2 (Zen 3 host). So the count is of the SSE4.2 build, the same for
both sides, not of the code a timed run executes.

Run (A = a checkout of the reference commit, e.g. ``git worktree add /tmp/ref <commit>``)::

    .venv/bin/python benchmarks/bench_step_ab.py --a /tmp/ref --b . --rounds 6 --steps 10 [vfm.variant=tiny ...]
    .venv/bin/python benchmarks/bench_step_ab.py --a /tmp/ref --b . --loop --rounds 4 --steps 40
    .venv/bin/python benchmarks/bench_step_ab.py --a /tmp/ref --b . --callgrind --steps 1
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# the child (run in the tree's root): the demo trainer built by that tree's own bench_train._trainer from the tree
# on PYTHONPATH, then its steps timed (or counted)
_CHILD = r"""
import json, os, subprocess, sys, time
from pathlib import Path
import torch
threads, warmup, steps, run_dir, count = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5]
overrides = sys.argv[6:]
torch.set_num_threads(threads)
torch.manual_seed(0)
if count == "1":
    torch.backends.mkldnn.enabled = False  # see the module docstring
sys.path.insert(0, "benchmarks")
from bench_train import _trainer
from vg3s.data import collate_batch
if count == "loop":
    loop = [f"train.max_steps={warmup + steps}", "train.eval_every=null", "train.ckpt_every=null"]
    _, pipe, trainer = _trainer(["+vfm=vggt", "+adapter=hgfa", *overrides, *loop], Path(run_dir))
    trainer.fit()
    times = [a + b for a, b in zip(trainer.step_times, trainer.data_wait_times)][warmup:]
    print("RESULT " + json.dumps({"times": times, "cpu": [float("nan")] * len(times)}))
    sys.exit(0)
_, pipe, trainer = _trainer(["+vfm=vggt", "+adapter=hgfa", *overrides], Path(run_dir))
batches = [collate_batch([pipe.train_ds[i % len(pipe.train_ds)]]) for i in range(warmup + steps)]
for b in batches[:warmup]:
    trainer.train_step(b).tolist()
def ctl(flag):
    # valgrind reads callgrind_control's command only while the guest runs code: keep Python busy meanwhile
    p = subprocess.Popen(["callgrind_control", "-i", flag, str(os.getpid())], stdout=subprocess.DEVNULL)
    while p.poll() is None:
        sum(range(1000))
if count == "1":
    ctl("on")
times, cpu = [], []
for b in batches[warmup:]:
    t, c = time.perf_counter(), time.process_time()
    trainer.train_step(b).tolist()
    times.append(time.perf_counter() - t)
    cpu.append(time.process_time() - c)
if count == "1":
    ctl("off")
print("RESULT " + json.dumps({"times": times, "cpu": cpu}))
"""

_VALGRIND_ENV = {"ATEN_CPU_CAPABILITY": "default", "ONEDNN_MAX_CPU_ISA": "SSE41", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2",
                 "VG3S_CPU_MARCH": "x86-64-v2", "OMP_NUM_THREADS": "1"}


def _env(tree: Path) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(tree.resolve() / "src"), OMP_WAIT_POLICY="PASSIVE")
    env.pop("VG3S_DEBUG", None)
    return env


def run_side(tree: Path, threads: int, warmup: int, steps: int, overrides: list[str],
             loop: bool = False) -> dict[str, list[float]]:
    """Wall and CPU (all threads) seconds per timed step of one fresh process on ``tree``."""
    with tempfile.TemporaryDirectory() as run_dir:
        proc = subprocess.run([sys.executable, "-c", _CHILD, str(threads), str(warmup), str(steps), run_dir,
                               "loop" if loop else "0", *overrides],
                              env=_env(tree), cwd=tree, capture_output=True, text=True)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not line:
        raise SystemExit(f"{tree}: the step run failed\n{proc.stderr[-3000:]}")
    return json.loads(line[-1][len("RESULT "):])


def count_side(tree: Path, warmup: int, steps: int, overrides: list[str]) -> int:
    """Instructions (callgrind ``Ir``) of ``steps`` training steps of ``tree`` on one thread."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "callgrind.out"
        cmd = ["valgrind", "--tool=callgrind", "--instr-atstart=no", f"--callgrind-out-file={out}",
               sys.executable, "-c", _CHILD, "1", str(warmup), str(steps), str(Path(tmp) / "run"), "1", *overrides]
        proc = subprocess.run(cmd, env={**_env(tree), **_VALGRIND_ENV}, cwd=tree, capture_output=True, text=True)
        found = re.findall(r"Collected : (\d+)", proc.stderr)
        if proc.returncode or not found:
            raise SystemExit(f"{tree}: the callgrind run failed\n{proc.stderr[-3000:]}")
        return int(found[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", type=Path, required=True, help="the reference source tree (its src/ is imported)")
    ap.add_argument("--b", type=Path, required=True, help="the tree compared with it")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--loop", action="store_true", help="time the training loop with its loader (Trainer.fit)")
    ap.add_argument("--callgrind", action="store_true", help="count instructions instead of timing")
    ap.add_argument("overrides", nargs="*", help="config overrides for both sides (e.g. vfm.variant=tiny)")
    args = ap.parse_args()
    sys.path.insert(0, str(args.b.resolve() / "src"))
    from vg3s.system.host import host_line

    print(host_line())
    if args.callgrind:
        ir_a = count_side(args.a, args.warmup, args.steps, args.overrides)
        ir_b = count_side(args.b, args.warmup, args.steps, args.overrides)
        print(f"instructions of {args.steps} step(s), 1 thread: A {ir_a:,}  B {ir_b:,}  B / A = {ir_b / ir_a:.3f}")
        return
    ratios: dict[str, list[float]] = {"wall": [], "cpu": []}
    for r in range(args.rounds):
        order = (("A", args.a), ("B", args.b)) if r % 2 == 0 else (("B", args.b), ("A", args.a))
        med: dict[str, dict[str, float]] = {}
        for name, tree in order:
            t0 = time.perf_counter()
            res = run_side(tree, args.threads, args.warmup, args.steps, args.overrides, args.loop)
            # the loop's mean: a wait for the loader comes as a few long steps, not as a shift of the median
            stat = statistics.fmean if args.loop else statistics.median
            med[name] = {k: stat(res[k]) for k in ("times", "cpu")}
            cpu = "" if args.loop else f", {med[name]['cpu']:.3f} s CPU"
            print(f"  round {r + 1} {name}: {med[name]['times']:.3f} s / step wall{cpu} "
                  f"({time.perf_counter() - t0:.0f} s process)", flush=True)
        ratios["wall"].append(med["B"]["times"] / med["A"]["times"])
        ratios["cpu"].append(med["B"]["cpu"] / med["A"]["cpu"])
        cpu = "" if args.loop else f", {ratios['cpu'][-1]:.3f} CPU"
        print(f"round {r + 1}: B / A = {ratios['wall'][-1]:.3f} wall{cpu}", flush=True)
    for kind, rs in ratios.items():
        if args.loop and kind == "cpu":
            continue
        print(f"median over {args.rounds} rounds, {kind}: B / A = {statistics.median(rs):.3f} (min {min(rs):.3f}, "
              f"max {max(rs):.3f}); {args.threads} threads, {'mean' if args.loop else 'median'} of {args.steps} steps")


if __name__ == "__main__":
    main()
