"""Export a pretrained backbone in its family's official key layout, and ship it with vg3s.

:func:`export_backbone` writes only the encoder (the pretraining heads are dropped) under the
family's official prefix (``aggregator.`` for VGGT, none for DINOv2: the layout of ``model.safetensors``
/ ``dinov2_*_pretrain.pth``), as bf16 safetensors, so ``vfm.weights=PATH`` loads it through the same
strict loader as an official checkpoint (:func:`vg3s.vfm.loading.load_weights`).

:func:`ship` copies an exported file into a weights directory (by default the package's
``vg3s/weights/``) and records it in that directory's ``manifest.json`` with its sha256, the exact
command, the seeds, the synthetic generator's version, the steps, the final losses, the wall time, the date,
the objective and whether it used labels (``labels_used``; ``false`` for the self-supervised objectives).
"""

from __future__ import annotations

import datetime as _dt
import json
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file

from vg3s.data.synthetic import GENERATOR_VERSION
from vg3s.fileio import atomic_path, atomic_write_text
from vg3s.interfaces import VFM
from vg3s.weights import CONTROL_OBJECTIVES, MANIFEST_NAME, WEIGHTS_DIR, sha256_of

__all__ = ["export_backbone", "ship"]

_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": torch.float32}


def export_backbone(vfm: VFM, family: str, path: str | Path, dtype: str = "bf16",
                    metadata: dict[str, str] | None = None) -> Path:
    """Save ``vfm.encoder``'s state dict under the official prefix of ``vfm.layout`` to ``path`` (safetensors)."""
    if dtype not in _DTYPES:
        raise ValueError(f"export dtype must be one of {', '.join(_DTYPES)}, got {dtype!r}")
    prefix = type(vfm).layout.prefix
    state = {prefix + k: v.detach().to(_DTYPES[dtype]).contiguous() for k, v in vfm.encoder.state_dict().items()}
    meta = {"family": family, "variant": str(vfm.variant), "dtype": dtype, **(metadata or {})}
    path = Path(path)
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata=meta)
    return path


def ship(backbone: str | Path, *, family: str, variant: str, objective: str, command: str, seeds: dict[str, Any],
         steps: int, final_losses: dict[str, float], wall_s: float, labels_used: bool,
         weights_dir: str | Path = WEIGHTS_DIR) -> dict:
    """Copy ``backbone`` into ``weights_dir`` as ``<family>-<variant>-<objective>.safetensors`` and record it.

    The manifest entry for ``(family, variant, objective)`` is replaced; returns the new entry. An objective
    other than the family's own (:data:`vg3s.weights.CONTROL_OBJECTIVES`) is marked ``control``: it is shipped
    under its own name and never becomes the family's ``vfm.weights=demo``.
    """
    weights_dir = Path(weights_dir)
    name = f"{family}-{variant}-{objective}.safetensors"
    with atomic_path(weights_dir / name) as tmp:
        shutil.copyfile(backbone, tmp)
        tmp.chmod(0o644)  # package data: readable by everyone (the temporary file is created 0600)
    entry = {"family": family, "variant": variant, "objective": objective, "labels_used": bool(labels_used),
             "control": objective in CONTROL_OBJECTIVES, "file": name,
             "sha256": sha256_of(weights_dir / name), "bytes": (weights_dir / name).stat().st_size,
             "command": command, "seeds": seeds, "generator_version": GENERATOR_VERSION, "steps": int(steps),
             "final_losses": {k: round(float(v), 5) for k, v in final_losses.items()},
             "wall_s": round(float(wall_s), 1), "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d")}
    path = weights_dir / MANIFEST_NAME
    manifest = json.loads(path.read_text()) if path.is_file() else {"format": 1, "weights": []}
    manifest["weights"] = [e for e in manifest["weights"]
                           if (e["family"], e["variant"], e["objective"]) != (family, variant, objective)]
    manifest["weights"].append(entry)
    manifest["weights"].sort(key=lambda e: (e["family"], e["variant"], e["objective"]))
    atomic_write_text(path, json.dumps(manifest, indent=1) + "\n")
    path.chmod(0o644)
    return entry
