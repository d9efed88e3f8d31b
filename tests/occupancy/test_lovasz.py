"""Lovasz-softmax against a direct evaluation of the Lovasz extension of the Jaccard loss."""

from __future__ import annotations

import pytest
import torch

from vg3s.interfaces import ContractError
from vg3s.occupancy.lovasz import lovasz_softmax


def jaccard_loss_of_set(mistakes: set[int], fg: set[int]) -> float:
    """Delta_J(M) = 1 - |fg minus M| / |fg union M| for the set M of mispredicted items."""
    union = fg | mistakes
    return 1.0 - len(fg - mistakes) / len(union) if union else 0.0


def lovasz_by_definition(probs: torch.Tensor, labels: torch.Tensor, ignore: int | None,
                         classes: str = "present") -> float:
    """Per class: sum_i e_(i) * (Delta_J({1..i}) - Delta_J({1..i-1})) over errors sorted decreasingly."""
    keep = [i for i in range(len(labels)) if ignore is None or int(labels[i]) != ignore]
    losses = []
    for c in range(probs.shape[1]):
        fg = {i for i in keep if int(labels[i]) == c}
        if classes == "present" and not fg:
            continue
        errors = sorted(((abs(float(i in fg) - float(probs[i, c])), i) for i in keep), key=lambda t: -t[0])
        total, prefix, prev = 0.0, set(), 0.0
        for err, i in errors:
            prefix.add(i)
            cur = jaccard_loss_of_set(prefix, fg)
            total += err * (cur - prev)
            prev = cur
        losses.append(total)
    return sum(losses) / len(losses) if losses else 0.0


@pytest.mark.parametrize("seed", range(4))
def test_matches_definition_on_random_inputs(seed):
    g = torch.Generator().manual_seed(seed)
    n, c = 40, 6
    probs = torch.softmax(3 * torch.randn(n, c, generator=g, dtype=torch.float64), -1)
    if seed == 3:  # exact ties between errors
        probs = torch.full((n, c), 1.0 / c, dtype=torch.float64)
    labels = torch.randint(0, c - 1, (n,), generator=g)  # class c - 1 never present
    labels[:5] = c - 1 if seed % 2 else 0
    for ignore in (None, c - 1):
        for classes in ("present", "all"):
            got = float(lovasz_softmax(probs, labels, ignore=ignore, classes=classes))
            assert got == pytest.approx(lovasz_by_definition(probs, labels, ignore, classes), abs=1e-12)


def test_perfect_prediction_is_zero_and_wrong_is_positive_with_gradient():
    labels = torch.tensor([0, 1, 2, 1])
    perfect = torch.nn.functional.one_hot(labels, 3).double()
    assert float(lovasz_softmax(perfect, labels)) == 0.0
    probs = torch.full((4, 3), 1 / 3, dtype=torch.float64, requires_grad=True)
    loss = lovasz_softmax(probs, labels)
    loss.backward()
    assert float(loss.detach()) > 0 and float(probs.grad.abs().sum()) > 0


def test_everything_ignored_gives_attached_zero():
    probs = torch.rand(3, 4, requires_grad=True)
    loss = lovasz_softmax(probs, torch.full((3,), 2), ignore=2)
    assert float(loss.detach()) == 0.0
    loss.backward()
    assert probs.grad is not None


def test_bad_input_raises():
    with pytest.raises(ContractError, match="probs"):
        lovasz_softmax(torch.rand(3, 4), torch.zeros(2, dtype=torch.long))
    with pytest.raises(ContractError, match="labels must lie"):
        lovasz_softmax(torch.rand(3, 4), torch.tensor([0, 1, 4]))
    with pytest.raises(ContractError, match="classes"):
        lovasz_softmax(torch.rand(3, 4), torch.tensor([0, 1, 2]), classes="some")
