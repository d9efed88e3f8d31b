"""vg3s.fileio: atomic writes leave the finished file, with the mode a plain open() gives, and nothing else."""

from __future__ import annotations

import os

import pytest

from vg3s.fileio import TEMP_SUFFIX, atomic_path, atomic_write_text


def test_the_finished_file_has_the_umask_mode_not_mkstemps_0600(tmp_path):
    mask = os.umask(0o027)
    try:
        import importlib

        import vg3s.fileio

        importlib.reload(vg3s.fileio)  # the module reads the umask once, at import
        vg3s.fileio.atomic_write_text(tmp_path / "a.txt", "x")
        (tmp_path / "plain.txt").write_text("x")
    finally:
        os.umask(mask)
        importlib.reload(vg3s.fileio)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == (tmp_path / "plain.txt").stat().st_mode & 0o777 == 0o640
    atomic_write_text(tmp_path / "b.txt", "y")
    assert (tmp_path / "b.txt").stat().st_mode & 0o777 == 0o666 & ~mask


def test_a_failed_write_leaves_neither_the_target_nor_a_temporary(tmp_path):
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "c.bin") as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("interrupted")
    assert not any(p.name.endswith(TEMP_SUFFIX) or p.name == "c.bin" for p in tmp_path.iterdir())
