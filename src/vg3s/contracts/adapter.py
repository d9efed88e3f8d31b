"""The base class of adapter plugins: ``VFMTokens -> FeaturePyramid``, checked against the spec it was built for."""

from __future__ import annotations

from typing import Any

from torch import nn

from vg3s.errors import ContractError

from .tokens import FeaturePyramid, PyramidSpec, VFMSpec, VFMTokens

__all__ = ["Adapter"]


class Adapter(nn.Module):
    """Base class for adapter plugins: ``VFMTokens -> FeaturePyramid``.

    Built as ``Adapter(spec=VFMSpec, out_dim=D, **config)``; every parameter is trainable. A subclass
    declares the pyramid it returns in :attr:`pyramid` (from the ``spec`` alone, no forward pass) and implements
    :meth:`forward`.

    Calling the adapter (``adapter(tokens)``) first checks the tokens against the spec it was built for
    (:meth:`check_tokens`: layer count, widths and grids), as :class:`VFM` checks images, and raises a
    :class:`ContractError` naming both layouts; so ``forward`` needs no input checks of its own and may assume
    tokens laid out as :attr:`in_spec`.
    """

    def __init__(self, spec: VFMSpec, out_dim: int) -> None:
        super().__init__()
        self.in_spec = spec
        self.out_dim = int(out_dim)

    def __call__(self, tokens: VFMTokens, *args: Any, **kwargs: Any) -> FeaturePyramid:
        self.check_tokens(tokens)
        return super().__call__(tokens, *args, **kwargs)

    def check_tokens(self, tokens: VFMTokens) -> None:
        """Raise a :class:`ContractError` if ``tokens`` do not match the spec built for (run on every call)."""
        name = type(self).__name__
        if not isinstance(tokens, VFMTokens):
            raise ContractError(f"{name} takes vg3s.interfaces.VFMTokens, got {type(tokens).__name__}")
        want = self.in_spec
        got_dims = tuple(x.shape[-1] for x in tokens.layers)
        got_grids = tuple(tuple(g) for g in tokens.grids)
        if (len(tokens.layers), got_dims, got_grids) == (want.num_layers, tuple(want.token_dims),
                                                         tuple(tuple(g) for g in want.grids)):
            return
        if len(tokens.layers) != want.num_layers:
            what = f"{len(tokens.layers)} token layers, expected {want.num_layers}"
        elif got_dims != tuple(want.token_dims):
            j = next(j for j, (a, b) in enumerate(zip(got_dims, want.token_dims)) if a != b)
            what = f"layer {j} has width {got_dims[j]}, expected {want.token_dims[j]}"
        else:
            j = next(j for j, (a, b) in enumerate(zip(got_grids, want.grids)) if tuple(a) != tuple(b))
            what = f"layer {j} has grid {got_grids[j]}, expected {tuple(want.grids[j])}"
        raise ContractError(
            f"{name}: {what}: it was built for {want.num_layers} layers, dims {tuple(want.token_dims)}, grids "
            f"{tuple(tuple(g) for g in want.grids)} but got {len(tokens.layers)} layers, dims {got_dims}, grids "
            f"{got_grids}; rebuild the adapter for this VFM / image size")

    @property
    def pyramid(self) -> PyramidSpec:
        """The levels, strides and width :meth:`forward` returns for tokens of :attr:`in_spec`."""
        raise NotImplementedError(f"{type(self).__name__} must declare its output as the `pyramid` property "
                                  "(a vg3s.interfaces.PyramidSpec of its level strides and out_dim)")

    def forward(self, tokens: VFMTokens) -> FeaturePyramid:  # pragma: no cover - abstract
        raise NotImplementedError
