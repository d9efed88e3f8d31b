"""The finiteness checks' policy, defined with the contracts (:mod:`vg3s.contracts.checks`) and re-exported
here, where the kernels and the trainer have always found it."""

from vg3s.contracts.checks import check_finite, debug, due, enabled, finite_checks

__all__ = ["enabled", "finite_checks", "due", "debug", "check_finite"]
