"""Small VFM weights pretrained by vg3s on its synthetic world, shipped with the package (torch-free).

``manifest.json`` beside this file lists every shipped file with its family, variant, pretraining
objective, sha256, the exact command and seeds that produced it, the steps and final losses.
They were made with ``python -m vg3s pretrain`` (:mod:`vg3s.vfm.pretrain`; see ``docs/pretraining.md``).

:func:`default_weights` is what a VFM builder asks for the demo default::

    path = default_weights("vggt", "tiny")    # -> ".../vg3s/weights/vggt-tiny-geometry.safetensors" or None

It returns ``None`` when nothing is shipped for that variant (the builder then keeps the random
initialisation and its loud warning) and raises :class:`~vg3s.errors.CheckpointError` when the file is
missing or its hash does not match the manifest.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from vg3s.errors import CheckpointError

__all__ = ["WEIGHTS_DIR", "MANIFEST_NAME", "DEMO", "RANDOM", "CONTROL_OBJECTIVES", "sha256_of", "manifest", "entry",
           "demo_objective", "default_weights"]

WEIGHTS_DIR = Path(__file__).resolve().parent
MANIFEST_NAME = "manifest.json"
#: the ``vfm.weights`` value that asks for the shipped demo weights of the configured variant
DEMO = "demo"
#: objectives that answer another question than the family's own training (the label-supervised 2D control):
#: shipped under their own name, reachable only as ``vfm.weights=demo:<objective>``, never the family's default
CONTROL_OBJECTIVES = ("supervised-2d",)
#: the ``vfm.weights`` value that keeps the random initialisation on purpose (pretraining from scratch, the
#: random-init control of an ablation): no "randomly initialised" warning, unlike ``None``
RANDOM = "random"


def sha256_of(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def manifest(weights_dir: str | Path = WEIGHTS_DIR) -> dict[str, Any]:
    """The parsed ``manifest.json`` (``{"format": 1, "weights": [...]}``); empty when there is none."""
    path = Path(weights_dir) / MANIFEST_NAME
    if not path.is_file():
        return {"format": 1, "weights": []}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path} is not valid JSON ({e}); reinstall vg3s") from e
    if not isinstance(data, dict) or not isinstance(data.get("weights"), list):
        raise CheckpointError(f"{path} has no 'weights' list; reinstall vg3s")
    return data


def entry(family: str, variant: str, weights_dir: str | Path = WEIGHTS_DIR, objective: str | None = None
          ) -> dict[str, Any] | None:
    """The manifest entry of ``family`` / ``variant`` trained with ``objective`` (default: the family's own, i.e. the
    entry not marked ``control``), or ``None``."""
    return next((e for e in manifest(weights_dir)["weights"]
                 if e.get("family") == family and e.get("variant") == variant
                 and (e.get("objective") == objective if objective else not e.get("control", False))), None)


def demo_objective(weights: str | None) -> tuple[bool, str | None]:
    """``("demo", None)`` -> ``(True, None)``; ``"demo:supervised-2d"`` -> ``(True, "supervised-2d")``; else
    ``(False, None)``."""
    if not isinstance(weights, str) or not (weights == DEMO or weights.startswith(DEMO + ":")):
        return False, None
    return True, weights.partition(":")[2] or None


def default_weights(family: str, variant: str, weights_dir: str | Path = WEIGHTS_DIR, verify: bool = True,
                    objective: str | None = None) -> str | None:
    """Path of the shipped weights of ``family`` / ``variant`` (hash-checked; ``objective`` as in :func:`entry`), or
    ``None`` if none are shipped."""
    e = entry(family, variant, weights_dir, objective)
    if e is None:
        return None
    path = Path(weights_dir) / e["file"]
    if not path.is_file():
        raise CheckpointError(f"shipped {family} {variant!r} weights {path} are missing; reinstall vg3s or set "
                                  f"vfm.weights=null for a random initialisation")
    if verify and sha256_of(path) != e["sha256"]:
        raise CheckpointError(f"shipped {family} {variant!r} weights {path} do not match the sha256 in "
                                  f"{MANIFEST_NAME}; the file is damaged or was replaced -- reinstall vg3s")
    return str(path)
