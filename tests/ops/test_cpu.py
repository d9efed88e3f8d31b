"""The C++ kernels: one cached build shared by concurrent builders; the C ABI: every entry point of ``csrc/`` is
declared by exactly one op, with the parameter list the source writes (names and types, in order) and the dtypes
it is instantiated for; a call takes exactly the declared names and checks its tensors against the pointer
types."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import vg3s.ops
from vg3s.interfaces import ContractError
from vg3s.ops import abi, cpu

CSRC = Path(vg3s.ops.__file__).with_name("csrc")
#: ``void vg3s_x_##SUFFIX(...) {`` / ``int64_t vg3s_y(...) {`` (macro line continuations removed)
PROTOTYPE = re.compile(r"\b(void|int64_t)\s+(vg3s_\w+?)(_##SUFFIX)?\s*\(([^)]*)\)\s*\{")


def _source_entry_points() -> dict[str, tuple[str, str, tuple[str, ...]]]:
    """``{symbol: (result type, parameter list, dtype suffixes)}`` of every ``csrc/*.cpp`` entry point."""
    out = {}
    for path in sorted(CSRC.glob("*.cpp")):
        text = path.read_text().replace("\\\n", " ")
        suffixes = tuple(re.findall(r"^VG3S_DEFINE\((\w+),", text, re.M))
        for result, symbol, macro, params in PROTOTYPE.findall(text):
            out[symbol] = (result, " ".join(params.split()), suffixes if macro else ())
    return out


def _declared() -> dict[str, tuple[str, str, tuple[str, ...]]]:
    out = {}
    for op in vg3s.ops.declarations():
        for fn in op.c_functions:
            assert fn.symbol not in out, f"{fn.symbol} is declared twice"
            out[fn.symbol] = (fn.restype, " ".join(fn.params.split()), tuple(abi.SUFFIXES[d] for d in fn.dtypes))
    return out


def test_every_entry_point_is_declared_as_the_source_writes_it() -> None:
    source = _source_entry_points()
    assert len(source) == 10  # splat 3, deform 2, spconv 3, fps 1, dropout 1 (each in its dtype variants)
    assert _declared() == source
    assert [p.name for p in vg3s.ops.fps.OP.c_functions[0].parameters] == ["B", "N", "k", "points", "counts", "out",
                                                                            "nthreads"]


def test_every_op_module_has_its_source_and_the_build_compiles_them_all() -> None:
    assert [op.name for op in vg3s.ops.declarations()] == list(vg3s.ops.OP_MODULES)
    assert sorted(p.name for p in cpu._SOURCES) == sorted(p.name for p in CSRC.glob("*.cpp"))


def test_a_call_takes_the_declared_names_and_checks_its_tensors() -> None:
    if not cpu.available():
        pytest.fail(f"the C++ kernels did not build here: {cpu.library_error()}")
    fn = vg3s.ops.fps.OP.c_functions[0]
    points, counts, out = torch.zeros(1, 4, 3), torch.tensor([4]), torch.empty(1, 2, dtype=torch.int64)
    with pytest.raises(TypeError, match=r"vg3s_fps: missing arguments \['k'\], unexpected \['picks'\]"):
        abi.call(fn, "fps", B=1, N=4, picks=2, points=points, counts=counts, out=out)
    with pytest.raises(ContractError, match="fps: points must be a float32 CPU tensor, got float64 on cpu"):
        abi.call(fn, "fps", B=1, N=4, k=2, points=points.double(), counts=counts, out=out)
    with pytest.raises(ContractError, match="fps: points must be contiguous"):
        abi.call(fn, "fps", B=1, N=4, k=2, points=torch.zeros(1, 3, 4).transpose(1, 2), counts=counts, out=out)
    abi.call(fn, "fps", B=1, N=4, k=2, points=points, counts=counts, out=out)
    assert out.tolist() == [[0, 0]]  # all points equal: the first index on ties
    drop = vg3s.ops.dropout.OP.c_functions[0]
    with pytest.raises(ContractError, match="dropout: the C.. kernel takes float32, float64, bfloat16 CPU tensors, "
                                            "got float16"):
        x = torch.ones(3, dtype=torch.float16)
        abi.call(drop, "dropout", x.dtype, x=x, y=x, n=3, seed=0, threshold=0, scale=1.0)


def test_concurrent_builds_share_one_cached_library(tmp_path: Path) -> None:
    code = "from vg3s.ops.cpu import load_library; assert load_library() is not None"
    env = {**os.environ, "VG3S_CACHE_DIR": str(tmp_path)}
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.PIPE) for _ in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err.decode()
    files = sorted(f.name for f in (tmp_path / "kernels").iterdir())
    assert len(files) == 1 and files[0].startswith("vg3s_cpu_") and files[0].endswith(".so")
