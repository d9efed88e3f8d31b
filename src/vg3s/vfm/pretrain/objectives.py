"""Pretraining objectives with labels: VGGT-style geometry (``vggt``, ``dggt``), DVGT's ego geometry over
frames (``dvgt``) and the label-supervised 2D control (any family). The self-supervised DINOv2 / DINOv3
objectives are in :mod:`vg3s.vfm.pretrain.ssl`.

They take a batch of pretraining samples (see :mod:`vg3s.vfm.pretrain.data`) holding only their
:attr:`Objective.batch_keys`::

    images [B, S, 3, H, W] in [0, 1] ([B, T, S, 3, H, W] for ego-geometry)   depth [B, S, H, W] metres (0 = sky)
    labels [B, S, H, W] 1..17   points [B, S, H, W, 3] metres in the reference camera   pose [B, S, 9]
    valid [B, S, H, W] bool   ego_points [B, S, H, W, 3] metres in the first frame's ego frame   ego_pose [B, T, 7]

and return a dict of scalar losses with the total under ``"loss"``.

:class:`GeometryObjective` follows VGGT's multi-task loss (``training/loss.py`` and
``training/config/*.yaml`` of facebookresearch/vggt): the confidence-weighted regression
``gamma * c * err - alpha * log c`` (gamma 1, alpha 0.2) plus its confidence-weighted gradient
term (``|d/dx (pred - gt)| + |d/dy ...|``, weight ``grad_weight``) for the depth map and the point map
(``err = ||pred - gt||``),
and an L1 camera loss on the translation, quaternion (sign-invariant: ``min(|q - q*|, |q + q*|)``) and
FoV parts of the pose encoding, weighted 5.
Deviations, all because the synthetic rig is metric and fixed in size: targets are divided by a
constant :data:`METRIC_SCALE` instead of VGGT's per-scene mean-distance normalisation (the
occupancy task is metric, and a frozen VFM should keep metric cues), and the gradient term is
single-scale and off by default (``grad_weight=0``): at the demo budget it held the depth regression
back (one-batch overfit, 25 steps: depth MAE 6.3 -> 6.0 m with it, 6.3 -> 5.0 m without).
Heads: :mod:`vg3s.vfm.pretrain.heads`, with VGGT's activations (depth ``exp``, points ``inv_log``,
confidence ``1 + exp``). DGGT is a VGGT fork fine-tuned on driving data with the same geometry heads, so it
trains with the same objective.

:class:`EgoGeometryObjective` is DVGT-1's: ego-frame point maps and ego poses over ``T`` frames.

:class:`Supervised2DObjective` (``supervised-2d``) is a control, not a family's objective: per-pixel
cross-entropy over the 16 classes plus sky. It supervises what each pixel *is* with the very classes the
occupancy is scored on, and nothing about where it is.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.data.nuscenes import SURROUNDOCC_LABELS
from vg3s.interfaces import VFM, VFMTokens
from vg3s.vfm.pretrain.heads import CameraHead, DenseHead

__all__ = ["METRIC_SCALE", "CONF_ALPHA", "CAMERA_WEIGHT", "conf_regression", "SpecialTokenTap", "camera_token_tap",
           "ego_token_tap", "Objective", "pose_l1", "GeometryObjective", "EgoGeometryObjective",
           "Supervised2DObjective"]

#: metres per unit of the regression targets (depth, points, camera translation)
METRIC_SCALE = 10.0
CONF_ALPHA = 0.2
CAMERA_WEIGHT = 5.0
_MAX_LOG = 20.0  # clamp of exp() arguments, keeps early bf16 steps finite


def _expp1(x: Tensor) -> Tensor:
    return 1.0 + torch.exp(x.clamp(max=_MAX_LOG))


def _inv_log(x: Tensor) -> Tensor:
    return torch.sign(x) * torch.expm1(x.abs().clamp(max=_MAX_LOG))


def conf_regression(pred: Tensor, gt: Tensor, conf: Tensor, valid: Tensor, alpha: float = CONF_ALPHA
                    ) -> tuple[Tensor, Tensor]:
    """VGGT's confidence-weighted regression and gradient losses over the valid pixels.

    Args:
        pred / gt: ``[N, H, W, C]`` predictions and targets.
        conf: ``[N, H, W]`` confidences ``> 1``.
        valid: ``[N, H, W]`` bool.

    Returns:
        ``(mean(c * ||pred - gt|| - alpha * log c), mean(c * |grad(pred - gt)|))`` over the valid
        pixels (pixel pairs for the gradient term); zeros when nothing is valid.
    """
    diff = pred - gt
    err = diff.norm(dim=-1)
    m = valid.float()
    n = m.sum().clamp(min=1.0)
    reg = ((conf * err - alpha * torch.log(conf)) * m).sum() / n
    grad = pred.new_zeros(())
    for dim in (1, 2):  # rows, columns
        pair = m.narrow(dim, 1, m.shape[dim] - 1) * m.narrow(dim, 0, m.shape[dim] - 1)
        g = (diff.narrow(dim, 1, diff.shape[dim] - 1) - diff.narrow(dim, 0, diff.shape[dim] - 1)).abs().sum(-1)
        c = conf.narrow(dim, 1, conf.shape[dim] - 1)
        grad = grad + (c * g * pair).sum() / pair.sum().clamp(min=1.0)
    return reg, grad


class SpecialTokenTap:
    """Captures the last layer's special token (position 0 of every image) of an alternating-attention encoder.

    The VFM contract returns patch tokens only (special tokens are dropped inside the aggregator), so this
    reads the outputs of the last block of each named stack through forward hooks and concatenates their
    position-0 tokens in the given order -> ``[B, T, V, sum C]``. VGGT / DGGT: the camera token of
    ``cat(frame, global)``, as VGGT's camera head reads ``tokens_list[-1][:, :, 0]``; DVGT-1: the ego-pose token of
    ``cat(cross_frame, cross_view, intra_view)``, the official concatenation order.

    Args:
        encoder: the aggregator.
        stacks: ``(attribute, kind)`` per block stack, ``kind`` as in :mod:`vg3s.vfm.aggregator`
            (``image`` ``[B*T*V, P, C]``, ``view`` ``[B*T, V*P, C]``, ``time`` ``[B*V, T*P, C]``).
    """

    def __init__(self, encoder: nn.Module, stacks: tuple[tuple[str, str], ...]) -> None:
        missing = [name for name, _ in stacks if not hasattr(encoder, name)]
        if missing:
            raise TypeError(f"{type(encoder).__name__} has no {', '.join(map(repr, missing))}: this objective's "
                            f"pose head needs the matching aggregator (geometry: --vfm vggt or dggt; "
                            f"ego-geometry: --vfm dvgt)")
        self.stacks = stacks
        self._out: dict[str, Tensor] = {}
        self.handles = [getattr(encoder, name)[-1].register_forward_hook(self._hook(name)) for name, _ in stacks]

    def _hook(self, key: str) -> Callable:
        def save(module: nn.Module, args: tuple, output: Tensor) -> None:
            self._out[key] = output
        return save

    def pop(self, batch: int, frames: int, views: int) -> Tensor:
        """The special tokens of the forward that just ran, ``[B, T, V, sum C]``."""
        parts = []
        for name, kind in self.stacks:
            x = self._out.pop(name)
            if kind == "time":
                x = x.reshape(batch, views, frames, -1, x.shape[-1]).transpose(1, 2)
            else:
                x = x.reshape(batch, frames, views, -1, x.shape[-1])
            parts.append(x[:, :, :, 0])
        return torch.cat(parts, dim=-1)

    def remove(self) -> None:
        for h in self.handles:
            h.remove()


def camera_token_tap(encoder: nn.Module) -> SpecialTokenTap:
    """VGGT's camera token ``cat(frame, global)[:, :, 0]`` (``vggt``, ``dggt``)."""
    return SpecialTokenTap(encoder, (("frame_blocks", "image"), ("global_blocks", "view")))


def ego_token_tap(encoder: nn.Module) -> SpecialTokenTap:
    """DVGT-1's ego-pose token ``cat(cross_frame, cross_view, intra_view)[:, :, 0]``."""
    return SpecialTokenTap(encoder, (("cross_frame_blocks", "time"), ("cross_view_blocks", "view"),
                                     ("intra_view_blocks", "image")))


class Objective(nn.Module):
    """A pretraining objective: the heads it trains and what it reads from a batch.

    Attributes:
        name: the ``--objective`` value (also in the weights' file name and manifest).
        labels_used: whether any annotation (depth, points, cameras, ego poses, classes) reaches the loss;
            ``False`` only for the self-supervised objectives, recorded in the manifest.
        batch_keys: the batch entries :func:`vg3s.vfm.pretrain.loop.make_batch` builds for it -- nothing else
            is ever put in its batch.
        frames: key frames per sample (``T``; > 1 only for DVGT's objective).
        augments: the objective draws its own augmentations (multi-crop), so the loop applies no photometric
            distortion.
        families: the VFM families it can train.
    """

    name: ClassVar[str]
    labels_used: ClassVar[bool] = True
    batch_keys: ClassVar[tuple[str, ...]]
    frames: int = 1
    augments: ClassVar[bool] = False
    families: ClassVar[tuple[str, ...]]

    def begin_step(self, step: int, total: int, seed: int) -> None:
        """Called before the forward of step ``step`` (schedules, per-step randomness)."""

    def before_update(self, step: int, total: int) -> None:
        """Called between ``backward`` and the optimizer step (e.g. to hold a layer fixed)."""

    def after_update(self, vfm: VFM, step: int, total: int) -> None:
        """Called after the optimizer step (e.g. the EMA teacher update)."""


def pose_l1(pred: Tensor, gt: Tensor) -> tuple[Tensor, Tensor]:
    """Mean L1 of the translation ``[..., :3]`` and of the quaternion ``[..., 3:7]``, the latter against the
    nearer of ``q`` / ``-q`` (the same rotation: the back camera sits at the sign flip of the ``w >= 0``
    convention)."""
    err = (pred[..., :7] - gt[..., :7]).abs()
    flipped = (pred[..., 3:7] + gt[..., 3:7]).abs().mean(-1)
    return err[..., :3].mean(), torch.minimum(err[..., 3:7].mean(-1), flipped).mean()


def _point_loss(head: nn.Module, tokens: VFMTokens, gt_points: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Confidence-weighted point-map regression (VGGT's ``inv_log`` points, ``1 + exp`` confidence)."""
    out = head(tokens).float().movedim(2, -1)  # [B, S, H, W, 4]
    points = _inv_log(out[..., :3]).flatten(0, 1)
    return conf_regression(points, (gt_points / METRIC_SCALE).flatten(0, 1), _expp1(out[..., 3]).flatten(0, 1),
                           valid.flatten(0, 1))


class GeometryObjective(Objective):
    """Depth + point maps with confidence and cameras, VGGT-style (see the module docstring)."""

    name = "geometry"
    batch_keys = ("images", "depth", "valid", "points", "pose")
    families = ("vggt", "dggt")

    def __init__(self, vfm: VFM, image_size: tuple[int, int], width: int = 128, grad_weight: float = 0.0,
                 **unused: Any) -> None:
        super().__init__()
        spec = vfm.spec(image_size)
        self.grad_weight = float(grad_weight)
        self.tap = camera_token_tap(vfm.encoder)
        self.depth_head = DenseHead(spec, 2, width=width)
        self.point_head = DenseHead(spec, 4, width=width)
        self.camera_head = CameraHead(2 * vfm.encoder.embed_dim)

    def forward(self, vfm: VFM, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        images = batch["images"]
        b, s = images.shape[:2]
        tokens: VFMTokens = vfm(images[:, None])
        cam_tokens = self.tap.pop(b, 1, s)[:, 0].float()
        depth_out = self.depth_head(tokens).float().movedim(2, -1)  # [B, S, H, W, 2]
        pose = self.camera_head(cam_tokens)
        valid = batch["valid"].flatten(0, 1)
        depth_gt = (batch["depth"] / METRIC_SCALE).flatten(0, 1)[..., None]
        depth = torch.exp(depth_out[..., :1].clamp(max=_MAX_LOG)).flatten(0, 1)
        d_reg, d_grad = conf_regression(depth, depth_gt, _expp1(depth_out[..., 1]).flatten(0, 1), valid)
        p_reg, p_grad = _point_loss(self.point_head, tokens, batch["points"], batch["valid"])
        gt_pose = batch["pose"].clone()
        gt_pose[..., :3] = gt_pose[..., :3] / METRIC_SCALE
        cam_t, cam_r = pose_l1(pose, gt_pose)
        cam_fl = (pose[..., 7:] - gt_pose[..., 7:]).abs().mean()
        camera = CAMERA_WEIGHT * (cam_t + cam_r + cam_fl)
        loss = d_reg + p_reg + self.grad_weight * (d_grad + p_grad) + camera
        with torch.no_grad():  # interpretable error: mean absolute depth error in metres on valid pixels
            depth_mae = ((depth - depth_gt).abs()[..., 0] * valid).sum() / valid.sum().clamp(min=1) * METRIC_SCALE
        return {"loss": loss, "depth": d_reg, "point": p_reg, "gradient": d_grad + p_grad, "camera": camera,
                "depth_mae_m": depth_mae}


class EgoGeometryObjective(Objective):
    """DVGT-1's objective over ``T >= 2`` key frames: the last frame's point map in the ego frame of the first
    frame (with confidence) and every frame's ego pose, from ego-pose tokens.

    DVGT-1 (wzzheng/DVGT) has exactly these two heads (``point_head``, ``ego_pose_head``) and decodes the global
    point map in the ego coordinate system; the point target moves with the ego motion, which only the
    cross-frame attention can see, so that attention is trained. The loss is VGGT's confidence-weighted
    regression for the points and L1 on the translation / quaternion (weight :data:`CAMERA_WEIGHT`) for the ego
    poses; the pose head reads the last layer's ego-pose token of every view of a frame, averaged over the views.
    """

    name = "ego-geometry"
    batch_keys = ("images", "valid", "ego_points", "ego_pose")
    families = ("dvgt",)

    def __init__(self, vfm: VFM, image_size: tuple[int, int], width: int = 128, frames: int = 2,
                 **unused: Any) -> None:
        super().__init__()
        if frames < 2:
            raise ValueError(f"the ego-geometry objective trains DVGT's cross-frame attention and needs --window >= 2 "
                             f"key frames per sample, got {frames}")
        self.frames = int(frames)
        self.tap = ego_token_tap(vfm.encoder)
        self.point_head = DenseHead(vfm.spec(image_size), 4, width=width)
        self.pose_head = CameraHead(3 * vfm.encoder.embed_dim)

    def forward(self, vfm: VFM, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        images = batch["images"]  # [B, T, S, 3, H, W]
        b, t, s = images.shape[:3]
        tokens: VFMTokens = vfm(images)
        ego = self.pose_head(self.tap.pop(b, t, s).float().mean(2))[..., :7]  # [B, T, 7]
        gt = batch["ego_pose"].clone()
        gt[..., :3] = gt[..., :3] / METRIC_SCALE
        pose_t, pose_r = pose_l1(ego, gt)
        p_reg, _ = _point_loss(self.point_head, tokens, batch["ego_points"], batch["valid"])
        pose = CAMERA_WEIGHT * (pose_t + pose_r)
        return {"loss": p_reg + pose, "point": p_reg, "ego_pose": pose,
                "ego_t_err_m": pose_t.detach() * METRIC_SCALE}


class Supervised2DObjective(Objective):
    """The label-supervised 2D *control*: per-pixel cross-entropy over the 16 classes + sky; no 3D supervision.

    Not DINOv2's objective (that is :class:`~vg3s.vfm.pretrain.ssl.DINOv2Objective`, which sees no label): it
    answers another question -- do 3D labels beat 2D labels of the very classes the occupancy is scored on --
    and its weights are shipped under their own name, never as a family's demo default.
    """

    name = "supervised-2d"
    batch_keys = ("images", "labels")
    families = ("vggt", "dggt", "dvgt", "dinov2", "dinov3")
    # the synthetic world's labels 1..16 and 17 (sky, nothing hit) -> 0..16
    num_classes = SURROUNDOCC_LABELS.num_logits

    def __init__(self, vfm: VFM, image_size: tuple[int, int], width: int = 128, **unused: Any) -> None:
        super().__init__()
        self.seg_head = DenseHead(vfm.spec(image_size), self.num_classes, width=width)

    def forward(self, vfm: VFM, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        tokens: VFMTokens = vfm(batch["images"][:, None])
        logits = self.seg_head(tokens).float().flatten(0, 1)  # [B*S, C, H, W]
        target = batch["labels"].flatten(0, 1).long() - 1  # label 0 (noise) never renders; -1 is ignored
        ce = F.cross_entropy(logits, target, ignore_index=-1)
        with torch.no_grad():
            acc = (logits.argmax(1) == target).float().mean()
        return {"loss": ce, "semantic": ce, "pixel_acc": acc}
