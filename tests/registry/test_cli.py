"""The ``python -m vg3s`` command line."""

from __future__ import annotations

import subprocess
import sys


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vg3s", *args], capture_output=True, text=True, check=False,
                          timeout=120)


def test_plugins_table_lists_builtins_and_the_example_plugin():
    out = _run("plugins")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].split() == ["group", "name", "distribution", "version", "target", "status"]
    rows = {tuple(line.split()[:4]) for line in lines[2:] if line.strip()}
    assert ("vfm", "example_vit", "vg3s-example", "0.1.0") in rows
    assert ("adapter", "example_pyramid", "vg3s-example", "0.1.0") in rows
    for name in ("vggt", "dggt", "dvgt", "dinov2", "dinov3", "resnet101"):
        assert ("vfm", name, "vg3s", "0.1.0") in rows
    for name in ("hgfa", "dpt", "fpn"):
        assert ("adapter", name, "vg3s", "0.1.0") in rows


def test_without_a_selection_the_app_lists_available_plugins():
    out = _run()
    assert out.returncode == 0, out.stderr
    assert "+vfm=NAME and +adapter=NAME" in out.stdout
    assert "available vfm plugins:" in out.stdout and "example_vit" in out.stdout


def test_unknown_plugin_on_the_command_line():
    out = _run("+vfm=dinov22", "+adapter=hgfa")
    assert out.returncode == 2
    assert "no vfm plugin named 'dinov22'" in out.stderr and "Did you mean" in out.stderr


def test_wrong_override_type_on_the_command_line_names_the_key():
    out = _run("+vfm=vggt", "+adapter=hgfa", "adapter.groups=four")
    assert out.returncode != 0
    assert "full_key: adapter.groups" in out.stderr and "could not be converted to Integer" in out.stderr
