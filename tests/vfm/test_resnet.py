"""ResNet VFM: stage shapes / strides, torchvision key layout and checkpoint round trip, training modes."""

from __future__ import annotations

import dataclasses
import logging

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from vg3s.interfaces import ContractError, VFMTokens
from vg3s.vfm.configs import ResNetConfig
from vg3s.vfm.loading import CheckpointError, CheckpointMismatchError, RandomInitWarning
from vg3s.vfm.resnet import VARIANTS, ResNet, build_resnet, load_resnet_weights

# most tests build random-init models on purpose; test_random_init_warns checks the warning itself
pytestmark = pytest.mark.filterwarnings("ignore::vg3s.vfm.loading.RandomInitWarning")

H, W = 64, 128


def _images(b: int = 1, t: int = 2, s: int = 2, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, t, s, 3, H, W, generator=torch.Generator().manual_seed(seed))


def _torchvision_keys(depths: tuple[int, ...], bottleneck: bool, classifier: bool) -> list[str]:
    """State-dict keys of torchvision's ``resnetXX()``, written out from its module structure."""
    def bn(p: str) -> list[str]:
        return [f"{p}.{n}" for n in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")]

    keys = ["conv1.weight", *bn("bn1")]
    for i, depth in enumerate(depths):
        for b in range(depth):
            p = f"layer{i + 1}.{b}"
            for c in range(1, 4 if bottleneck else 3):
                keys += [f"{p}.conv{c}.weight", *bn(f"{p}.bn{c}")]
            if b == 0 and (i > 0 or bottleneck):
                keys += [f"{p}.downsample.0.weight", *bn(f"{p}.downsample.1")]
    return keys + (["fc.weight", "fc.bias"] if classifier else [])


def _randomised(model: ResNet, seed: int = 1) -> dict[str, torch.Tensor]:
    """A state dict with random weights and BN statistics (so loading visibly changes the output)."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for k, v in model.state_dict().items():
        if k.endswith("running_var"):
            sd[k] = 0.5 + torch.rand(v.shape, generator=g)
        elif k.endswith("num_batches_tracked"):
            sd[k] = v.clone()
        else:
            sd[k] = 0.1 * torch.randn(v.shape, generator=g)
    return sd


def _reference_forward(sd: dict[str, torch.Tensor], x: torch.Tensor, depths: tuple[int, ...],
                       bottleneck: bool) -> list[torch.Tensor]:
    """Functional eval-mode ResNet from a torchvision state dict: ``[n, 3, H, W]`` -> four stage maps."""
    def bn(t: torch.Tensor, p: str) -> torch.Tensor:
        return F.batch_norm(t, sd[f"{p}.running_mean"], sd[f"{p}.running_var"], sd[f"{p}.weight"], sd[f"{p}.bias"])

    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    x = F.relu(bn(F.conv2d((x - mean) / std, sd["conv1.weight"], stride=2, padding=3), "bn1"))
    x = F.max_pool2d(x, 3, 2, 1)
    outs = []
    for i, depth in enumerate(depths):
        for b in range(depth):
            p, stride = f"layer{i + 1}.{b}", 2 if (b == 0 and i > 0) else 1
            short = x
            if f"{p}.downsample.0.weight" in sd:
                short = bn(F.conv2d(x, sd[f"{p}.downsample.0.weight"], stride=stride), f"{p}.downsample.1")
            if bottleneck:  # torchvision puts the stride on the 3x3 conv
                y = F.relu(bn(F.conv2d(x, sd[f"{p}.conv1.weight"]), f"{p}.bn1"))
                y = F.relu(bn(F.conv2d(y, sd[f"{p}.conv2.weight"], stride=stride, padding=1), f"{p}.bn2"))
                y = bn(F.conv2d(y, sd[f"{p}.conv3.weight"]), f"{p}.bn3")
            else:
                y = F.relu(bn(F.conv2d(x, sd[f"{p}.conv1.weight"], stride=stride, padding=1), f"{p}.bn1"))
                y = bn(F.conv2d(y, sd[f"{p}.conv2.weight"], padding=1), f"{p}.bn2")
            x = F.relu(y + short)
        outs.append(x)
    return outs


def _assert_close_maps(tokens: VFMTokens, maps: list[torch.Tensor], atol: float) -> None:
    """Token layers ``[B, S, h*w, C]`` equal reference maps ``[B*S, C, h, w]`` (row-major tokens)."""
    for j, (x, ref) in enumerate(zip(tokens.layers, maps, strict=True)):
        b, s = x.shape[:2]
        assert torch.allclose(tokens.grid_maps(j), ref.unflatten(0, (b, s)), atol=atol, rtol=1e-3), j


# --------------------------------------------------------------------------- geometry
def test_tiny_stage_shapes_strides_and_spec() -> None:
    model = build_resnet("tiny", frozen_stages=-1, grad_checkpoint=False)
    tokens = model(_images())
    spec = model.spec((H, W))
    assert tokens.strides == [4, 8, 16, 32] and spec.strides == (4, 8, 16, 32)
    assert tokens.grids == [(16, 32), (8, 16), (4, 8), (2, 4)]
    assert spec.grids == tuple(tokens.grids) and spec.token_dims == (16, 32, 64, 128)
    assert [tuple(x.shape) for x in tokens.layers] == [(1, 2, h * w, c) for (h, w), c in
                                                       zip(tokens.grids, spec.token_dims)]
    assert tokens.spec == spec
    assert all(x.dtype == torch.float32 for x in tokens.layers)


@pytest.mark.parametrize("name, dims", [("resnet18", (64, 128, 256, 512)), ("resnet50", (256, 512, 1024, 2048)),
                                         ("resnet101", (256, 512, 1024, 2048))])
def test_official_variant_widths(name: str, dims: tuple[int, ...]) -> None:
    assert VARIANTS[name].stage_dims == dims


def test_resnet101_parameter_count_and_defaults() -> None:
    cfg = ResNetConfig()
    assert (cfg.variant, cfg.frozen, cfg.compute_dtype, cfg.frozen_stages, cfg.norm_eval) == (
        "resnet101", False, "float32", 1, True)
    model = build_resnet(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name != "_target_"})
    # torchvision resnet101 has 44,549,160 parameters; minus fc (2048 * 1000 + 1000)
    assert sum(p.numel() for p in model.parameters()) == 44_549_160 - 2_049_000
    assert model.spec((864, 1600)).grids == ((216, 400), (108, 200), (54, 100), (27, 50))
    assert model.preferred_image_size((900, 1600)) == (864, 1600)  # GaussianFormer-2's crop


def test_channels_last_gives_the_same_tokens_and_gradients() -> None:
    """``memory_format=channels_last`` lays the conv weights out NHWC and keeps the stage outputs so; the tokens
    and the weight gradients equal the NCHW model's (float rounding); ``auto`` is NCHW on the CPU and becomes
    channels-last when the model follows a CUDA device."""
    images = _images(s=3)
    results = []
    for fmt in ("contiguous", "channels_last"):
        torch.manual_seed(0)
        model = build_resnet("tiny", frozen_stages=-1, grad_checkpoint=False, norm_requires_grad=True,
                             memory_format=fmt)
        tokens = model(images)
        sum((x * torch.linspace(0, 1, x.shape[-1])).sum() for x in tokens.layers).backward()
        cl = model.conv1.weight.is_contiguous(memory_format=torch.channels_last)
        results.append((tokens.layers, [p.grad for p in model.parameters()], cl, model.memory_format))
    (t0, g0, cl0, f0), (t1, g1, cl1, f1) = results
    assert (cl0, f0, cl1, f1) == (False, "contiguous", True, "channels_last")
    assert all(torch.allclose(a, b, rtol=1e-4, atol=1e-5) for a, b in zip(t0, t1, strict=True))
    assert all(torch.allclose(a, b, rtol=1e-3, atol=1e-4) for a, b in zip(g0, g1, strict=True))
    auto = build_resnet("tiny")
    assert auto.memory_format == "contiguous"
    params = list(auto.parameters())
    auto._follow_format(torch.device("cuda"))  # the layout follows the device type; the Parameters stay the same
    assert auto.memory_format == "channels_last" and list(auto.parameters()) == params
    assert all(m.weight.is_contiguous(memory_format=torch.channels_last)
               for m in auto.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size != (1, 1))
    with pytest.raises(ContractError, match="vfm.memory_format must be one of auto, channels_last, contiguous"):
        build_resnet("tiny", memory_format="nhwc")


def test_image_size_not_multiple_of_16_is_rejected() -> None:
    model = build_resnet("tiny")
    with pytest.raises(ContractError, match="multiple of the patch size 16.*64x128"):
        model(torch.rand(1, 1, 1, 3, 70, 120))


def test_demo_size_gives_ceil_grids() -> None:
    model = build_resnet("tiny").eval()
    tokens = model(torch.rand(1, 1, 2, 3, 112, 224))
    assert tokens.grids == [(28, 56), (14, 28), (7, 14), (4, 7)] == list(model.spec((112, 224)).grids)


# --------------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("name, bottleneck", [("tiny", False), ("resnet50", True)])
def test_state_dict_keys_match_torchvision(name: str, bottleneck: bool) -> None:
    model = ResNet(name)
    assert list(model.state_dict()) == _torchvision_keys(VARIANTS[name].depths, bottleneck, classifier=False)


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_checkpoint_round_trip_drops_fc_and_matches_reference(tmp_path, caplog, suffix: str) -> None:
    model = build_resnet("tiny", norm_eval=True)
    sd = _randomised(model)
    sd["fc.weight"], sd["fc.bias"] = torch.randn(1000, 128), torch.randn(1000)
    assert list(sd) == _torchvision_keys(VARIANTS["tiny"].depths, False, classifier=True)
    path = tmp_path / f"resnet_tiny{suffix}"
    if suffix == ".pt":
        torch.save(sd, path)
    else:
        save_file(sd, str(path))
    with caplog.at_level(logging.INFO, logger="vg3s.vfm.resnet"):
        loaded = build_resnet("tiny", weights=str(path)).eval()
    assert "dropped 2 classifier tensors (fc.*)" in caplog.text
    for k, v in loaded.state_dict().items():
        assert torch.equal(v, sd[k]), k
    images = _images()
    want = _reference_forward(sd, images[:, -1].flatten(0, 1), VARIANTS["tiny"].depths, bottleneck=False)
    _assert_close_maps(loaded(images), want, atol=1e-5)


def test_bottleneck_forward_matches_reference(tmp_path) -> None:
    model = ResNet("resnet50").eval()
    sd = _randomised(model, seed=3)
    path = tmp_path / "r50.pth"
    torch.save({"state_dict": {f"module.{k}": v for k, v in sd.items() if "num_batches" not in k}}, path)
    assert sum(k.endswith("num_batches_tracked") for k in sd) == 53  # absent from the file, like old torchvision
    assert load_resnet_weights(model, path) == {}
    images = torch.rand(1, 1, 1, 3, 64, 64)
    want = _reference_forward(sd, images[:, -1].flatten(0, 1), VARIANTS["resnet50"].depths, bottleneck=True)
    _assert_close_maps(model(images), want, atol=1e-4)


def test_checkpoint_mismatches_are_listed(tmp_path) -> None:
    sd = ResNet("tiny").state_dict()
    del sd["layer2.0.conv1.weight"]
    sd["layer9.extra"] = torch.zeros(1)
    sd["conv1.weight"] = torch.zeros(16, 3, 3, 3)
    path = tmp_path / "bad.pt"
    torch.save(sd, path)
    with pytest.raises(CheckpointMismatchError) as err:
        build_resnet("tiny", weights=str(path))
    assert err.value.missing == ["layer2.0.conv1.weight"] and err.value.unexpected == ["layer9.extra"]
    assert err.value.mismatched == [("conv1.weight", (16, 3, 3, 3), (16, 3, 7, 7))]
    # a checkpoint of another depth names the variant
    torch.save(ResNet("tiny").state_dict(), path)
    with pytest.raises(CheckpointMismatchError, match="variant 'resnet18'"):
        build_resnet("resnet18", weights=str(path))


def test_missing_corrupt_and_pickled_checkpoints(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        build_resnet("tiny", weights=str(tmp_path / "nope.pth"))
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="could not read checkpoint"):
        build_resnet("tiny", weights=str(corrupt))
    # arbitrary pickled objects are refused by weights_only loading
    pickled = tmp_path / "code.pt"
    torch.save({"conv1.weight": ValueError("not a tensor")}, pickled)
    with pytest.raises(CheckpointError, match="refusing to load .*code.pt.*ValueError"):
        build_resnet("tiny", weights=str(pickled))


@pytest.mark.filterwarnings("default")
def test_random_init_warns() -> None:
    with pytest.warns(RandomInitWarning, match="ResNet variant 'tiny' is RANDOMLY INITIALISED"):
        build_resnet("tiny")


# --------------------------------------------------------------------------- training modes
def _backward(model: ResNet, images: torch.Tensor) -> None:
    tokens = model(images)
    sum(x.square().mean() for x in tokens.layers).backward()


def test_reference_defaults_freeze_stem_stage1_and_bn() -> None:
    model = build_resnet("tiny").train()  # frozen_stages=1, norm_eval, frozen BN affine
    assert not any(p.requires_grad for m in (model.conv1, model.bn1, model.layer1) for p in m.parameters())
    assert not any(p.requires_grad for n, p in model.named_parameters() if ".bn" in n or "downsample.1" in n)
    assert model.training and not any(m.training for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))
    stats = {k: v.clone() for k, v in model.state_dict().items() if "running" in k}
    _backward(model, _images())
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in stats.items())
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    assert {n.split(".")[0] for n, _ in trainable} == {"layer2", "layer3", "layer4"}
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for _, p in trainable)
    assert all(p.grad is None for p in model.parameters() if not p.requires_grad)


def test_fully_trainable_updates_bn_stats_and_grads_reach_every_parameter() -> None:
    model = build_resnet("tiny", frozen_stages=-1, norm_eval=False, norm_requires_grad=True,
                         grad_checkpoint=False).train()
    assert all(p.requires_grad for p in model.parameters())
    before = model.layer1[0].bn1.running_mean.clone()
    _backward(model, _images())
    assert not torch.equal(before, model.layer1[0].bn1.running_mean)
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())


def test_frozen_stages_zero_keeps_stem_in_eval_and_trains_layer1() -> None:
    model = build_resnet("tiny", frozen_stages=0, norm_eval=False, norm_requires_grad=True).train()
    assert not model.bn1.training and model.layer1[0].bn1.training
    assert not model.conv1.weight.requires_grad and model.layer1[0].conv1.weight.requires_grad


def test_grad_checkpoint_gives_identical_gradients() -> None:
    grads = []
    for cp in (False, True):
        torch.manual_seed(0)
        model = build_resnet("tiny", grad_checkpoint=cp).train()
        _backward(model, _images())
        grads.append([p.grad for p in model.parameters() if p.requires_grad])
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(*grads))


def test_frozen_true_uses_base_contract() -> None:
    model = build_resnet("tiny", frozen=True).train()
    assert not model.training and not any(p.requires_grad for p in model.parameters())
    tokens = model(_images())
    assert all(x.grad_fn is None for x in tokens.layers)


def test_bfloat16_compute_stays_close() -> None:
    torch.manual_seed(0)
    fp32 = build_resnet("tiny").eval()
    bf16 = build_resnet("tiny", compute_dtype="bfloat16").eval()
    bf16.load_state_dict(fp32.state_dict())
    a, b = fp32(_images()).layers[-1], bf16(_images()).layers[-1]
    assert b.dtype == torch.float32
    assert (a - b).norm() / a.norm() < 0.05


@pytest.mark.parametrize("kwargs, match", [({"variant": "resnet9"}, "not a ResNet variant.*resnet101"),
                                           ({"frozen_stages": 5}, "frozen_stages must be in -1..4"),
                                           ({"compute_dtype": "float16"}, "compute_dtype")])
def test_bad_config(kwargs: dict, match: str) -> None:
    with pytest.raises(ContractError, match=match):
        build_resnet(**kwargs)


def test_demo_scale_trains_everything() -> None:
    model = build_resnet(**{**{f.name: getattr(ResNetConfig(), f.name) for f in dataclasses.fields(ResNetConfig)
                               if f.name != "_target_"}, **ResNetConfig.presets["demo"]})
    assert model.variant == "tiny" and all(p.requires_grad for p in model.parameters())


def test_norm_eval_survives_syncbn_conversion() -> None:
    model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(build_resnet("tiny")).train()
    norms = [m for m in model.modules() if isinstance(m, torch.nn.SyncBatchNorm)]
    assert len(norms) == 12 and not any(m.training for m in norms)
