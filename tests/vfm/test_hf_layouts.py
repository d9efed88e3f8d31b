"""The Hugging Face transformers layouts of DINOv2 / DINOv3 load strictly and give transformers' own tokens.

Each transformers model is built from a small config with random weights (no download), saved with
``save_pretrained`` and loaded through ``vfm.weights=FOLDER``; vg3s's layer ``j`` must equal transformers'
``hidden_states[j + 1]`` after its final norm, without the CLS and register tokens (fp32, rel err <= 1e-5).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

import vg3s
from vg3s.vfm.base import IMAGENET_MEAN, IMAGENET_STD
from vg3s.vfm.loading import CheckpointMismatchError

transformers = pytest.importorskip("transformers", reason="the transformers layout tests need `transformers` (dev)")

# (transformers model, its config, vg3s family / variant of the same size, image H x W, final norm attribute); the
# DINOv2 images keep the trained grid: transformers resizes pos_embed without the official +0.1 offset
CASES = {
    "Dinov2Model": ("Dinov2Model", "Dinov2Config",
                    dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536,
                         image_size=518, patch_size=14), "dinov2", "vits14", (518, 518), "layernorm"),
    "Dinov2WithRegistersModel": ("Dinov2WithRegistersModel", "Dinov2WithRegistersConfig",
                                 dict(hidden_size=64, num_hidden_layers=4, num_attention_heads=4, intermediate_size=256,
                                      image_size=224, patch_size=14, num_register_tokens=4),
                                 "dinov2", "tiny", (224, 224), "layernorm"),
    "DINOv3ViTModel": ("DINOv3ViTModel", "DINOv3ViTConfig",
                       dict(hidden_size=64, num_hidden_layers=4, num_attention_heads=4, intermediate_size=256,
                            patch_size=16, num_register_tokens=4, layerscale_value=0.5), "dinov3", "tiny", (64, 96),
                       "norm"),
}


def _hf_model(name: str) -> tuple[torch.nn.Module, str, str, tuple[int, int], str]:
    model_cls, config_cls, kw, family, variant, size, norm = CASES[name]
    torch.manual_seed(0)
    model = getattr(transformers, model_cls)(getattr(transformers, config_cls)(**kw)).eval()
    return model, family, variant, size, norm


def _compare(model: torch.nn.Module, weights: Path, family: str, variant: str, size: tuple[int, int],
             norm: str) -> None:
    vfm = vg3s.create_vfm(family, variant=variant, weights=str(weights), compute_dtype="float32")
    images = torch.rand(1, 1, 1, 3, *size, generator=torch.Generator().manual_seed(1))
    layers = vfm.forward_tokens(images).layers
    pixels = (images[0, 0] - torch.tensor(IMAGENET_MEAN).view(3, 1, 1)) / torch.tensor(IMAGENET_STD).view(3, 1, 1)
    with torch.no_grad():
        hidden = model(pixel_values=pixels, output_hidden_states=True).hidden_states
        prefix = 1 + getattr(model.config, "num_register_tokens", 0)
        assert len(hidden) == len(layers) + 1  # the embeddings, then one per block
        for j, tokens in enumerate(layers):
            ref = getattr(model, norm)(hidden[j + 1])[:, prefix:]
            err = float((tokens[0] - ref).norm() / ref.norm())
            assert err <= 1e-5, (j, err)


@pytest.mark.parametrize("name", [pytest.param("Dinov2Model", marks=pytest.mark.slow),  # ViT-S at 518 px: ~10 s
                                  "Dinov2WithRegistersModel", "DINOv3ViTModel"])
def test_save_pretrained_folder_matches_transformers(name: str, tmp_path: Path) -> None:
    model, family, variant, size, norm = _hf_model(name)
    model.save_pretrained(tmp_path)  # config.json + model.safetensors, with the names the Hub files carry
    _compare(model, tmp_path, family, variant, size, norm)


def test_transformers5_module_names_load_too(tmp_path: Path) -> None:
    """A state dict saved from the module itself (transformers 5 names: q_proj, model.layer.N) loads the same."""
    model, family, variant, size, norm = _hf_model("DINOv3ViTModel")
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    assert any(k.startswith("model.layer.") for k in state)
    save_file(state, tmp_path / "w.safetensors")
    _compare(model, tmp_path / "w.safetensors", family, variant, size, norm)


def test_wrong_variant_is_a_strict_mismatch(tmp_path: Path) -> None:
    model, *_ = _hf_model("Dinov2WithRegistersModel")
    model.save_pretrained(tmp_path)
    with pytest.raises(CheckpointMismatchError, match="shape mismatches"):
        vg3s.create_vfm("dinov2", variant="small", weights=str(tmp_path), compute_dtype="float32")


def test_folder_without_weights(tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(vg3s.errors.CheckpointError, match="model.safetensors"):
        vg3s.create_vfm("dinov2", variant="tiny", weights=str(tmp_path), compute_dtype="float32")
