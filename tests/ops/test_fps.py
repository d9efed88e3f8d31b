"""Farthest point sampling (``vg3s.ops.fps``), every implementation (``impl``: torch / C++ / Triton): the naive
and the reference loop's picks exactly (ties: first index), padding never picked, bad input; the C++ kernel
split over threads; both Triton layouts."""

from __future__ import annotations

import pytest
import torch

from vg3s.interfaces import ContractError
from vg3s.ops import checks, kernel_backend
from vg3s.ops.fps import OP  # noqa: F401  (the op the `impl` parametrization reads)
from vg3s.ops.fps import farthest_point_sampling as _fps


def farthest_point_sampling(points: torch.Tensor, counts: torch.Tensor, k: int, backend="auto") -> torch.Tensor:
    """``backend``: a ``kernels.backend`` value, or an ``impl`` (on its device; the picks come back to the CPU)."""
    if isinstance(backend, str):
        with kernel_backend(backend):
            return _fps(points, counts, k)
    with backend.run():
        return _fps(*backend.to(points, counts), k).cpu()


@pytest.fixture
def fps():
    """The Triton launchers (the interpreter's on CPU)."""
    pytest.importorskip("triton", reason="triton is not installed (pip install vg3s[gpu])")
    from vg3s.ops.triton import fps

    return fps


def _naive_fps(points: torch.Tensor, k: int) -> list[int]:
    chosen = [0]
    for _ in range(k - 1):
        d = torch.stack([((points - points[c]) ** 2).sum(-1) for c in chosen]).min(0).values
        chosen.append(int(d.argmax()))
    return chosen


def test_fps_on_a_line_and_against_naive(impl) -> None:
    line = torch.stack([torch.arange(10.0), torch.zeros(10), torch.zeros(10)], -1)
    assert farthest_point_sampling(line[None], torch.tensor([10]), 4, impl)[0].tolist() == [0, 9, 4, 2]
    torch.manual_seed(0)
    pts = torch.randn(2, 50, 3)
    counts = torch.tensor([50, 30])  # the second sample only uses its first 30 points
    idx = farthest_point_sampling(pts, counts, 12, impl)
    assert idx[0].tolist() == _naive_fps(pts[0], 12)
    assert idx[1].tolist() == _naive_fps(pts[1, :30], 12)
    # more picks than points: the exhausted sample repeats chosen points, never padding
    few = farthest_point_sampling(pts, torch.tensor([50, 5]), 8, impl)
    assert set(few[1].tolist()) == set(range(5))


def test_cpp_fps_picks_equal_the_torch_loop() -> None:
    torch.manual_seed(1)
    pts = torch.randn(3, 4000, 3) * 20
    counts = torch.tensor([4000, 3500, 1000])
    assert torch.equal(farthest_point_sampling(pts, counts, 1500, "native"),
                       farthest_point_sampling(pts, counts, 1500, "torch"))


def test_cpp_fps_split_over_threads_picks_what_one_thread_and_the_torch_loop_pick() -> None:
    """A lone sample of >= 32 k points is split over the threads (a barrier per pick), here 1, 2 and 3 parts."""
    torch.manual_seed(2)
    pts = torch.randn(1, 50000, 3) * 20
    pts[0, 20000] = pts[0, 45000] = torch.tensor([500.0, 500.0, 500.0])  # a tie across parts: the first wins
    counts = torch.tensor([50000])
    threads = torch.get_num_threads()
    try:
        picks = []
        for n in (1, 2, 3):  # 50,000 points allow up to 3 parts of >= 16,384
            torch.set_num_threads(n)
            picks.append(farthest_point_sampling(pts, counts, 400, "native"))
    finally:
        torch.set_num_threads(threads)
    assert picks[0][0, 1] == 20000 and 45000 not in picks[0][0, :2].tolist()
    assert torch.equal(picks[0], picks[1]) and torch.equal(picks[0], picks[2])
    assert torch.equal(picks[0], farthest_point_sampling(pts, counts, 400, "torch"))


def test_fps_rejects_non_finite_points_and_handles_zero_picks(impl) -> None:
    pts = torch.randn(2, 10, 3)
    counts = torch.tensor([10, 10])
    assert farthest_point_sampling(pts, counts, 0, impl).shape == (2, 0)
    with pytest.raises(ValueError, match=r"needs >= 1 point per sample, got counts \[10, 0\]"):
        farthest_point_sampling(pts, torch.tensor([10, 0]), 3, impl)
    pts[1, 4, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN/inf point coordinates"):
        farthest_point_sampling(pts, counts, 3, impl)
    with pytest.raises(ValueError, match="k >= 0"):
        farthest_point_sampling(pts, counts, -1, impl)
    with checks.finite_checks(False):  # unchecked (a training step): the sample with no point gets point 0
        assert farthest_point_sampling(pts[:1], torch.tensor([0]), 2, impl).tolist() == [[0, 0]]


def _cloud(seed: int, b: int, n: int) -> torch.Tensor:
    pts = torch.randn(b, n, 3, generator=torch.Generator().manual_seed(seed)) * 5
    # an exact tie for the first pick, far apart (other blocks of the blocked layout): the first index wins
    pts[0, 0] = 0.0
    pts[0, 40], pts[0, n - 7] = torch.tensor([60.0, 60.0, 60.0]), torch.tensor([-60.0, -60.0, -60.0])
    pts[1, 10:20] = pts[1, 3]  # duplicates: distance 0 once their twin is chosen
    return pts


@pytest.mark.impls("cpp", "triton")
def test_picks_equal_the_pytorch_loop(impl) -> None:
    pts = _cloud(0, 3, 300)
    counts = torch.tensor([300, 230, 9])  # the last sample runs out of points: it repeats chosen ones
    with kernel_backend("torch"):
        want = farthest_point_sampling(pts, counts, 24)
    _check_picks(farthest_point_sampling(pts, counts, 24, impl), want)  # Triton: the layout the launcher picks


def _check_picks(got: torch.Tensor, want: torch.Tensor) -> None:
    assert torch.equal(got, want)
    assert got[0, 1:3].tolist() == [40, 293]  # the tie
    assert set(got[2].tolist()) == set(range(9))  # never a padding point


@pytest.mark.triton
@pytest.mark.gpu
def test_the_blocked_triton_layout_picks_what_the_pytorch_loop_picks(device: torch.device, fps) -> None:
    pts = _cloud(0, 3, 300)
    counts = torch.tensor([300, 230, 9])
    with kernel_backend("torch"):
        want = farthest_point_sampling(pts, counts, 24)
    _check_picks(fps.forward(pts.to(device), counts.to(device), 24, block=32).cpu(), want)


@pytest.mark.triton
@pytest.mark.gpu
def test_a_large_sample_takes_the_blocked_layout(device: torch.device, fps) -> None:
    pts = _cloud(1, 2, fps.RESIDENT_MAX + 808)  # past the register-resident size: blocks of 512
    counts = torch.tensor([pts.shape[1], 5000])
    got = fps.forward(pts.to(device), counts.to(device), 6).cpu()
    with kernel_backend("torch"):
        assert torch.equal(got, farthest_point_sampling(pts, counts, 6))


@pytest.mark.triton
@pytest.mark.gpu
def test_the_triton_launcher_on_a_line_and_the_edge_cases(device: torch.device, fps) -> None:
    line = torch.stack([torch.arange(10.0), torch.zeros(10), torch.zeros(10)], -1)[None].to(device)
    assert fps.forward(line, torch.tensor([10], device=device), 4).tolist() == [[0, 9, 4, 2]]
    assert fps.forward(line, torch.tensor([10], device=device), 0).shape == (1, 0)
    assert fps.forward(line, torch.tensor([1], device=device), 3).tolist() == [[0, 0, 0]]
    assert fps.forward(line, torch.tensor([99], device=device), 2).tolist() == [[0, 9]]  # counts clamp to N
    with pytest.raises(ContractError, match="points must be float32"):
        fps.forward(line.double(), torch.tensor([10], device=device), 2)
    with pytest.raises(ContractError, match="k must be >= 0"):
        fps.forward(line, torch.tensor([10], device=device), -1)
    with pytest.raises(ContractError, match="power of two >= 16"):
        fps.forward(line, torch.tensor([10], device=device), 2, block=48)
