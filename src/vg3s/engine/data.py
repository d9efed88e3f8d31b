"""Data loaders of the engine: sharded, seeded, resumable mid-epoch.

Training order is a function of ``(seed, epoch)`` only (``DistributedSampler`` with explicit rank and
world size, also in a single process), and the loader draws its worker seeds from its own generator,
never from the global RNG. A resumed run therefore sees exactly the batches the uninterrupted run would
have seen: :class:`SkipSampler` drops the batches already consumed in the interrupted epoch without
loading them.

**The frozen VFM in the workers** (``train.vfm_in_workers``): a frozen VFM's tokens depend on the batch's images
only, so its forward need not wait for the step before it. With ``vfm=`` the loader's workers (at least one)
run it on each batch they collate (:class:`TokenCollate`) and hand the tokens over in ``MultiViewBatch.tokens``:
the VFM of the next batches runs on a second core while the main process trains, whose step gains little from a
second thread at the demo's sizes (``benchmarks/RESULTS.md``, ``## Demo step``). The values are the main
process's: the same module (inherited by the forked workers) under the same autocast; PyTorch gives each worker
one thread. :func:`vfm_in_workers` decides where it is used.

**Signals.** Workers ignore the stop signals (SIGINT, SIGTERM, SIGUSR1 / 2) while the main process runs: it
checkpoints on them (:mod:`vg3s.engine.signals`), and it may need more batches to get there (a DDP group stops at
its next read-back point). A Ctrl-C reaches the terminal's whole process group, and SLURM signals every process of
a job step; a worker that died of it would make PyTorch raise in the main process instead. Once the main process
exits, SIGTERM ends a worker again: that is how ``multiprocessing`` stops the workers of a loader still open then
(a run that failed mid-epoch), so the exit flag below is set first.
"""

from __future__ import annotations

import atexit
import multiprocessing
import multiprocessing.util  # registers its exit handler, which terminates the workers, before ours below
import os
import signal
from collections.abc import Iterator, Sequence
from dataclasses import replace
from functools import cache, partial
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from vg3s.data import collate_batch
from vg3s.engine.distributed import DistInfo
from vg3s.engine.evaluate import autocast_for
from vg3s.engine.signals import STOP_SIGNALS
from vg3s.errors import ConfigError
from vg3s.interfaces import MultiViewBatch

__all__ = ["SkipSampler", "ShardSampler", "TokenCollate", "vfm_in_workers", "train_loader", "eval_loader"]


class SkipSampler(Sampler[int]):
    """``base`` without its first ``skip`` indices (the part of an epoch a resumed run has done)."""

    def __init__(self, base: DistributedSampler, skip: int = 0) -> None:
        self.base = base
        self.skip = int(skip)

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.base.set_epoch(epoch)
        self.skip = int(skip)

    def __iter__(self) -> Iterator[int]:
        it = iter(self.base)
        for _ in range(self.skip):
            next(it, None)
        yield from it

    def __len__(self) -> int:
        return max(0, len(self.base) - self.skip)


class ShardSampler(Sampler[int]):
    """Indices ``rank, rank + world, ...`` in order: every sample is evaluated exactly once over all ranks.

    (``DistributedSampler`` pads the last round with repeats, which would count samples twice in metrics.)
    """

    def __init__(self, n: int, dist: DistInfo) -> None:
        self.indices: Sequence[int] = range(dist.rank, n, dist.world_size)

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


class TokenCollate:
    """``collate_fn`` of a loader whose workers run the frozen ``vfm``: the batch with its ``tokens``.

    ``precision``: ``train.precision``, the autocast the model's forward would run the VFM under.
    """

    def __init__(self, vfm: nn.Module, precision: str = "float32") -> None:
        self.vfm, self.precision = vfm, precision

    def __call__(self, samples: list[dict[str, Any]]) -> MultiViewBatch:
        batch = collate_batch(samples)
        with torch.no_grad(), autocast_for(torch.device("cpu"), self.precision):
            return replace(batch, tokens=self.vfm(batch.images))


def vfm_in_workers(setting: bool | None, vfm: nn.Module, device: torch.device, dist: DistInfo) -> bool:
    """Whether the loader workers run the VFM (``train.vfm_in_workers``; ``None``: where it pays).

    It can only when the model is on the CPU (the workers compute there) and the VFM is frozen (a trained one's
    forward is part of the step); ``true`` elsewhere is a :class:`~vg3s.errors.ConfigError`. ``None`` also needs a
    single process and at least two torch threads: DDP ranks and a sweep's one-thread jobs already share the
    cores out, and a worker would take a core another process uses.
    """
    why = []
    if device.type != "cpu":
        why.append(f"the model is on {device.type} and the workers compute on the CPU")
    if not getattr(vfm, "frozen", False):
        why.append("the VFM is trained (vfm.frozen=false), so its forward is part of the step")
    if setting is None:
        return not why and not dist.enabled and torch.get_num_threads() >= 2
    if setting and why:
        raise ConfigError(f"train.vfm_in_workers=true cannot be used here: {'; '.join(why)}. Set "
                          "train.vfm_in_workers=false, or null to decide per run")
    return bool(setting)


@cache
def _exit_flag():
    """A flag shared with the loader workers (their SIGTERM handler reads it), set when this process exits. Its
    exit handler is registered after ``multiprocessing``'s (they run last first): it is set before the workers are
    terminated."""
    flag = multiprocessing.Value("b", 0, lock=False)
    atexit.register(lambda: setattr(flag, "value", 1))
    return flag


def _on_sigterm(exiting, signum, frame) -> None:
    if exiting.value:
        os._exit(0)  # the main process is exiting and stops its workers


def _worker_signals(exiting, worker_id: int) -> None:
    """A loader worker's stop signals (module docstring): ignored, SIGTERM once the main process exits."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, partial(_on_sigterm, exiting))


def _loader(ds: Dataset, sampler: Sampler[int], *, batch_size: int, seed: int, num_workers: int, pin_memory: bool,
            vfm: nn.Module | None, precision: str) -> DataLoader:
    collate = collate_batch if vfm is None else TokenCollate(vfm, precision)
    workers = num_workers if vfm is None else max(1, num_workers)
    return DataLoader(ds, batch_size=batch_size, sampler=sampler, num_workers=workers, collate_fn=collate,
                      generator=torch.Generator().manual_seed(seed), pin_memory=pin_memory,
                      worker_init_fn=partial(_worker_signals, _exit_flag()) if workers else None)


def train_loader(ds: Dataset, *, batch_size: int, seed: int, dist: DistInfo, num_workers: int,
                 pin_memory: bool = False, vfm: nn.Module | None = None, precision: str = "float32") -> DataLoader:
    """Shuffled, sharded loader; call ``loader.sampler.set_epoch(epoch, skip_samples)`` before each epoch.

    ``pin_memory`` (set for CUDA training) puts each batch in page-locked memory, so that
    ``MultiViewBatch.to(device, non_blocking=True)`` overlaps the copy with the GPU's work. ``vfm``: the frozen
    VFM the workers run (:class:`TokenCollate`; ``max(1, num_workers)`` workers), ``precision`` its autocast.
    Workers are started anew each epoch, after ``dataset.set_epoch``, so they draw that epoch's augmentation.
    """
    base = DistributedSampler(ds, num_replicas=dist.world_size, rank=dist.rank, shuffle=True, seed=seed,
                              drop_last=False)
    return _loader(ds, SkipSampler(base), batch_size=batch_size, seed=seed, num_workers=num_workers,
                   pin_memory=pin_memory, vfm=vfm, precision=precision)


def eval_loader(ds: Dataset, *, batch_size: int, dist: DistInfo, num_workers: int, pin_memory: bool = False,
                vfm: nn.Module | None = None, precision: str = "float32") -> DataLoader:
    """Every sample once over all ranks, in order (the other arguments as :func:`train_loader`)."""
    return _loader(ds, ShardSampler(len(ds), dist), batch_size=batch_size, seed=0, num_workers=num_workers,
                   pin_memory=pin_memory, vfm=vfm, precision=precision)
