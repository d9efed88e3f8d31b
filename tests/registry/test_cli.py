"""The ``python -m vg3s`` command line."""

from __future__ import annotations

import re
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
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "adapter.groups='four': " in out.stderr and "could not be converted to Integer" in out.stderr


def test_every_problem_of_a_command_line_is_reported_at_once():
    """A wrong type, a misspelt key, an unknown key and a broken value rule: one message, no traceback."""
    out = _run("+vfm=vggt", "+adapter=hgfa", "train.lr=abc", "train.epoks=3", "data.nope=1")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "invalid command line (3 problems)" in out.stderr
    assert "train.lr='abc': Value 'abc' of type 'str' could not be converted to Float" in out.stderr
    assert "train.epoks: no such setting in train (TrainConfig); did you mean train.epochs?" in out.stderr
    assert "data.nope: no such setting in data (SyntheticDataConfig)" in out.stderr
    out = _run("+vfm=vggt", "+adapter=hgfa", "train.lr=-1", "seed=0,1", "train.keep_last=0,2", "-m", "--cfg", "job")
    assert out.returncode == 2 and "invalid command line (2 problems)" in out.stderr
    assert "train.lr: must be > 0, got -1.0" in out.stderr and "train.keep_last: must be >= 1" in out.stderr


def test_a_missing_plus_is_one_line_naming_the_fix():
    """The most common mistake: a group without a default chosen without '+' (single run and --multirun)."""
    for args in (["+vfm=vggt", "adapter=hgfa"], ["--multirun", "+vfm=vggt", "adapter=hgfa,dpt", "seed=0,1"]):
        out = _run(*args)
        assert out.returncode == 2 and "Traceback" not in out.stderr and "ConfigCompositionException" not in out.stderr
        assert len(out.stderr.strip().splitlines()) == 1, out.stderr
        fix = "+adapter=hgfa" if "--multirun" not in args else "+adapter=hgfa,dpt"
        assert f"adapter has no default to override, so choosing one takes a '+': {fix}" in out.stderr


def test_group_mistakes_of_a_command_line():
    import pytest

    from vg3s.errors import ConfigError, PluginError
    from vg3s.registry.compose import check_command_line

    def problem(*argv: str) -> str:
        with pytest.raises((ConfigError, PluginError)) as e:
            check_command_line(list(argv))
        return str(e.value)

    assert "vfm=vggt: vfm has no default to override, so choosing one takes a '+': +vfm=vggt" in problem(
        "vfm=vggt", "+adapter=hgfa")
    msg = problem("+vfm=vggt", "+adapter=hgfa", "+data=synthetic")
    assert "+data=synthetic: data has a default (data=synthetic), which only an override without '+' replaces: " \
           "data=synthetic" in msg
    msg = problem("+experiment=table3", "+adapter=dpt")
    assert "adapter is already chosen by +experiment=table3" in msg and ": adapter=dpt" in msg
    msg = problem("+vfm=vggt", "+adaptr=hgfa")
    assert "+adaptr=hgfa: no config group or setting named 'adaptr'; did you mean +adapter=hgfa?" in msg
    assert "did you mean data=synthetic?" in problem("+vfm=vggt", "+adapter=hgfa", "datas=synthetic")
    msg = problem("vfm=vggtt", "+adapter=hgfa")  # a bad name and a missing '+': both, with the close matches
    assert "no vfm plugin named 'vggtt'. Did you mean 'vggt'" in msg and "takes a '+': +vfm=vggtt" in msg
    assert "'++' does not apply to a config group; choose it with data=synthetic" in problem(
        "+vfm=vggt", "+adapter=hgfa", "++data=synthetic")
    assert "+seed=1: seed is a setting already (seed=0), set without '+': seed=1" in problem(
        "+vfm=vggt", "+adapter=hgfa", "+seed=1")
    assert "vfm.variant: no vfm is chosen" in problem("vfm.variant=small")
    assert "several values are a sweep, which runs with --multirun" in problem("+vfm=vggt", "+adapter=hgfa", "seed=0,1")
    check_command_line(["+experiment=table3", "adapter=dpt"])  # the preset's defaults list has an adapter


def test_the_seeds_shorthand():
    import pytest

    from vg3s.errors import ConfigError
    from vg3s.registry.compose import check_command_line, expand_seeds

    assert expand_seeds(["-m", "+experiment=table3", "seeds=3"]) == ["-m", "+experiment=table3", "seed=0,1,2"]
    assert expand_seeds(["+vfm=vggt", "seeds=1"]) == ["+vfm=vggt", "seed=0"]
    check_command_line(["--multirun", "+experiment=table5", "seeds=3", "vfm.variant=small"])
    for argv, message in ((["+experiment=table3", "seeds=3"], "seeds=3 runs 3 jobs (seed=0,1,2), a sweep: add "
                                                              "--multirun"),
                          (["-m", "+experiment=table3", "seeds=0"], "a whole number >= 1"),
                          (["-m", "+experiment=table3", "seeds=2", "seed=4"], "give either seeds=N")):
        with pytest.raises(ConfigError, match=re.escape(message)):
            check_command_line(argv)


def test_a_bad_vfm_variant_and_adapter_value_are_reported_with_the_other_problems():
    """The VFM and adapter configs are schema nodes: their value rules run at composition, all at once."""
    import pytest

    from vg3s.errors import ConfigError
    from vg3s.registry.compose import check_command_line

    with pytest.raises(ConfigError) as e:
        check_command_line(["+vfm=vggt", "+adapter=hgfa", "vfm.variant=tinyy", "adapter.dropout=1.5",
                            "train.lr=-1"])
    problems = e.value.errors
    assert "vfm.variant: unknown variant 'tinyy'. Did you mean 'tiny'? Choose one of: tiny, deep, small, " \
           "vggt-1b" in problems
    assert "adapter.dropout: must be in [0, 1), got 1.5" in problems
    assert any(p.startswith("train.lr: ") for p in problems)


def test_each_vfm_config_lists_the_variants_its_builder_knows():
    import importlib

    from vg3s.registry import list_plugins, load_config_class

    builtin = [p for p in list_plugins("vfm") if p.dist == "vg3s"]
    assert len(builtin) >= 6
    for plugin in builtin:
        cls = load_config_class("vfm", plugin.name)
        module = importlib.import_module(cls._target_.rpartition(".")[0])
        assert cls.variants == tuple(module.VARIANTS), plugin.name
