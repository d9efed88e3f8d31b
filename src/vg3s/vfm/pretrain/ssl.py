"""Self-supervised pretraining of the DINO backbones, with no label of any kind: DINOv2's and DINOv3's objectives.

Written from the facts of facebookresearch/dinov2 @ b8931f7 and facebookresearch/dinov3 @ 6876159
(``dinov2/train/ssl_meta_arch.py``, ``dinov2/loss/{dino_clstoken,ibot_patch,koleo}_loss.py``,
``dinov2/data/{augmentations,collate,masking}.py``, ``dinov2/layers/dino_head.py``, ``dinov3/loss/gram_loss.py``,
``dinov3/train/ssl_meta_arch.py``; summarised in the project's ``reference/ssl-objectives.md``):

* **multi-crop**: 2 global crops (scale 0.32-1) and ``n_l`` local crops (scale 0.05-0.32) per image, bicubic
  RandomResizedCrop, horizontal flip 0.5, colour jitter (0.4, 0.4, 0.2, 0.1) with p 0.8, grayscale p 0.2,
  Gaussian blur (kernel 9, sigma 0.1-2) with the probabilities the official wrapper really applies (0 / 0.9 /
  0.5 for global 1 / global 2 / local: it passes ``1 - p``), solarisation of global 2 with p 0.2;
* **DINO**: student CLS of every crop vs the EMA teacher's CLS of the *other* global crop(s), cross-entropy with
  student temperature 0.1, the mean over the ``2 n_l + 2`` cross-view pairs; the teacher distribution is
  centred (DINOv2's default ``centering``: ``softmax((z - c) / tau_t)``, ``c <- 0.9 c + 0.1 mean z``) or
  Sinkhorn-Knopp normalised (3 iterations; DINOv3 asserts it); the teacher temperature warms up 0.04 -> 0.07;
* **iBOT**: half the global crops get block masks (stratified ratios in 0.1-0.5, rectangles of log-uniform aspect)
  whose patch embeddings the student replaces by its learned ``mask_token``; the student's masked patch tokens are
  trained to predict the teacher's (unmasked) ones at the same positions, with its own centre;
  ``L = (1 / 2B) sum_i mean_{p in M_i} CE``;
* **KoLeo** on the student's final-norm global-crop CLS, ``-mean log(min_j ||x_i - x_j|| + 1e-8)`` of the
  L2-normalised vectors, per crop, summed, weight 0.1;
* **EMA teacher**: a copy of the student (backbone and heads) updated after every optimizer step,
  ``theta_t <- m theta_t + (1 - m) theta_s``; DINOv2: ``m`` cosine 0.992 -> 1; DINOv3: constant 0.994 (0.999 while
  Gram-anchoring);
* **heads**: Linear-GELU-Linear-GELU-Linear to an L2-normalised bottleneck, then a bias-free linear layer to ``K``
  prototypes (weight-normalised in DINOv2, plain in DINOv3), its last layer held fixed for the first 1 % of the
  run (the official first epoch of 100); DINOv2 shares the head between DINO and iBOT (its default config),
  DINOv3 has a separate iBOT head;
* **Gram anchoring** (DINOv3 only): from ``gram_start`` on, a frozen snapshot of the EMA teacher's backbone (the
  "Gram teacher") sees the same geometric crops as the student's global crops without photometric distortion at
  twice the resolution; its final-norm patch tokens, resized bicubically to the student's grid, give one Gram
  matrix of cosine similarities per image, and ``||G_s - G_t||^2 / entries`` (weight 2) pulls the student's
  patch-token Gram matrix towards it.

Scaled for a CPU (all recorded in :class:`SSLRecipe`): crops of 8 x 8 / 4 x 4 patches instead of 16 x 16 /
7 x 7, heads of width 512 / 128 / 2048 prototypes instead of 2048 / 256 / 65536, the run's length instead
of the official epochs for every schedule (warm-ups and Gram start as fractions), the six camera views of
a sample as six images (KoLeo and the centres see ``B * 6`` images). Not reproduced: drop-path and
layer-wise lr decay (both regularise far longer runs), the weight-decay schedule (a constant 0.04, its start)
and the random order of torchvision's colour-jitter steps (a fixed order here). The batch these objectives get
holds the images and nothing else (:attr:`~vg3s.vfm.pretrain.objectives.Objective.batch_keys`).

The settings are :class:`~vg3s.vfm.pretrain.recipe.SSLRecipe`; the crops and masks :mod:`vg3s.vfm.pretrain.views`;
this module the heads, the losses and the objectives.
"""

from __future__ import annotations

import copy
import math
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.interfaces import VFM
from vg3s.vfm.layers import checkpointed_call
from vg3s.vfm.pretrain.objectives import Objective
from vg3s.vfm.pretrain.recipe import DINOV2_RECIPE, DINOV3_RECIPE, SSLRecipe
from vg3s.vfm.pretrain.views import block_masks, multi_crop

__all__ = ["DINOHead", "koleo", "sinkhorn_knopp", "dino_loss", "gram_loss", "vit_tokens", "DINOv2Objective",
           "DINOv3Objective"]


class DINOHead(nn.Module):
    """``[N, D] -> [N, K]``: 3-layer GELU MLP to an L2-normalised bottleneck, then a bias-free prototype layer."""

    def __init__(self, dim: int, prototypes: int, hidden: int, bottleneck: int, weight_norm: bool) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                 nn.Linear(hidden, bottleneck))
        for m in self.mlp:
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
        last = nn.Linear(bottleneck, prototypes, bias=False)
        if weight_norm:  # DINOv2: gain 1, trained; the trunc-normal init above does not reach this layer
            last = nn.utils.parametrizations.weight_norm(last)
            last.parametrizations.weight.original0.data.fill_(1.0)
        else:
            nn.init.trunc_normal_(last.weight, std=0.02)
        self.last_layer = last

    def forward(self, x: Tensor) -> Tensor:
        return self.last_layer(F.normalize(self.mlp(x), dim=-1))


def koleo(x: Tensor) -> Tensor:
    """KoLeo: ``-mean_i log(||x_i - x_nn(i)|| + 1e-8)`` of the L2-normalised rows of ``x [N, D]`` (fp32)."""
    x = F.normalize(x.float(), dim=-1)
    dots = x @ x.T
    dots.fill_diagonal_(-2.0)  # never one's own neighbour (cosines are >= -1)
    nn_idx = dots.argmax(dim=1)
    return -torch.log((x - x[nn_idx]).norm(dim=-1) + 1e-8).mean()


def sinkhorn_knopp(logits: Tensor, temp: float, iters: int = 3) -> Tensor:
    """Sinkhorn-Knopp teacher targets ``[M, K]`` (each row sums to 1) from teacher logits ``[M, K]`` (fp32).

    The official iteration (``Q = exp(z / tau)^T``, ``Q /= sum Q``, then ``iters`` times rows / K and columns / M,
    finally ``* M``) run in the log domain: the same numbers, but no ``exp`` under- or overflow when the logits
    span more than ~80 temperatures (the official code has no max-subtraction).
    """
    log_q = (logits.float() / temp).T  # [K, M]
    k, m = log_q.shape
    log_q = log_q - torch.logsumexp(log_q.flatten(), 0)
    for _ in range(iters):
        log_q = log_q - torch.logsumexp(log_q, dim=1, keepdim=True) - math.log(k)
        log_q = log_q - torch.logsumexp(log_q, dim=0, keepdim=True) - math.log(m)
    return torch.exp(log_q + math.log(m)).T


def dino_loss(student: list[Tensor], teacher: list[Tensor], temp: float) -> Tensor:
    """Mean over the cross-view pairs of ``CE(p_t, z_s)``: ``student`` logits of the 2 global then the local crops
    (``[B, K]`` each), ``teacher`` the probabilities of the 2 global crops; a global crop never meets its own view."""
    terms = []
    for i, z in enumerate(student):
        log_p = F.log_softmax(z.float() / temp, dim=-1)
        terms += [-(p * log_p).sum(-1).mean() for g, p in enumerate(teacher) if i != g]
    return torch.stack(terms).mean()


def gram_loss(student: Tensor, teacher: Tensor) -> Tensor:
    """``MSE(X_s X_s^T, X_t X_t^T)`` per image of L2-normalised patch tokens ``[N, P, D]`` (DINOv3, image level)."""
    s, t = F.normalize(student.float(), dim=-1), F.normalize(teacher.float(), dim=-1)
    return F.mse_loss(s @ s.transpose(1, 2), t @ t.transpose(1, 2))


def vit_tokens(encoder: nn.Module, x: Tensor, masks: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Final-norm CLS ``[N, D]`` and patch tokens ``[N, h*w, D]`` of a DINO ViT on normalised ``x [N, 3, H, W]``,
    the patch embeddings at ``masks [N, h*w]`` replaced by the learned mask token."""
    t, rope = encoder.prepare_tokens(x, masks)
    for blk in encoder.blocks:
        t = checkpointed_call(blk, t, rope, enabled=encoder.grad_checkpointing)
    t = encoder.norm(t)
    return t[:, 0], t[:, encoder.num_prefix:]


def _cosine(start: float, end: float, step: int, total: int) -> float:
    return end + 0.5 * (start - end) * (1 + math.cos(math.pi * min(1.0, step / max(1, total))))


class _DINOObjective(Objective):
    """DINO + iBOT + KoLeo (+ Gram anchoring when ``recipe.gram_weight > 0``); see the module docstring."""

    recipe: ClassVar[SSLRecipe]
    labels_used = False
    batch_keys = ("images",)
    augments = True

    def __init__(self, vfm: VFM, image_size: tuple[int, int], **unused: Any) -> None:
        super().__init__()
        r = self.recipe
        enc = vfm.encoder
        for name in ("cls_token", "mask_token", "blocks", "norm", "prepare_tokens"):
            if not hasattr(enc, name):
                raise TypeError(f"{type(enc).__name__} has no {name!r}: the {self.name} objective trains a DINO ViT "
                                f"(--vfm dinov2 or dinov3)")
        self.patch = int(enc.patch_size)
        self.register_buffer("pixel_mean", vfm.pixel_mean.clone(), persistent=False)
        self.register_buffer("pixel_std", vfm.pixel_std.clone(), persistent=False)

        def head() -> DINOHead:
            return DINOHead(enc.embed_dim, r.prototypes, r.head_hidden, r.head_bottleneck, r.weight_norm_last)

        self.dino_head = head()
        self.ibot_head = head() if r.separate_ibot_head else None
        # the EMA teacher starts as a copy of the student (backbone and heads) and gets no gradient
        self.teacher = nn.ModuleDict({"backbone": copy.deepcopy(enc), "dino_head": copy.deepcopy(self.dino_head)})
        if self.ibot_head is not None:
            self.teacher["ibot_head"] = copy.deepcopy(self.ibot_head)
        self.teacher.requires_grad_(False)
        self.register_buffer("dino_center", torch.zeros(1, r.prototypes))
        self.register_buffer("ibot_center", torch.zeros(1, r.prototypes))
        if r.gram_weight > 0:
            self.gram_teacher = copy.deepcopy(enc).requires_grad_(False)
            self.register_buffer("gram_ready", torch.zeros((), dtype=torch.bool))
        self._rng = np.random.default_rng(0)
        self._teacher_temp = r.teacher_temp[0]
        self._total = 1

    # ------------------------------------------------------------------ schedules
    def _gram_step(self, total: int) -> int:
        return round(self.recipe.gram_start * total)

    def _gram_on(self) -> bool:
        return self.recipe.gram_weight > 0 and bool(self.gram_ready)

    def begin_step(self, step: int, total: int, seed: int) -> None:
        r = self.recipe
        self._rng = np.random.default_rng([seed, step, 2])
        warm = max(1, round(r.teacher_temp_warmup * total))
        lo, hi = r.teacher_temp
        self._teacher_temp = lo + (hi - lo) * min(1.0, step / warm)
        if r.gram_weight > 0 and step >= self._gram_step(total) and not bool(self.gram_ready):
            # the Gram teacher: a frozen snapshot of the EMA teacher's backbone at gram_start
            self.gram_teacher.load_state_dict(self.teacher["backbone"].state_dict())
            self.gram_ready.fill_(True)

    def before_update(self, step: int, total: int) -> None:
        if step < round(self.recipe.freeze_last_layer * total):
            for h in (self.dino_head, self.ibot_head):
                if h is not None:
                    for p in h.last_layer.parameters():
                        p.grad = None  # AdamW skips a parameter without a gradient

    @torch.no_grad()
    def after_update(self, vfm: VFM, step: int, total: int) -> None:
        r = self.recipe
        m = r.gram_momentum if self._gram_on() else _cosine(*r.momentum, step, total)
        pairs = [(self.teacher["backbone"], vfm.encoder), (self.teacher["dino_head"], self.dino_head)]
        if self.ibot_head is not None:
            pairs.append((self.teacher["ibot_head"], self.ibot_head))
        for teacher, student in pairs:
            for pt, ps in zip(teacher.parameters(), student.parameters()):
                pt.mul_(m).add_(ps.detach(), alpha=1 - m)

    # ------------------------------------------------------------------ loss
    def _targets(self, logits: Tensor, center: Tensor) -> Tensor:
        """Teacher probabilities from teacher logits ``[M, K]``; updates the centre (softmax centring)."""
        if self.recipe.sinkhorn:
            return sinkhorn_knopp(logits, self._teacher_temp)
        probs = F.softmax((logits.float() - center) / self._teacher_temp, dim=-1)
        center.mul_(0.9).add_(logits.float().mean(0, keepdim=True), alpha=0.1)
        return probs

    def _norm(self, x: Tensor) -> Tensor:
        return (x - self.pixel_mean) / self.pixel_std

    def forward(self, vfm: VFM, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        r = self.recipe
        images = batch["images"].flatten(0, 1).float()  # [B*S, 3, H, W]: every camera view is an image
        n = images.shape[0]
        crops = multi_crop(images, self.patch, r, self._rng, gram=self._gram_on())
        globals_ = self._norm(torch.cat(crops["global"]))  # [2N, 3, g, g]: crop A of every image, then crop B
        masks = block_masks(2 * n, r.global_patches, self._rng, r)  # [2N, P]
        ibot_head = self.ibot_head if self.ibot_head is not None else self.dino_head
        with torch.no_grad():
            t_cls, t_patch = vit_tokens(self.teacher["backbone"], globals_)
            t_dino = self._targets(self.teacher["dino_head"](t_cls), self.dino_center).chunk(2)
            t_ibot_head = self.teacher["ibot_head"] if self.ibot_head is not None else self.teacher["dino_head"]
            t_ibot = self._targets(t_ibot_head(t_patch[masks]), self.ibot_center)
        s_cls, s_patch = vit_tokens(vfm.encoder, globals_, masks)
        s_local = [vit_tokens(vfm.encoder, self._norm(c))[0] for c in crops["local"]]
        s_logits = [*self.dino_head(s_cls).chunk(2), *(self.dino_head(c) for c in s_local)]
        dino = dino_loss(s_logits, list(t_dino), r.student_temp)
        # iBOT: CE per masked token, averaged per image, summed over the masked images, divided by all 2N images
        ce = -(t_ibot * F.log_softmax(ibot_head(s_patch[masks]).float() / r.student_temp, dim=-1)).sum(-1)
        per_image = torch.zeros(2 * n).index_add_(0, masks.nonzero()[:, 0], ce)
        ibot = (per_image / masks.sum(1).clamp(min=1)).sum() / (2 * n)
        ko = sum(koleo(c) for c in s_cls.chunk(2))
        loss = dino + r.ibot_weight * ibot + r.koleo_weight * ko
        out = {"dino": dino, "ibot": ibot, "koleo": ko}
        if r.gram_weight > 0:
            gram = s_patch.new_zeros(())
            if self._gram_on():
                with torch.no_grad():
                    _, g_patch = vit_tokens(self.gram_teacher, self._norm(torch.cat(crops["gram"])))
                    side = r.gram_upscale * r.global_patches
                    grid = g_patch.transpose(1, 2).reshape(2 * n, -1, side, side)
                    g_patch = F.interpolate(grid, size=(r.global_patches,) * 2, mode="bicubic",
                                            align_corners=False).flatten(2).transpose(1, 2)
                gram = gram_loss(s_patch, g_patch)
            loss = loss + r.gram_weight * gram
            out["gram"] = gram
        with torch.no_grad():  # collapse monitor: entropy of the mean teacher distribution (log K = no collapse)
            mean_p = torch.cat(t_dino).mean(0)
            out["teacher_entropy"] = -(mean_p * torch.log(mean_p + 1e-12)).sum()
        return {"loss": loss, **out}


class DINOv2Objective(_DINOObjective):
    """DINOv2's self-supervised objective (DINO + iBOT + KoLeo, softmax centring, shared head): no labels."""

    name = "dinov2-ssl"
    recipe = DINOV2_RECIPE
    families = ("dinov2",)


class DINOv3Objective(_DINOObjective):
    """DINOv3's: DINOv2's objectives with Sinkhorn-Knopp, a separate iBOT head, plus Gram anchoring: no labels."""

    name = "dinov3-ssl"
    recipe = DINOV3_RECIPE
    families = ("dinov3",)
