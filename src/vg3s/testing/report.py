"""How the kit reports: :class:`ConformanceError` and the checker that turns a plugin's answer (or exception) into
one, with short accounts of what was fed and what came back (shapes, not values)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from vg3s.interfaces import ContractError, FeaturePyramid, VFMSpec, VFMTokens

__all__ = ["ConformanceError"]


class ConformanceError(AssertionError):
    """A failed check of the kit: names the check, what it fed the plugin, what it expected and what came back.

    Attributes:
        subject: the plugin class under test (``ExamplePyramid``).
        check: the name of the check (``"rejects tokens of the wrong width"``).
        fed, expected, got: what the check gave the plugin, what it wanted back and what it got.
    """

    def __init__(self, subject: str, check: str, fed: str, expected: str, got: str) -> None:
        self.subject, self.check, self.fed, self.expected, self.got = subject, check, fed, expected, got
        super().__init__(f"{subject}: conformance check '{check}' failed\n"
                         f"  fed:      {fed}\n  expected: {expected}\n  got:      {got}")

def first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__


class Checker:
    """The checks of one plugin: :meth:`step` wraps a plugin call (its exception becomes a
    :class:`ConformanceError` of that check), :meth:`expect` states a rule about what came back."""

    def __init__(self, subject: str) -> None:
        self.subject = subject

    def fail(self, check: str, fed: str, expected: str, got: str) -> None:
        raise ConformanceError(self.subject, check, fed, expected, got)

    def expect(self, cond: bool, check: str, fed: str, expected: str, got: Any) -> None:
        if not cond:
            self.fail(check, fed, expected, str(got() if callable(got) else got))

    def step(self, check: str, fed: str, expected: str, fn: Callable[[], Any]) -> Any:
        """``fn()``; a plugin exception is reported as the failure of ``check`` (its traceback chained)."""
        try:
            return fn()
        except ConformanceError:
            raise
        except Exception as e:  # noqa: BLE001 - any plugin exception is this check's failure
            raise ConformanceError(self.subject, check, fed, expected, f"it raised {first_line(e)}") from e

    def raises_contract(self, check: str, fed: str, fn: Callable[[], Any]) -> None:
        """``fn()`` must raise :class:`~vg3s.errors.ContractError` (another exception or none fails ``check``)."""
        expected = "a vg3s.errors.ContractError naming the problem"
        try:
            out = fn()
        except ContractError:
            return
        except Exception as e:  # noqa: BLE001 - the wrong exception is this check's failure
            raise ConformanceError(self.subject, check, fed, expected,
                                   f"it raised {first_line(e)} instead (check the input before using it, or "
                                   "let the vg3s base class check it)") from e
        self.fail(check, fed, expected, f"no error; it returned {describe(out)}")

    def same(self, a: list[torch.Tensor], b: list[torch.Tensor], check: str, fed: str, atol: float = 1e-5) -> None:
        self.expect(len(a) == len(b), check, fed, f"{len(a)} outputs", f"{len(b)} outputs")
        for j, (x, y) in enumerate(zip(a, b)):
            self.expect(x.shape == y.shape and torch.allclose(x, y, atol=atol, rtol=1e-4), check, fed,
                        f"output {j} equal to the reference (atol {atol:g}, rtol 1e-4)",
                        lambda x=x, y=y, j=j: f"output {j} differs: max abs diff {(x - y).abs().max().item():.3g}"
                        if x.shape == y.shape else f"output {j} of shape {tuple(y.shape)}, not {tuple(x.shape)}")


def shape(x: Any) -> str:
    return f"[{', '.join(map(str, x.shape))}] {str(x.dtype).removeprefix('torch.')}" if isinstance(x, torch.Tensor) \
        else type(x).__name__


def describe(out: Any) -> str:
    """A short account of a plugin's return value (shapes, not values)."""
    if isinstance(out, VFMTokens):
        return (f"VFMTokens with {len(out.layers)} layers {[shape(x) for x in out.layers][:4]}"
                f"{' ...' if len(out.layers) > 4 else ''}, grids {out.grids[:4]}")
    if isinstance(out, FeaturePyramid):
        return f"FeaturePyramid with levels {[shape(x) for x in out.levels]}, strides {out.strides}"
    if isinstance(out, torch.Tensor):
        return f"a tensor {shape(out)}"
    return f"a {type(out).__name__}"


def tokens_text(spec: VFMSpec, what: str = "") -> str:
    return (f"{what}tokens of {spec.num_layers} layers, dims {tuple(spec.token_dims)}, grids "
            f"{tuple(tuple(g) for g in spec.grids)}")
