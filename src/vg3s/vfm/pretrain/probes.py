"""Linear probes of frozen VFM tokens: what a pretraining put into the features, measured on held-out scenes.

Two probes per VFM, both linear on the frozen patch tokens (the concatenation of the four layers the dense
pretraining heads read, :func:`~vg3s.vfm.pretrain.heads.spread_layers` -- DINOv2's "lin. 4" depth-probe
setting), fitted on the first :data:`TRAIN_SCENES` scenes of a probe pool and scored on the rest:

* **depth**: ridge regression of the patch's log mean depth (patches at least half covered by geometry);
  RMSE in metres and AbsRel of ``exp(prediction)``;
* **semantics**: multinomial logistic regression (L-BFGS, L2) of the patch's majority class (16 classes +
  sky); patch accuracy and mIoU over the classes present in the test patches.

The probe pool has its own scene seed :data:`PROBE_SEED`, disjoint from the pretraining pool and from the
occupancy splits (:func:`~vg3s.vfm.pretrain.data.check_disjoint`). Features are standardised with the training
patches' statistics; the regularisation is fixed (no tuning on the test scenes).

``python -m vg3s.vfm.pretrain.probes`` probes every shipped file of the given variant plus a random-init control
per family and prints the markdown table of docs/pretraining.md.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from vg3s.interfaces import VFM
from vg3s.vfm.pretrain.data import SKY_LABEL, PoolSpec, ensure_pool, load_pool
from vg3s.vfm.pretrain.heads import spread_layers

__all__ = ["PROBE_SEED", "TRAIN_SCENES", "probe_spec", "patch_targets", "frozen_features", "depth_probe",
           "semantic_probe", "probe_vfm", "probe_table", "main"]

#: base scene seed of the probe pool (not the pretraining pool's 7_000_000_007, above every occupancy split)
PROBE_SEED = 8_000_000_011
TRAIN_SCENES = 8
_RIDGE = 1e-3  # ridge penalty per training patch on standardised features
_LOGREG_L2 = 1e-4


def probe_spec(num_scenes: int = 12, image_size: tuple[int, int] = (112, 224)) -> PoolSpec:
    """The probe pool: ``num_scenes`` scenes x 1 key frame at the demo setting."""
    return PoolSpec(num_scenes=num_scenes, frames_per_scene=1, seed=PROBE_SEED, image_size=image_size)


def patch_targets(depth: np.ndarray, labels: np.ndarray, patch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-patch targets of ``depth / labels [M, S, H, W]``: ``log mean depth [M, S, P]`` (of the valid pixels),
    ``valid [M, S, P]`` (>= half the pixels hit geometry) and the majority ``label [M, S, P]``."""
    m, s, h, w = depth.shape
    d = depth.reshape(m, s, h // patch, patch, w // patch, patch).transpose(0, 1, 2, 4, 3, 5)
    d = d.reshape(m, s, -1, patch * patch)
    hit = d > 0
    valid = hit.mean(-1) >= 0.5
    mean = np.where(valid, (d * hit).sum(-1) / np.maximum(hit.sum(-1), 1), 1.0)
    lab = labels.reshape(m, s, h // patch, patch, w // patch, patch).transpose(0, 1, 2, 4, 3, 5)
    lab = lab.reshape(m, s, -1, patch * patch).astype(np.int64)
    counts = np.stack([(lab == c).sum(-1) for c in range(SKY_LABEL + 1)], -1)
    return np.log(mean), valid, counts.argmax(-1)


@torch.no_grad()
def frozen_features(vfm: VFM, images: np.ndarray) -> Tensor:
    """``images [M, S, H, W, 3]`` uint8 -> frozen patch features ``[M, S, P, F]`` (four spread layers, float32)."""
    vfm.eval()
    layers = spread_layers(vfm.num_layers)
    out = []
    for sample in images:
        x = torch.from_numpy(sample.astype(np.float32) / 255.0).permute(0, 3, 1, 2)[None, None]  # [1, 1, S, 3, H, W]
        tokens = vfm(x)
        out.append(torch.cat([tokens.layers[j].float() for j in layers], dim=-1)[0])
    return torch.stack(out)


def _standardise(train: Tensor, test: Tensor) -> tuple[Tensor, Tensor]:
    mu, sd = train.mean(0), train.std(0).clamp(min=1e-6)
    return (train - mu) / sd, (test - mu) / sd


def depth_probe(x_tr: Tensor, y_tr: Tensor, x_te: Tensor, y_te: Tensor) -> dict[str, float]:
    """Ridge regression of log depth ``y [N]`` on features ``x [N, F]``: test RMSE (m) and AbsRel."""
    x_tr, x_te = _standardise(x_tr.double(), x_te.double())
    ones_tr, ones_te = torch.ones(len(x_tr), 1, dtype=x_tr.dtype), torch.ones(len(x_te), 1, dtype=x_te.dtype)
    a_tr, a_te = torch.cat([x_tr, ones_tr], 1), torch.cat([x_te, ones_te], 1)
    reg = _RIDGE * len(a_tr) * torch.eye(a_tr.shape[1], dtype=a_tr.dtype)
    reg[-1, -1] = 0.0  # the bias is not penalised
    w = torch.linalg.solve(a_tr.T @ a_tr + reg, a_tr.T @ y_tr.double())
    pred, gt = torch.exp(a_te @ w), torch.exp(y_te.double())
    return {"depth_rmse_m": float(((pred - gt) ** 2).mean().sqrt()),
            "depth_absrel": float(((pred - gt).abs() / gt).mean())}


def semantic_probe(x_tr: Tensor, y_tr: Tensor, x_te: Tensor, y_te: Tensor, num_classes: int,
                   iters: int = 100) -> dict[str, float]:
    """Multinomial logistic regression of labels ``y [N]`` on features ``x [N, F]``: test accuracy and mIoU."""
    x_tr, x_te = _standardise(x_tr.float(), x_te.float())
    w = torch.zeros(x_tr.shape[1], num_classes, requires_grad=True)
    b = torch.zeros(num_classes, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], lr=1.0, max_iter=iters, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        loss = F.cross_entropy(x_tr @ w + b, y_tr) + _LOGREG_L2 * (w**2).sum()
        loss.backward()
        return loss

    torch.manual_seed(0)
    opt.step(closure)
    with torch.no_grad():
        pred = (x_te @ w + b).argmax(1)
    ious = []
    for c in torch.unique(y_te).tolist():
        inter = ((pred == c) & (y_te == c)).sum().item()
        union = ((pred == c) | (y_te == c)).sum().item()
        ious.append(inter / union)
    return {"sem_acc": float((pred == y_te).float().mean()), "sem_miou": float(np.mean(ious))}


def probe_vfm(vfm: VFM, pool: dict[str, np.ndarray], train_scenes: int = TRAIN_SCENES) -> dict[str, float]:
    """Both probes of one frozen VFM on a probe pool (one key frame per scene: samples = scenes)."""
    feats = frozen_features(vfm, pool["images"])  # [M, S, P, F]
    log_d, valid, label = patch_targets(pool["depth"].astype(np.float32), pool["labels"], vfm.patch_size)
    f = feats.shape[-1]
    tr, te = slice(0, train_scenes), slice(train_scenes, None)
    x_tr, x_te = feats[tr].reshape(-1, f), feats[te].reshape(-1, f)
    v_tr, v_te = torch.from_numpy(valid[tr].reshape(-1)), torch.from_numpy(valid[te].reshape(-1))
    d_tr, d_te = torch.from_numpy(log_d[tr].reshape(-1)), torch.from_numpy(log_d[te].reshape(-1))
    out = depth_probe(x_tr[v_tr], d_tr[v_tr], x_te[v_te], d_te[v_te])
    out.update(semantic_probe(x_tr, torch.from_numpy(label[tr].reshape(-1)), x_te,
                              torch.from_numpy(label[te].reshape(-1)), SKY_LABEL + 1))
    return out


def probe_table(rows: Sequence[dict]) -> str:
    """Markdown table of probe results (``row`` = ``{"vfm", "weights", "objective", "labels", **metrics}``)."""
    lines = ["| VFM | weights | objective | labels | depth RMSE (m) | depth AbsRel | sem. acc. | sem. mIoU |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['vfm']} | {r['weights']} | {r['objective']} | {r['labels']} | {r['depth_rmse_m']:.2f} | "
                     f"{r['depth_absrel']:.3f} | {100 * r['sem_acc']:.1f} % | {100 * r['sem_miou']:.1f} % |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Probe every shipped file of ``--variant`` (and ``--include-tiny``) plus random-init controls; print the table."""
    from vg3s import weights as W
    from vg3s.vfm.pretrain.loop import FAMILIES, build_backbone

    p = argparse.ArgumentParser(prog="python -m vg3s.vfm.pretrain.probes", description=__doc__.split("\n")[0])
    p.add_argument("--variant", default="deep")
    p.add_argument("--families", default=",".join(FAMILIES))
    p.add_argument("--scenes", type=int, default=12, help=f"probe scenes (the first {TRAIN_SCENES} fit the probes)")
    p.add_argument("--cache-dir", default="~/.cache/vg3s/pretrain")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.scenes <= TRAIN_SCENES:
        print(f"error: --scenes must exceed the {TRAIN_SCENES} training scenes", file=sys.stderr)
        return 2
    families = [f for f in args.families.split(",") if f]
    rows = []
    for family in families:
        spec = probe_spec(args.scenes)  # 112 x 224: a multiple of both patch sizes (14, 16)
        pool = load_pool(ensure_pool(spec, args.cache_dir, show_progress=False), spec)
        entries = [e for e in W.manifest()["weights"] if e["family"] == family and e["variant"] == args.variant]
        torch.manual_seed(0)  # the random-init control is the same network on every run
        candidates = [("random init", "-", "-", build_backbone(family, args.variant))]
        module, fn = FAMILIES[family].split(":")
        build = getattr(importlib.import_module(module), fn)
        for e in entries:
            vfm = build(variant=args.variant, weights=str(W.WEIGHTS_DIR / e["file"]), compute_dtype="float32")
            candidates.append((e["file"], e["objective"], "yes" if e["labels_used"] else "no", vfm))
        for name, objective, labels, vfm in candidates:
            vfm.requires_grad_(False)
            res = probe_vfm(vfm, pool)
            rows.append({"vfm": f"{family} {args.variant}", "weights": name, "objective": objective, "labels": labels,
                         **res})
            print(f"{family} {name}: " + ", ".join(f"{k} {v:.3f}" for k, v in res.items()), file=sys.stderr)
    print(probe_table(rows))
    return 0 if all(math.isfinite(r["depth_rmse_m"]) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
