"""What the occupancy metrics share: integer counts summed over batches, processes and saved evaluations."""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import Tensor

from vg3s.interfaces import ContractError

__all__ = ["CountAccumulator"]


class CountAccumulator:
    """Base of a metric whose state is one int64 CPU tensor of counts, ``_counts``: the subclass creates it in
    ``__init__``, adds to it in ``update`` and reads it in ``compute``; saving, merging and the sum over
    processes are the same for every such metric."""

    _counts: Tensor

    def state(self) -> Tensor:
        """A copy of the sums (int64)."""
        return self._counts.clone()

    def load_state(self, state: Tensor) -> None:
        if tuple(state.shape) != tuple(self._counts.shape):
            raise ContractError(f"{type(self).__name__}.load_state: expected a {list(self._counts.shape)} tensor, "
                                f"got {list(state.shape)}")
        self._counts = state.detach().to("cpu", torch.int64).clone()

    def merge(self, other: CountAccumulator) -> None:
        """Add another accumulator's sums to this one."""
        self._counts += other._counts

    def all_reduce(self) -> None:
        """Sum the counts over all processes of the default group (no-op without ``torch.distributed``)."""
        if not (dist.is_available() and dist.is_initialized()):
            return
        t = self._counts.cuda() if dist.get_backend() == "nccl" else self._counts
        dist.all_reduce(t)
        self._counts = t.cpu()
