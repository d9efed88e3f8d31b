"""View-guided deformable aggregation (reference ``DeformableFeatureAggregation``, Sparse4D style).

Each Gaussian spawns ``P = 7 + n`` key points: the fixed offsets ``[0, +-0.45 e_x, +-0.45 e_y, +-0.45 e_z]``
plus ``n`` learned ones ``(sigmoid(fc(f)) - 0.5) * 6``, all scaled by the Gaussian's scales, rotated by
``R^T`` (``R = R(q)``, as the reference does) and moved to its mean. Every key point is projected into every
camera with ``lidar2img``, normalised by the image ``(W, H)``; it is *valid* in a camera when
``depth > 1e-5`` and ``0 < u, v < 1``. Attention weights ``weights_fc(f + anchor_embed + camera_embed)`` of
shape ``[cameras, levels, points, groups]`` get a softmax over points x cameras x levels per group with
invalid (and, in training, attention-dropped) entries excluded; a Gaussian with no valid entry gets 0.

Sampling is ``F.grid_sample`` (bilinear, ``align_corners=False``, zero padding), which is what the
reference CUDA kernel computes (it samples at ``uv * (w, h) - 0.5`` and reads zeros outside). Instead of
sampling every camera for every point (``S`` times the work, most of it then masked out) only the valid
(point, camera) pairs are sampled (:func:`vg3s.ops.deform.deformable_sample`: the native kernels of the
device, or one ``grid_sample`` per level), and the masked softmax is a segment softmax over those pairs (no
dense ``[A, S, L, P, G]`` tensor). Gradients reach the features, the attention weights and the sampling
locations (hence the learned key points).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.interfaces import ContractError
from vg3s.ops.deform import deformable_sample

from .anchors import quaternion_to_rotation, safe_sigmoid
from .layers import linear_relu_ln

__all__ = ["KeyPointGenerator", "project_points", "Pairs", "segment_softmax", "aggregate", "DeformableAggregation"]


class KeyPointGenerator(nn.Module):
    """Key points ``[B, A, P, 3]`` of Gaussians (reference ``SparseGaussian3DKeyPointsGenerator``).

    Args:
        dim: feature width ``D``.
        num_learnable: learned points per Gaussian (reference 6).
        fixed_offset: the fixed points' distance in scale units (0.45).
        learnable_scale: range of the learned points (``learnable_fixed_scale`` = 6.0).
    """

    def __init__(self, dim: int, num_learnable: int, fixed_offset: float = 0.45, learnable_scale: float = 6.0) -> None:
        super().__init__()
        eye = torch.eye(3) * fixed_offset
        # reference ``fix_scale`` order: centre, +x, -x, +y, -y, +z, -z (weights_fc's point index follows it)
        fixed = torch.cat([torch.zeros(1, 3), torch.stack([eye, -eye], dim=1).reshape(6, 3)])
        self.register_buffer("fixed", fixed, persistent=False)  # [7, 3]
        self.num_learnable = num_learnable
        self.learnable_scale = learnable_scale
        self.learnable_fc = nn.Linear(dim, num_learnable * 3) if num_learnable > 0 else None

    @property
    def num_points(self) -> int:
        return self.fixed.shape[0] + self.num_learnable

    def forward(self, means: Tensor, scales: Tensor, rotations: Tensor, feature: Tensor) -> Tensor:
        """``means, scales [B, A, 3]``, ``rotations [B, A, 4]``, ``feature [B, A, D]`` -> ``[B, A, P, 3]``."""
        b, a = means.shape[:2]
        offsets = self.fixed.expand(b, a, -1, -1)
        if self.learnable_fc is not None:
            learned = safe_sigmoid(self.learnable_fc(feature).float().view(b, a, self.num_learnable, 3)) - 0.5
            offsets = torch.cat([offsets, learned * self.learnable_scale], dim=2)
        offsets = offsets * scales[:, :, None]
        # rows times R == R^T applied to column vectors (the reference rotates key points by R^T)
        return offsets @ quaternion_to_rotation(rotations) + means[:, :, None]


def project_points(points: Tensor, lidar2img: Tensor, image_size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Project key points into every camera.

    Args:
        points: ``[B, A, P, 3]`` LiDAR-frame metres.
        lidar2img: ``[B, S, 4, 4]``.
        image_size: ``(H, W)`` of the images ``lidar2img`` maps to.

    Returns:
        ``uv [B, S, A, P, 2]`` normalised image coordinates (``u`` along W) and ``valid [B, S, A, P]``
        (``depth > 1e-5`` and ``0 < u, v < 1``).
    """
    h, w = image_size
    rot, trans = lidar2img[:, :, None, :3, :3], lidar2img[:, :, None, :3, 3]  # [B, S, 1, 3, 3], [B, S, 1, 3]
    cam = torch.einsum("bsnij,bnpj->bsnpi", rot, points) + trans[:, :, :, None]  # [B, S, A, P, 3]
    depth = cam[..., 2]
    uv = cam[..., :2] / depth.clamp(min=1e-5)[..., None] / points.new_tensor([float(w), float(h)])
    valid = (depth > 1e-5) & (uv > 0).all(-1) & (uv < 1).all(-1)
    return uv, valid


@dataclass
class Pairs:
    """The valid (key point, camera) pairs, sorted by camera image ``b * S + s``.

    Attributes:
        b, s, a, p: ``[n]`` batch, camera, Gaussian and key-point index of each pair.
        uv: ``[n, 2]`` normalised image coordinates.
    """

    b: Tensor
    s: Tensor
    a: Tensor
    p: Tensor
    uv: Tensor

    @classmethod
    def from_projection(cls, uv: Tensor, valid: Tensor) -> Pairs:
        """From ``uv [B, S, A, P, 2]`` and ``valid [B, S, A, P]`` (as :func:`project_points` returns).

        ``nonzero`` reads the pair count on the host (the one synchronisation of the sampling on CUDA: the
        number of pairs is data-dependent)."""
        bi, si, ai, pi = valid.nonzero(as_tuple=True)
        return cls(bi, si, ai, pi, uv[bi, si, ai, pi])

    def gaussian(self, num_gaussians: int) -> Tensor:
        """``[n]`` flat Gaussian index ``b * A + a`` of each pair."""
        return self.b * num_gaussians + self.a


def segment_softmax(logits: Tensor, keep: Tensor, segment: Tensor, num_segments: int) -> Tensor:
    """Softmax of ``logits [n, L, G]`` over all entries (pairs x levels) sharing a ``segment [n]``, per group.

    Entries with ``keep`` false get weight 0, as does every entry of a (segment, group) with nothing kept
    (the reference's "all invalid -> 0"). Equals a dense softmax over cameras x levels x points with the
    invalid logits set to ``-inf``.
    """
    n, l, g = logits.shape
    seg = segment[:, None, None].expand(n, l, g).reshape(-1, g)
    x = logits.masked_fill(~keep, float("-inf")).reshape(-1, g)
    peak = torch.full((num_segments, g), float("-inf"), device=x.device, dtype=x.dtype)
    peak = peak.scatter_reduce(0, seg, x.detach(), reduce="amax")  # shift only: no gradient needed
    peak = torch.where(torch.isfinite(peak), peak, torch.zeros_like(peak))
    e = torch.exp(x - peak.gather(0, seg))  # 0 where dropped
    total = torch.zeros_like(peak).index_add_(0, segment.repeat_interleave(l), e)
    denom = total.gather(0, seg)
    return (e / torch.where(denom > 0, denom, torch.ones_like(denom))).view(n, l, g)


def aggregate(levels: list[Tensor], pairs: Pairs, weights: Tensor, num_gaussians: int) -> Tensor:
    """``sum_{s, l, p} weights * grid_sample(level l of camera s, uv)`` per Gaussian and group.

    Args:
        levels: ``L`` feature maps ``[B, S, D, h_l, w_l]``; a :class:`vg3s.ops.deform.SamplingLevels`
            converts them once for all calls.
        pairs: the valid pairs (``n``).
        weights: ``[n, L, G]`` attention weights.
        num_gaussians: ``A``.

    Returns:
        ``[B, A, D]``; group ``g`` weights channels ``g * D/G : (g + 1) * D/G``.
    """
    b, s, d = levels[0].shape[:3]
    out = deformable_sample(levels, pairs.b * s + pairs.s, pairs.gaussian(num_gaussians), b * num_gaussians,
                            pairs.uv, weights)
    return out.view(b, num_gaussians, d)


def _rows_by_point(x: Tensor, row: Tensor, levels: int, points: int, groups: int, point: Tensor) -> Tensor:
    """``x [..., L * P * G]`` (``weights_fc``'s (level, point, group) order) read at flat row ``row [n]`` and
    key point ``point [n]`` -> ``[n, L, G]``.

    One ``index_select`` over a (row, point)-major copy: the same values as advanced indexing
    ``x[..., :, p]``, whose backward (an accumulating ``index_put_``) cost ~10x more at the demo size.
    """
    by_point = x.reshape(-1, levels, points, groups).transpose(1, 2).reshape(-1, levels * groups)
    return by_point.index_select(0, row * points + point).view(-1, levels, groups)


class DeformableAggregation(nn.Module):
    """Deformable feature aggregation of one block: ``feature [B, A, D] -> [B, A, D]`` (no residual).

    Args:
        dim: ``D``.
        num_groups: attention groups ``G``.
        num_levels: pyramid levels ``L``.
        num_learnable: learned key points per Gaussian.
        attn_drop: training-time probability of masking an attention weight (reference 0.15; kept weights
            are not rescaled, the masked softmax renormalises them).
        fixed_offset, learnable_scale: key-point geometry (0.45, 6.0).
    """

    def __init__(self, dim: int, num_groups: int, num_levels: int, num_learnable: int, attn_drop: float,
                 fixed_offset: float = 0.45, learnable_scale: float = 6.0) -> None:
        super().__init__()
        self.num_groups, self.num_levels, self.attn_drop = num_groups, num_levels, attn_drop
        self.keypoints = KeyPointGenerator(dim, num_learnable, fixed_offset, learnable_scale)
        self.num_points = self.keypoints.num_points
        self.camera_encoder = linear_relu_ln(dim, 1, 2, 12)
        self.weights_fc = nn.Linear(dim, num_groups * num_levels * self.num_points)
        self.output_proj = nn.Linear(dim, dim)

    def attention_logits(self, feature: Tensor, anchor_embed: Tensor, lidar2img: Tensor, pairs: Pairs) -> Tensor:
        """``weights_fc(f + anchor_embed + camera_embed)`` of each valid pair: ``[n, L, G]``.

        ``weights_fc`` is affine, so it is applied to ``f + anchor_embed`` and to the camera embedding
        separately and the two summed per pair (same values, without an ``[A, S, D]`` tensor).
        """
        b, a = feature.shape[:2]
        s = lidar2img.shape[1]
        lv, pt, gr = self.num_levels, self.num_points, self.num_groups
        cam = self.camera_encoder(lidar2img[:, :, :3].reshape(b, s, 12))  # [B, S, D]
        per_anchor = self.weights_fc(feature + anchor_embed).float()
        per_cam = F.linear(cam, self.weights_fc.weight).float()
        return (_rows_by_point(per_anchor, pairs.gaussian(a), lv, pt, gr, pairs.p)
                + _rows_by_point(per_cam, pairs.b * s + pairs.s, lv, pt, gr, pairs.p))

    def forward(self, feature: Tensor, anchor_embed: Tensor, means: Tensor, scales: Tensor, rotations: Tensor,
                levels: list[Tensor], lidar2img: Tensor, image_size: tuple[int, int]) -> Tensor:
        """Aggregate pyramid features at each Gaussian's key points.

        Args:
            feature, anchor_embed: ``[B, A, D]``.
            means, scales: ``[B, A, 3]`` metres; rotations ``[B, A, 4]``.
            levels: ``L`` maps ``[B, S, D, h, w]``; lidar2img ``[B, S, 4, 4]``; image_size ``(H, W)``.
        """
        if len(levels) != self.num_levels:
            raise ContractError(f"the decoder samples {self.num_levels} pyramid levels but got {len(levels)}; "
                                "set decoder.num_levels to the adapter's level count")
        b, a = feature.shape[:2]
        with torch.autocast(feature.device.type, enabled=False):
            points = self.keypoints(means, scales, rotations, feature.float())
            pairs = Pairs.from_projection(*project_points(points, lidar2img.float(), image_size))
            logits = self.attention_logits(feature.float(), anchor_embed.float(), lidar2img.float(), pairs)
            keep = torch.ones_like(logits, dtype=torch.bool)
            if self.training and self.attn_drop > 0:
                keep = torch.rand_like(logits) > self.attn_drop
            weights = segment_softmax(logits, keep, pairs.gaussian(a), b * a)
            sampled = aggregate(levels, pairs, weights, a)
        return self.output_proj(sampled)
