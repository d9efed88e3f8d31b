"""Entry-point discovery: fake distributions, unknown / duplicate / broken plugins, lazy imports."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from importlib.metadata import EntryPoint, EntryPoints
from pathlib import Path

import pytest

import vg3s.registry as reg

ROOT = Path(__file__).resolve().parents[2]


def _fake_dist(root: Path, dist: str, module: str, body: str, eps: dict[str, str]) -> None:
    """A ``*.dist-info`` + module on ``root``: what pip would install, without pip."""
    info = root / f"{dist.replace('-', '_')}-0.3.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.3\n")
    lines = ["[vg3s.vfm]"] + [f"{k} = {v}" for k, v in eps.items()]
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n")
    (root / f"{module}.py").write_text(textwrap.dedent(body))


GOOD = """
    from dataclasses import dataclass
    @dataclass
    class Cfg:
        _target_: str = "somewhere.build"
        width: int = 8
"""


@pytest.fixture
def fake_site(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    reg.clear_cache()
    yield tmp_path
    reg.clear_cache()
    for m in [m for m in sys.modules if m.startswith("fakeplug_")]:
        del sys.modules[m]


def test_builtin_entry_points_match_pyproject():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]
    for group in reg.GROUPS:
        installed = {p.name: p.value for p in reg.list_plugins(group) if p.builtin}
        assert installed == declared[f"vg3s.{group}"], "reinstall with `pip install -e .` after editing entry points"


def test_fake_distribution_is_listed_and_loads(fake_site):
    _fake_dist(fake_site, "fake-one", "fakeplug_one", GOOD, {"fakevfm": "fakeplug_one:Cfg"})
    info = reg.get_plugin("vfm", "fakevfm")
    assert (info.dist, info.version, info.value) == ("fake-one", "0.3", "fakeplug_one:Cfg")
    assert "fakeplug_one" not in sys.modules  # listing reads metadata only
    assert reg.load_config_class("vfm", "fakevfm")().width == 8


def test_unknown_name_suggests_close_matches():
    with pytest.raises(reg.UnknownPluginError) as e:
        reg.get_plugin("vfm", "vgtt")
    msg = str(e.value)
    assert "'vggt'" in msg and "Did you mean" in msg and "dinov2" in msg
    assert "vggt" in e.value.close_matches


def test_duplicate_name_names_both_distributions(fake_site, monkeypatch):
    _fake_dist(fake_site / "a", "fake-a", "fakeplug_a", GOOD, {"twin": "fakeplug_a:Cfg"})
    _fake_dist(fake_site / "b", "fake-b", "fakeplug_b", GOOD, {"twin": "fakeplug_b:Cfg"})
    monkeypatch.syspath_prepend(str(fake_site / "a"))
    monkeypatch.syspath_prepend(str(fake_site / "b"))
    with pytest.raises(reg.DuplicatePluginError) as e:
        reg.get_plugin("vfm", "twin")
    assert "fake-a" in str(e.value) and "fake-b" in str(e.value) and "VG3S_PLUGIN_PREFER" in str(e.value)
    statuses = {(i.dist, s) for i, s, _ in reg.check_all() if i.name == "twin"}
    assert statuses == {("fake-a", "duplicate"), ("fake-b", "duplicate")}
    monkeypatch.setenv("VG3S_PLUGIN_PREFER", "vfm.twin=fake-b")
    assert reg.get_plugin("vfm", "twin").dist == "fake-b"
    monkeypatch.setenv("VG3S_PLUGIN_PREFER", "twin=fake-b")
    with pytest.raises(reg.PluginError, match="GROUP.NAME=DISTRIBUTION"):
        reg.get_plugin("vfm", "twin")


def test_broken_plugin_does_not_break_the_listing(fake_site):
    _fake_dist(fake_site, "fake-broken", "fakeplug_broken", "import not_a_real_module_xyz\n",
               {"broken": "fakeplug_broken:Cfg"})
    rows = {i.name: s for i, s, _ in reg.check_all()}
    assert rows["broken"].startswith("broken: ModuleNotFoundError")
    assert rows["vggt"] == "ok" and rows["hgfa"] == "ok"
    with pytest.raises(reg.BrokenPluginError, match="fake-broken 0.3"):
        reg.load_config_class("vfm", "broken")
    assert reg.load_config_class("vfm", "vggt").__name__ == "VGGTConfig"


def test_config_class_must_be_a_dataclass_with_target(fake_site):
    _fake_dist(fake_site, "fake-bad", "fakeplug_bad", "class Cfg:\n    pass\n", {"bad": "fakeplug_bad:Cfg"})
    with pytest.raises(reg.BrokenPluginError, match="not a dataclass"):
        reg.load_config_class("vfm", "bad")


def test_monkeypatched_entry_points(monkeypatch):
    eps = EntryPoints([EntryPoint("only", "vg3s.vfm.configs:VGGTConfig", "vg3s.vfm")])
    monkeypatch.setattr(reg, "entry_points", lambda group: eps.select(group=group))
    assert [(p.name, p.dist) for p in reg.list_plugins("vfm")] == [("only", "<unknown>")]
    assert reg.list_plugins("adapter") == []


def test_disable_autoload_keeps_builtins(fake_site, monkeypatch):
    _fake_dist(fake_site, "fake-one", "fakeplug_one", GOOD, {"fakevfm": "fakeplug_one:Cfg"})
    monkeypatch.setenv("VG3S_DISABLE_PLUGIN_AUTOLOAD", "1")
    names = {p.name for p in reg.list_plugins("vfm")}
    assert "fakevfm" not in names and "vggt" in names


def test_selecting_one_plugin_imports_only_that_plugin():
    code = textwrap.dedent("""
        import sys
        from vg3s.registry import load_config_class, list_plugins
        list_plugins()
        assert not any(m.startswith(("vg3s_example", "vg3s.vfm.", "vg3s.adapters.")) for m in sys.modules)
        load_config_class("vfm", "example_vit")
        assert "vg3s_example.config" in sys.modules
        assert "vg3s_example.model" not in sys.modules and "vg3s.vfm.configs" not in sys.modules
        assert "torch" not in sys.modules
        print("lazy-ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0 and "lazy-ok" in out.stdout, out.stderr
