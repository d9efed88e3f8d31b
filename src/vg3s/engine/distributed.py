"""Process-group helpers: ``torchrun --nproc_per_node=N -m vg3s ...`` or ``srun python -m vg3s ...`` runs DDP.

``torchrun`` sets ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK``; a SLURM job step of several tasks (``srun``,
``--ntasks-per-node=8``; also what submitit's tasks see) sets ``SLURM_PROCID`` / ``SLURM_STEP_NUM_TASKS`` /
``SLURM_LOCALID``, which :func:`launch_env` translates (as PyTorch Lightning and submitit's helpers do).
Without either, everything here is a no-op for a single process. Backend: NCCL when the job runs on CUDA,
gloo on the CPU.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["DistInfo", "init_distributed", "shutdown_distributed", "broadcast_object", "all_reduce_sum",
           "barrier", "resolve_device", "launch_env", "first_host"]

log = logging.getLogger("vg3s")


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto`` -> ``cuda:<local_rank>`` when CUDA is available, else ``cpu``; other names as given.

    A process that sees one GPU only (a scheduler that binds one GPU per task, ``srun --gpus-per-task=1``)
    takes ``cuda:0`` whatever its local rank.
    """
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        name = f"cuda:{0 if torch.cuda.device_count() == 1 else local_rank}"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device={name} but CUDA is not available; use device=cpu or device=auto")
    if name != "cpu" and not name.startswith("cuda"):
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {name!r}")
    return torch.device(name)


def first_host(nodelist: str) -> str:
    """The first host of a SLURM node list: ``"gpu[07-08,11],cpu3"`` -> ``"gpu07"``."""
    m = re.match(r"([^,\[]+)(?:\[([^\]]+)\]([^,]*))?", nodelist.strip())
    if m is None:
        raise ValueError(f"cannot read the SLURM node list {nodelist!r}; set MASTER_ADDR to the first node's name")
    prefix, ranges, suffix = m.groups()
    return prefix + (re.split(r"[-,]", ranges)[0] + suffix if ranges else "")


def launch_env(env: Mapping[str, str]) -> dict[str, str]:
    """The ``torch.distributed`` variables (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``,
    ``MASTER_PORT``) of this process, or ``{}`` for a single process.

    ``torchrun``'s are taken as they are. A SLURM step of several tasks gives them as ``SLURM_PROCID``,
    ``SLURM_STEP_NUM_TASKS`` and ``SLURM_LOCALID``; the rendezvous host is the step's first node (where
    task 0 runs with SLURM's block and cyclic layouts) unless ``MASTER_ADDR`` is set, the port ``MASTER_PORT``
    or one derived from the job and step ids, in 15000-31999 (below Linux's ephemeral ports). A job's batch
    script itself (no step id) is a single process, as is a one-task step; ``VG3S_SLURM_DDP=0`` keeps the
    tasks of a step separate runs (``srun -n 8 ... seed=$SLURM_PROCID``: eight jobs, not one group).
    """
    if "WORLD_SIZE" in env:
        keys = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
        return {k: env[k] for k in keys if k in env}
    tasks = int(env.get("SLURM_STEP_NUM_TASKS", "1") or 1)
    if "SLURM_STEP_ID" not in env or "SLURM_PROCID" not in env or tasks <= 1 or env.get("VG3S_SLURM_DDP") == "0":
        return {}
    nodes = env.get("SLURM_STEP_NODELIST") or env.get("SLURM_JOB_NODELIST", "")
    addr = env.get("MASTER_ADDR") or first_host(nodes)
    job, step = (int(env.get(k, "0") or 0) for k in ("SLURM_JOB_ID", "SLURM_STEP_ID"))
    port = env.get("MASTER_PORT") or str(15000 + (31 * job + step) % 17000)
    return {"RANK": env["SLURM_PROCID"], "WORLD_SIZE": str(tasks), "LOCAL_RANK": env.get("SLURM_LOCALID", "0"),
            "MASTER_ADDR": addr, "MASTER_PORT": port}


def init_distributed(device_name: str) -> tuple[DistInfo, torch.device]:
    """Join the process group when launched by ``torchrun`` or as one of several SLURM tasks; returns the rank
    info and this rank's device."""
    os.environ.update(launch_env(os.environ))  # the env:// rendezvous of init_process_group reads them
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(device_name, local_rank)
    if world <= 1:
        return DistInfo(), device
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))  # torchrun's processes on this node
    if device.type == "cuda" and torch.cuda.device_count() < local_world:
        raise RuntimeError(f"{local_world} processes on this node but {torch.cuda.device_count()} visible GPU(s): "
                           "NCCL needs one GPU per process; lower torchrun's --nproc_per_node to the GPU count")
    if not dist.is_initialized():
        _warn_shared_rendezvous_store()
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend=backend)
    return DistInfo(dist.get_rank(), dist.get_world_size(), local_rank), device


def _warn_shared_rendezvous_store() -> None:
    """``torchrun --max-restarts=N`` with torch's shared rendezvous store: say how to make restarts work.

    The agent keeps one TCP store for all rendezvous rounds and the workers' process group uses it, so a
    restarted group can read the addresses of the dead one and fail to connect (pytorch/pytorch#135712,
    seen with gloo here). ``TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1`` gives every round its own store.
    """
    restarts = int(os.environ.get("TORCHELASTIC_MAX_RESTARTS", "0") or 0)
    if restarts > 0 and os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == "True" and os.environ.get("RANK") == "0":
        log.warning("torchrun --max-restarts=%d shares its rendezvous store with the workers: a restarted group "
                    "can fail to connect with the dead group's addresses (pytorch/pytorch#135712). Launch torchrun "
                    "with TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1 in the environment", restarts)


def shutdown_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def _active() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def broadcast_object(obj: object, src: int = 0) -> object:
    """Rank ``src``'s ``obj`` on every rank (identity in a single process)."""
    if not _active():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def all_reduce_sum(t: torch.Tensor) -> torch.Tensor:
    """In-place sum over ranks (identity in a single process); returns ``t``."""
    if not _active():
        return t
    if dist.get_backend() == "nccl" and t.device.type != "cuda":  # NCCL reduces device tensors only
        tmp = t.cuda()
        dist.all_reduce(tmp, op=dist.ReduceOp.SUM)
        t.copy_(tmp.cpu())
    else:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


def barrier() -> None:
    if _active():
        dist.barrier()
