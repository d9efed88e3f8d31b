"""A failed conformance check says which check, what it fed the plugin, what it expected and what came back;
the Adapter base class checks incoming tokens against its spec before ``forward``."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from vg3s.errors import ContractError
from vg3s.interfaces import VFM, Adapter, FeaturePyramid, PyramidSpec, VFMTokens
from vg3s.testing import ConformanceError, check_adapter, check_dataset, check_vfm, random_tokens, small_spec

SPEC = small_spec(num_layers=4, dim=8, grid=(2, 4))


class Linear(Adapter):
    """Mean of the layers through one nn.Linear, at one level; no input checks of its own."""

    def __init__(self, spec, out_dim):
        super().__init__(spec, out_dim)
        self.proj = nn.Linear(spec.token_dims[0], out_dim)

    @property
    def pyramid(self):
        return PyramidSpec((float(self.in_spec.strides[0]),), self.out_dim)

    def forward(self, tokens):
        x = self.proj(torch.stack(tokens.layers).mean(0))  # [B, S, L, D]
        h, w = tokens.grids[0]
        return FeaturePyramid([x.transpose(-1, -2).unflatten(-1, (h, w))], list(self.pyramid.strides))


def test_the_base_class_checks_tokens_before_forward():
    adapter = Linear(SPEC, 4)
    assert len(adapter(random_tokens(SPEC)).levels) == 1
    wrong = dataclasses.replace(SPEC, token_dims=(8, 8, 9, 8))
    with pytest.raises(ContractError, match=r"Linear: layer 2 has width 9, expected 8: it was built for 4 layers"):
        adapter(random_tokens(wrong))
    fewer = dataclasses.replace(SPEC, num_layers=3, token_dims=(8,) * 3, grids=((2, 4),) * 3, strides=(14,) * 3)
    with pytest.raises(ContractError, match="3 token layers, expected 4"):
        adapter(random_tokens(fewer))
    with pytest.raises(ContractError, match=r"layer 0 has grid \(3, 4\), expected \(2, 4\)"):
        adapter(random_tokens(dataclasses.replace(SPEC, grids=((3, 4),) * 4)))
    with pytest.raises(ContractError, match="takes vg3s.interfaces.VFMTokens, got list"):
        adapter([torch.zeros(1)])
    check_adapter(Linear, spec=SPEC, out_dim=4)  # so an adapter without checks of its own passes the kit


class Unchecked(Linear):
    """Opts out of the base class's token check: the wrong width fails deep inside F.linear."""

    def check_tokens(self, tokens):
        pass


def test_a_plugin_exception_is_reported_as_the_failure_of_its_check():
    with pytest.raises(ConformanceError) as e:
        check_adapter(Unchecked, spec=SPEC, out_dim=4)
    msg = str(e.value)
    assert msg.startswith("Unchecked: conformance check 'rejects tokens of the wrong width' failed")
    assert "fed:      tokens of 4 layers, dims (9, 9, 9, 9), grids ((2, 4), (2, 4), (2, 4), (2, 4)) to an adapter " \
           "built for tokens of 4 layers, dims (8, 8, 8, 8)" in msg
    assert "expected: a vg3s.errors.ContractError naming the problem" in msg
    assert "got:      it raised RuntimeError: mat1 and mat2 shapes cannot be multiplied" in msg
    assert isinstance(e.value, AssertionError) and isinstance(e.value.__cause__, RuntimeError)


class WrongStrides(Linear):
    def forward(self, tokens):
        out = super().forward(tokens)
        return FeaturePyramid(out.levels, [2.0 * s for s in out.strides])


class Broken(Linear):
    def forward(self, tokens):
        raise KeyError("layer_7")


class Frozen(Linear):
    def __init__(self, spec, out_dim):
        super().__init__(spec, out_dim)
        self.extra = nn.Parameter(torch.zeros(3))  # never used: no gradient


@pytest.mark.parametrize("cls, check, got", [
    (WrongStrides, "returns the declared pyramid", "it raised ContractError: the adapter declared 1 levels with "
                                                   "strides (14.0,)"),
    (Broken, "forward in train mode", "it raised KeyError: 'layer_7'"),
    (Frozen, "every parameter gets a finite gradient", "none or NaN/inf in ['extra']"),
])
def test_each_adapter_check_names_itself(cls, check, got):
    with pytest.raises(ConformanceError) as e:
        check_adapter(cls, spec=SPEC, out_dim=4)
    assert e.value.check == check and got in e.value.got, str(e.value)
    assert e.value.fed and e.value.expected and f"'{check}' failed" in str(e.value)


class TinyVFM(VFM):
    patch_size = 4

    def __init__(self, layers_out: int = 2):
        super().__init__(frozen=True, compute_dtype="float32")
        self.num_layers, self.token_dims, self.layers_out = 2, (8, 8), layers_out
        self.embed = nn.Conv2d(3, 8, 4, 4)
        self.freeze_()

    def forward_tokens(self, images):
        b, _, s, _, h, w = images.shape
        x = self.embed(images[:, -1].flatten(0, 1)).flatten(2).transpose(1, 2).unflatten(0, (b, s))
        grid = (h // 4, w // 4)
        return VFMTokens([x] * self.layers_out, [grid] * self.layers_out, [4] * self.layers_out, (h, w))


def test_vfm_checks_name_themselves():
    check_vfm(TinyVFM)
    with pytest.raises(ConformanceError) as e:
        check_vfm(lambda: TinyVFM(layers_out=3))
    assert e.value.check == "one token layer per num_layers" and e.value.got == "3 layers"
    assert e.value.fed.startswith("images [2, 1, 2, 3, 28, 56] float32") and "2 layers" in e.value.expected


def test_dataset_checks_name_themselves(tmp_path):
    from vg3s.data.configs import to_data_config

    cfg = to_data_config({"name": "synthetic"})
    cfg = dataclasses.replace(type(cfg).conformance_config(tmp_path), image_size=[28, 56])
    batch = check_dataset(cfg)  # the built-in synthetic data passes

    import vg3s.data.builder as builder

    real = builder.build_datasets

    class Shrunk(torch.utils.data.Dataset):
        def __init__(self, ds):
            self.ds, self.labels, self.num_frames = ds, ds.labels, ds.num_frames

        def __len__(self):
            return len(self.ds)

        def set_epoch(self, epoch):
            self.ds.set_epoch(epoch)

        def __getitem__(self, i):
            item = dict(self.ds[i])
            item["images"] = F.interpolate(item["images"].flatten(0, 1), scale_factor=0.5).unflatten(
                0, item["images"].shape[:2])
            return item

    def shrunk(*args, **kwargs):
        return tuple(Shrunk(ds) for ds in real(*args, **kwargs))

    builder.build_datasets = shrunk
    try:
        with pytest.raises(ConformanceError) as e:
            check_dataset(cfg)
    finally:
        builder.build_datasets = real
    assert e.value.check == "images shape and dtype" and "train split" in e.value.fed
    assert e.value.expected.startswith(f"images [1, {batch.images.shape[2]}, 3, 28, 56] float32")
    assert e.value.got.startswith(f"images [1, {batch.images.shape[2]}, 3, 14, 28] float32")
