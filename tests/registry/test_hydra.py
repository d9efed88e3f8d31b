"""Hydra composition of every discovered plugin pair, scale presets and override errors."""

from __future__ import annotations

import dataclasses

import pytest
from omegaconf import OmegaConf

from vg3s.registry import PluginError, UnknownPluginError, list_plugins, load_config_class
from vg3s.registry.compose import compose

VFMS = sorted({p.name for p in list_plugins("vfm")})
ADAPTERS = sorted({p.name for p in list_plugins("adapter")})


def _defaults(group: str, name: str) -> dict:
    cls = load_config_class(group, name)
    return {f.name: getattr(cls(), f.name) for f in dataclasses.fields(cls)}


@pytest.mark.parametrize("adapter", ADAPTERS)
@pytest.mark.parametrize("vfm", VFMS)
def test_every_plugin_pair_composes(vfm, adapter):
    cfg = compose([f"+vfm={vfm}", f"+adapter={adapter}"])
    assert cfg.preset.name == "demo"
    for group, name in (("vfm", vfm), ("adapter", adapter)):
        node = OmegaConf.to_container(cfg[group], resolve=True)
        cls = load_config_class(group, name)
        expected = {**_defaults(group, name), **getattr(cls, "presets", {}).get("demo", {})}
        assert node == expected


def test_paper_scale_restores_plugin_defaults():
    cfg = compose(["+vfm=vggt", "+adapter=hgfa", "preset=paper"])
    assert cfg.vfm.variant == "vggt-1b"
    assert list(cfg.adapter.hidden_dims_schedule) == [768, 512, 384, 256]
    assert cfg.preset.name == "paper" and cfg.data.grid.voxel_size == 0.5


def test_command_line_beats_scale_preset():
    cfg = compose(["+vfm=vggt", "+adapter=hgfa", "vfm.variant=small"])
    assert cfg.vfm.variant == "small"
    assert compose(["+vfm=vggt", "+adapter=hgfa"]).vfm.variant == "deep"  # the demo default (N = 12)


def _chain(e: BaseException) -> str:
    """The messages of an exception and its causes (Hydra wraps OmegaConf's error)."""
    out = []
    while e is not None:
        out.append(str(e))
        e = e.__cause__ or e.__context__
    return "\n".join(out)


@pytest.mark.parametrize("override, key", [("adapter.groups=abc", "adapter.groups"),
                                           ("vfm.varaint=tiny", "vfm.varaint")])
def test_bad_override_names_the_full_key(override, key):
    with pytest.raises(Exception) as e:
        compose(["+vfm=vggt", "+adapter=hgfa", override])
    assert f"full_key: {key}" in _chain(e.value)


def test_unknown_plugin_name_suggests():
    with pytest.raises(UnknownPluginError, match="Did you mean 'vggt'"):
        compose(["+vfm=vgtt", "+adapter=hgfa"])


def test_sweep_values_are_checked_one_by_one():
    with pytest.raises(PluginError, match="dinov9"):
        compose(["+vfm=vggt,dinov9", "+adapter=hgfa"])
