"""Loading official VFM checkpoints with strict key matching.

Every family declares a :class:`CheckpointLayout`: the prefix its encoder carries in the
official full-model file (``aggregator.`` for VGGT / DGGT / DVGT, none for the DINO backbone
files) and the prefixes of the official modules vg3s does not use (prediction heads), which
are dropped on purpose and counted in the log. Everything else must match the encoder one to
one: :func:`load_weights` raises a :class:`CheckpointMismatchError` listing missing keys,
unexpected keys and shape mismatches, named as in the file, before anything is copied.

Files are read without executing code: ``.pt`` / ``.pth`` / ``.bin`` / ``.ckpt`` through
``torch.load(weights_only=True)`` (memory-mapped when the file allows it), ``.safetensors``
through safetensors; a file that pickles other Python objects is refused with how to convert it
(:func:`torch_load_weights_only`). A folder is read as a Hugging Face ``save_pretrained`` folder, and the
transformers layouts of DINOv2 / DINOv3 are renamed to the official keys (:mod:`vg3s.vfm.hf_layouts`). Training
wrappers are unwrapped (``{"model": ...}`` as DVGT saves,
``{"state_dict": ...}``) and a DDP ``module.`` prefix is stripped.
"""

from __future__ import annotations

import json
import logging
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import Tensor, nn

from vg3s.errors import CheckpointError
from vg3s.training.checkpoint import torch_load_weights_only
from vg3s.vfm.hf_layouts import is_transformers_layout, to_official

__all__ = [
    "CheckpointLayout",
    "check_strict",
    "diff_state",
    "StateDiff",
    "CheckpointMismatchError",
    "RandomInitWarning",
    "read_state_dict",
    "torch_load_weights_only",
    "select_state",
    "load_weights",
    "warn_random_init",
]

logger = logging.getLogger(__name__)

_TORCH_SUFFIXES = (".pt", ".pth", ".bin", ".ckpt")
_WRAPPER_KEYS = ("model", "state_dict", "module")
_SHOW = 12  # keys listed per category in a mismatch error


class CheckpointMismatchError(CheckpointError):
    """Keys or shapes of a checkpoint do not match the module (strict loading)."""

    def __init__(self, msg: str, missing: list[str], unexpected: list[str],
                 mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]]) -> None:
        super().__init__(msg)
        self.missing, self.unexpected, self.mismatched = missing, unexpected, mismatched


class RandomInitWarning(UserWarning):
    """A VFM was built without weights: its tokens are random features."""


@dataclass(frozen=True)
class CheckpointLayout:
    """How an official checkpoint maps onto a VFM encoder.

    Attributes:
        family: name used in messages, e.g. ``"VGGT"``.
        prefix: prefix of the encoder's keys in the official file (stripped); a file without
            any key under it is taken as the encoder alone.
        dropped: prefixes of official modules vg3s does not use (heads); dropped and counted.
        files: the official file names, for error messages.
    """

    family: str
    prefix: str = ""
    dropped: tuple[str, ...] = ()
    files: str = ""


def _unwrap(obj: object, path: Path) -> dict[str, Tensor]:
    while isinstance(obj, Mapping) and not any(isinstance(v, Tensor) for v in obj.values()):
        inner = next((obj[k] for k in _WRAPPER_KEYS if isinstance(obj.get(k), Mapping)), None)
        if inner is None:
            break
        obj = inner
    if not isinstance(obj, Mapping) or not obj:
        raise CheckpointError(f"checkpoint {path} holds {type(obj).__name__}, not a state dict of tensors; "
                              f"save the model with torch.save(model.state_dict(), ...)")
    bad = [k for k, v in obj.items() if not isinstance(v, Tensor)]
    if bad:
        raise CheckpointError(f"checkpoint {path} has non-tensor entries {bad[:5]}; it is not a plain state dict")
    state = dict(obj)
    if all(k.startswith("module.") for k in state):  # saved from a DistributedDataParallel wrapper
        state = {k[len("module."):]: v for k, v in state.items()}
    return state


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """Read a state dict from ``.pt`` / ``.pth`` / ``.bin`` / ``.ckpt`` or ``.safetensors`` without running code.

    Raises:
        FileNotFoundError: the file does not exist.
        CheckpointError: unknown suffix, corrupt / truncated file, pickled objects (refused, with how to
            convert the file), or not a state dict.
    """
    path = Path(path).expanduser()
    if path.is_dir():
        return _read_folder(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file {path} does not exist; fix vfm.weights or unset it")
    suffix = path.suffix.lower()
    if suffix in _TORCH_SUFFIXES:
        obj: object = torch_load_weights_only(path)
    elif suffix == ".safetensors":
        try:
            obj = load_file(str(path), device="cpu")
        except (SafetensorError, OSError, ValueError) as e:
            raise CheckpointError(f"could not read checkpoint {path} ({type(e).__name__}: {e}); the file is corrupt or "
                                  "truncated -- download or copy it again") from e
    else:
        raise CheckpointError(f"checkpoint {path}: unsupported file type {suffix!r}; use one of "
                              f"{', '.join(_TORCH_SUFFIXES)} or .safetensors")
    return _unwrap(obj, path)


#: the weight files of a Hugging Face ``save_pretrained`` folder, in the order they are looked for
_FOLDER_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin")


def _read_folder(folder: Path) -> dict[str, Tensor]:
    """The state dict of a ``save_pretrained`` folder: ``model.safetensors``, its shards (listed by
    ``model.safetensors.index.json``) or ``pytorch_model.bin``."""
    file = next((folder / f for f in _FOLDER_FILES if (folder / f).is_file()), None)
    if file is None:
        raise CheckpointError(f"checkpoint folder {folder} holds none of {', '.join(_FOLDER_FILES)}; point "
                              "vfm.weights at the weights file or at a transformers save_pretrained folder")
    if not file.name.endswith(".index.json"):
        return read_state_dict(file)
    try:
        shards = sorted(set(json.loads(file.read_text())["weight_map"].values()))
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as e:
        raise CheckpointError(f"{file} is not a valid shard index ({type(e).__name__}: {e})") from e
    state: dict[str, Tensor] = {}
    for shard in shards:
        state.update(read_state_dict(folder / shard))
    return state


def select_state(state: Mapping[str, Tensor], layout: CheckpointLayout
                 ) -> tuple[dict[str, Tensor], dict[str, int], dict[str, str]]:
    """Strip ``layout.prefix`` and drop the unused heads.

    Returns:
        ``(encoder_state, dropped, file_names)``: ``dropped`` counts the dropped keys per head prefix and
        ``file_names`` maps every ``encoder_state`` key to its name in the file (for error messages). Keys
        that are neither under the prefix nor dropped stay in ``encoder_state`` under their own name, so
        that strict matching reports them as unexpected.
    """
    p = layout.prefix
    has_prefix = bool(p) and any(k.startswith(p) for k in state)
    kept: dict[str, Tensor] = {}
    names: dict[str, str] = {}
    dropped: dict[str, int] = {}
    for key, value in state.items():
        if has_prefix and key.startswith(p):
            kept[key[len(p):]] = value
            names[key[len(p):]] = key
            continue
        head = next((d for d in layout.dropped if key.startswith(d)), None)
        if head is not None:
            dropped[head] = dropped.get(head, 0) + 1
        else:
            kept[key] = value
            names[key] = key
    return kept, dropped, names


@dataclass
class StateDiff:
    """How a state dict differs from the one a module expects (keys as they are named in the file)."""

    missing: list[str]
    unexpected: list[str]
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]]  # (key, checkpoint shape, model shape)

    def __bool__(self) -> bool:
        return bool(self.missing or self.unexpected or self.mismatched)

    def report(self) -> str:
        """``"\n  3 missing keys: a, b, c"``-style lines for each non-empty list (long lists shortened)."""
        parts = [("missing keys", self.missing), ("unexpected keys", self.unexpected),
                 ("shape mismatches", [f"{k}: checkpoint {a} vs model {b}" for k, a, b in self.mismatched])]
        out = ""
        for what, items in parts:
            if items:
                more = f" (+{len(items) - _SHOW} more)" if len(items) > _SHOW else ""
                out += f"\n  {len(items)} {what}: {', '.join(items[:_SHOW])}{more}"
        return out


def diff_state(expected: Mapping[str, Tensor], state: Mapping[str, Tensor], file_names: Mapping[str, str] | None = None,
               missing_prefix: str = "") -> StateDiff:
    """The keys of ``state`` missing from / unexpected by / shaped unlike ``expected``.

    ``file_names`` maps a ``state`` key to its name in the file; a missing key is shown with ``missing_prefix``
    (the prefix the file's keys carry, e.g. ``aggregator.``), so every key reads as the file names it.
    """
    names = file_names or {}
    return StateDiff([missing_prefix + k for k in expected if k not in state],
                     [names.get(k, k) for k in state if k not in expected],
                     [(names.get(k, k), tuple(state[k].shape), tuple(v.shape)) for k, v in expected.items()
                      if k in state and tuple(state[k].shape) != tuple(v.shape)])


def check_strict(module: nn.Module, state: Mapping[str, Tensor], where: str,
                 file_names: Mapping[str, str] | None = None, missing_prefix: str = "") -> None:
    """Raise a :class:`CheckpointMismatchError` unless ``state`` matches ``module``'s keys and shapes exactly
    (keys named as in the file: :func:`diff_state`)."""
    diff = diff_state(module.state_dict(), state, file_names, missing_prefix)
    if diff:
        msg = (f"{where} does not match the model (strict loading){diff.report()}\n"
               "Pick the variant the checkpoint was trained as (vfm.variant=...) or the matching checkpoint.")
        raise CheckpointMismatchError(msg, diff.missing, diff.unexpected, diff.mismatched)
    names = file_names or {}
    for k, v in state.items():
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise CheckpointError(f"{where}: tensor {names.get(k, k)!r} has NaN/inf values; the file is damaged")


def load_weights(module: nn.Module, path: str | Path, layout: CheckpointLayout, variant: str = "") -> dict[str, int]:
    """Load the official checkpoint at ``path`` into ``module`` strictly; return the dropped-key counts."""
    state = read_state_dict(path)
    if layout.family in ("DINOv2", "DINOv3") and is_transformers_layout(state):
        state = to_official(state, layout.family, module.state_dict())
        logger.info("%s checkpoint %s: read the Hugging Face transformers layout", layout.family, path)
    kept, dropped, names = select_state(state, layout)
    where = f"{layout.family} checkpoint {path}" + (f" for variant {variant!r}" if variant else "")
    stripped = layout.prefix if any(names[k] != k for k in kept) else ""
    check_strict(module, kept, where, names, stripped)
    module.load_state_dict(kept, strict=True)
    n_drop = sum(dropped.values())
    heads = ", ".join(f"{k.rstrip('.')} ({n})" for k, n in dropped.items()) or "none"
    logger.info("%s: loaded %d tensors; dropped %d keys of unused modules on purpose: %s",
                where, len(kept), n_drop, heads)
    return dropped


def warn_random_init(family: str, variant: str, files: str = "") -> None:
    """The loud warning for a VFM built without ``vfm.weights`` (logged and raised as a warning)."""
    hint = f" ({files})" if files else ""
    msg = (f"{family} variant {variant!r} is RANDOMLY INITIALISED: no vfm.weights given, so its tokens carry no "
           f"pretrained geometry. Set vfm.weights=PATH to the official checkpoint{hint} for real results.")
    logger.warning(msg)
    warnings.warn(msg, RandomInitWarning, stacklevel=3)
