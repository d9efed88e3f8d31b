"""Gaussian lifter: learnable random anchors plus GaussianFormer-2's distribution-based initializer.

Reference ``GaussianLifterV2`` (``deterministic=False``, ``anchors_per_pixel=1``, ``random_sampling=False``):

1. a depth head predicts per pixel a softmax over ``depth_bins`` bins ``linspace(1, 72)`` m plus one
   "ray empty" bin;
2. each pixel centre ``((i + 0.5) / w * W, (j + 0.5) / h * H)`` at each bin depth ``d`` is lifted with
   ``inverse(lidar2img) @ [u d, v d, d, 1]``;
3. one bin per pixel is drawn by inverse-CDF sampling; pixels whose *argmax* is the empty bin are dropped
   (a sampled empty bin falls back to the last depth bin), as are points outside ``pc_range``;
4. too few points are padded with jittered copies (sigma 0.1 m), then farthest point sampling
   (:func:`vg3s.ops.fps.farthest_point_sampling`) picks the ``num_gaussians - num_random`` anchor positions;
5. the learnable random anchors (xyz uniform in the unit cube) are appended.

Deviation (documented in docs/decoder.md): the reference runs a *separate*, frozen ResNet-101 + SECONDFPN
for the depth head (pre-trained with the pixel loss). Here the head reads the adapter's pyramid: every
level is bilinearly resized to level ``depth_level`` and concatenated (SECONDFPN concatenates its 4 levels
at stride 8), then ``ReLU -> Linear(K D, bins + 1)`` as the reference's ``projection``. Sampling is not
differentiable, so the head is trained by :func:`pixel_distribution_loss` (reference
``PixelDistributionLoss``, weight 1), which :class:`vg3s.occupancy.loss.Criterion` adds to the occupancy loss.

If no pixel survives (e.g. an untrained head putting every argmax on the empty bin), the positions fall
back to uniform random points in ``pc_range``; the reference would divide by zero there.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.data.labels import LabelSpec
from vg3s.interfaces import ContractError, VoxelGrid
from vg3s.ops import checks
from vg3s.ops.fps import farthest_point_sampling

from .anchors import AnchorSpace, default_properties, random_anchors
from .configs import DecoderConfig

__all__ = ["ray_basis", "pixel_rays", "inverse_cdf_sample", "pixel_distribution_target", "binary_cross_entropy",
           "pixel_distribution_loss",
           "DepthHead", "GaussianLifter"]


def ray_basis(lidar2img: Tensor, image_size: tuple[int, int], feat_size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Rays through the feature pixel centres: ``point(d) = dirs * d + origin``.

    The pixel centre ``(i + 0.5) / w * W, (j + 0.5) / h * H`` at depth ``d`` is
    ``inverse(lidar2img) @ [u d, v d, d, 1]`` (reference ``GaussianLifterV2``).

    Args:
        lidar2img: ``[B, S, 4, 4]``.
        image_size: ``(H, W)`` of the images.
        feat_size: ``(h, w)`` of the feature map whose pixel centres are lifted.

    Returns:
        ``dirs [B, S, h, w, 3]`` and ``origin [B, S, 1, 1, 3]``.

    A singular ``lidar2img`` raises a :class:`ContractError` when :mod:`vg3s.ops.checks` runs.
    """
    (hi, wi), (h, w) = image_size, feat_size
    inv, info = torch.linalg.inv_ex(lidar2img.double())  # float64: lidar2img entries are ~1e3
    if checks.enabled() and bool((info != 0).any()):
        bad = (info != 0).nonzero().tolist()
        raise ContractError(f"lidar2img is singular for (sample, camera) {bad}; every camera needs a valid "
                            "projection (check the calibration / the camera order)")
    img2lidar = inv.float()
    dev = lidar2img.device
    u = (torch.arange(w, device=dev, dtype=torch.float32) + 0.5) / w * wi
    v = (torch.arange(h, device=dev, dtype=torch.float32) + 0.5) / h * hi
    uv1 = torch.stack([u[None].expand(h, w), v[:, None].expand(h, w), torch.ones(h, w, device=dev)], -1)
    dirs = torch.einsum("bsij,hwj->bshwi", img2lidar[:, :, :3, :3], uv1)
    return dirs, img2lidar[:, :, None, None, :3, 3]


def pixel_rays(lidar2img: Tensor, image_size: tuple[int, int], feat_size: tuple[int, int], depths: Tensor) -> Tensor:
    """LiDAR-frame points ``[B, S, h, w, K, 3]`` of every feature pixel centre at every depth ``depths [K]``."""
    dirs, origin = ray_basis(lidar2img, image_size, feat_size)
    return dirs[..., None, :] * depths[:, None] + origin[..., None, :]


def inverse_cdf_sample(probs: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """One bin index ``[...]`` per distribution ``probs [..., K]`` by inverse-CDF sampling.

    ``index = searchsorted(cdf, u, right=True)`` with ``u ~ U[0, 1)``, clipped to ``K - 1``
    (reference ``sample_discrete_distribution``).
    """
    eps = torch.finfo(torch.float32).eps
    cdf = (probs / (eps + probs.sum(-1, keepdim=True))).cumsum(-1)
    u = torch.rand(*probs.shape[:-1], 1, device=probs.device, dtype=cdf.dtype, generator=generator)
    return torch.searchsorted(cdf.contiguous(), u, right=True).clamp(max=probs.shape[-1] - 1)[..., 0]


def _inside(points: Tensor, pc_range: tuple[float, ...]) -> Tensor:
    lo, hi = points.new_tensor(pc_range[:3]), points.new_tensor(pc_range[3:])
    return ((points >= lo) & (points < hi)).all(-1)


def pixel_distribution_target(occupancy: Tensor, lidar2img: Tensor, grid: VoxelGrid, image_size: tuple[int, int],
                              feat_size: tuple[int, int], depths: Tensor, labels: LabelSpec) -> Tensor:
    """Multi-hot pixel targets ``[B, S, h, w, K + 1]`` (reference ``pixel_gt``).

    Bin ``k`` is true when the point of the pixel ray at ``depths[k]`` lies in an occupied GT voxel
    (a class of ``labels``: neither empty nor the ignored label, e.g. SurroundOcc's noise 0) inside the grid; the
    last bin is true when no bin is.
    """
    dirs, origin = ray_basis(lidar2img, image_size, feat_size)  # [B, S, h, w, 3], [B, S, 1, 1, 3]
    # one axis at a time ([B, S, h, w, K] each, the values of pixel_rays): a [..., K, 3] tensor and its
    # 4-index gather cost ~3x more at the demo size; flat voxel index ((b X + x) Y + y) Z + z, one gather
    inside, flat = None, None
    for axis in range(3):
        p = dirs[..., axis, None] * depths + origin[..., axis, None]
        ok = (p >= grid.pc_range[axis]) & (p < grid.pc_range[axis + 3])
        # truncation then clamp, as the reference's ``.to(torch.int)`` (only in-range points are kept anyway)
        i = ((p - grid.lower[axis]) / grid.voxel_size).long().clamp_(0, grid.shape[axis] - 1)
        inside = ok if inside is None else inside & ok
        flat = i if flat is None else flat.mul_(grid.shape[axis]).add_(i)
    b = occupancy.shape[0]
    flat += torch.arange(b, device=flat.device).view(b, 1, 1, 1, 1) * math.prod(grid.shape)
    values = occupancy.reshape(-1)[flat]
    hit = (values < labels.empty_label) & (values != labels.ignore_label) & inside
    return torch.cat([hit, ~hit.any(-1, keepdim=True)], dim=-1)


def binary_cross_entropy(probs: Tensor, target: Tensor) -> Tensor:
    """``F.binary_cross_entropy(probs, target.float())`` for a boolean ``target``, mean over all entries.

    With ``t`` in ``{0, 1}`` torch's ``-(t log p + (1 - t) log(1 - p))`` (each log clamped at -100) is
    ``-max(log q, -100)`` with ``q = p`` where ``t`` else ``1 - p``: the same values through vectorised ops,
    where torch's CPU kernel took ~60 ns per entry (a quarter of the demo's loss).
    """
    q = torch.where(target, probs, 1.0 - probs)
    return -torch.log(q).clamp(min=-100.0).mean()


def pixel_distribution_loss(depth_logits: Tensor, occupancy: Tensor, lidar2img: Tensor, grid: VoxelGrid,
                            image_size: tuple[int, int], labels: LabelSpec,
                            depth_range: tuple[float, float] = (1.0, 72.0)) -> Tensor:
    """``BCE(softmax(depth_logits), pixel_distribution_target)`` (reference ``PixelDistributionLoss``,
    ``use_sigmoid=False``), averaged over every pixel and bin.

    Args:
        depth_logits: ``[B, S, h, w, K + 1]`` from :class:`DecoderOutput` (``K`` depth bins + the empty bin).
        occupancy: ``[B, X, Y, Z]`` GT labels on ``grid``; labels: their :class:`~vg3s.data.labels.LabelSpec`.
        lidar2img: ``[B, S, 4, 4]``; image_size ``(H, W)``; depth_range the decoder's ``depth_range``.
    """
    if occupancy.dim() != 4 or occupancy.shape[0] != depth_logits.shape[0] or tuple(occupancy.shape[1:]) != grid.shape:
        raise ContractError(f"pixel_distribution_loss: occupancy must be [{depth_logits.shape[0]}, "
                            f"{', '.join(map(str, grid.shape))}] on the data grid, got {tuple(occupancy.shape)}")
    h, w, k1 = depth_logits.shape[2:]
    depths = torch.linspace(float(depth_range[0]), float(depth_range[1]), k1 - 1, device=depth_logits.device)
    with torch.no_grad():
        target = pixel_distribution_target(occupancy, lidar2img.float(), grid, image_size, (h, w), depths, labels)
    return binary_cross_entropy(depth_logits.float().softmax(-1), target)


class DepthHead(nn.Module):
    """All pyramid levels resized to one level's resolution, concatenated, ``ReLU -> Linear(K D, bins + 1)``.

    Returns logits ``[B, S, h, w, bins + 1]`` at the resolution of level ``level``.
    """

    def __init__(self, dim: int, num_levels: int, level: int, bins: int, detach: bool) -> None:
        super().__init__()
        self.level, self.detach = level, detach
        self.proj = nn.Linear(dim * num_levels, bins + 1)

    def forward(self, levels: list[Tensor]) -> Tensor:
        b, s, _, h, w = levels[self.level].shape
        maps = []
        for x in levels:
            x = x.detach() if self.detach else x
            x = x.flatten(0, 1)
            if tuple(x.shape[-2:]) != (h, w):
                x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
            maps.append(x)
        feat = torch.cat(maps, dim=1).unflatten(0, (b, s)).permute(0, 1, 3, 4, 2)  # [B, S, h, w, K D]
        return self.proj(torch.relu(feat))


class GaussianLifter(nn.Module):
    """Initial anchors ``[B, J, 28]`` (+ depth logits) from the pyramid and the camera geometry.

    Args:
        cfg: decoder config (``num_gaussians``, ``num_random``, ``init``, depth settings).
        space: anchor <-> metric mapping.
        pc_range: metres.
    """

    def __init__(self, cfg: DecoderConfig, space: AnchorSpace, pc_range: tuple[float, ...]) -> None:
        super().__init__()
        self.space, self.pc_range = space, tuple(float(v) for v in pc_range)
        self.num_distribution = cfg.num_distribution
        self.jitter_std = float(cfg.jitter_std)
        self.fps_subsets = int(cfg.fps_subsets)
        num_random = cfg.num_random if cfg.init == "distribution" else cfg.num_gaussians
        self.random_anchors = nn.Parameter(random_anchors(num_random, cfg.num_classes))
        if self.num_distribution > 0:
            self.depth_head = DepthHead(cfg.dim, cfg.num_levels, cfg.depth_level, cfg.depth_bins, cfg.depth_detach)
            lo, hi = cfg.depth_range
            self.register_buffer("depths", torch.linspace(float(lo), float(hi), cfg.depth_bins), persistent=False)
            # scale / rotation / opacity / semantics of the distribution anchors: fixed, as the reference's
            # ``anchor_grad=False``; persistent so a checkpoint reproduces the semantic initialisation
            self.register_buffer("properties", default_properties(self.num_distribution, cfg.num_classes))
        else:
            self.depth_head = None

    def forward(self, levels: list[Tensor], lidar2img: Tensor,
                image_size: tuple[int, int]) -> tuple[Tensor, Tensor | None]:
        """``levels`` ``K x [B, S, D, h, w]`` -> ``(anchor [B, J, 28], depth_logits [B, S, h, w, bins + 1] | None)``.

        Distribution anchors come first, the learnable random ones last (reference order).
        """
        b = levels[0].shape[0]
        learned = self.random_anchors[None].expand(b, -1, -1)
        if self.depth_head is None:
            return learned, None
        logits = self.depth_head(levels)
        with torch.no_grad():
            xyz = self._place(logits.float(), lidar2img.float(), image_size)
        placed = torch.cat([self.space.xyz_logits(xyz), self.properties[None].expand(b, -1, -1)], dim=-1)
        return torch.cat([placed, learned], dim=1), logits

    def _place(self, logits: Tensor, lidar2img: Tensor, image_size: tuple[int, int]) -> Tensor:
        """Sample, filter, pad and FPS the initializer points -> ``[B, J_dist, 3]`` metres."""
        b, _, h, w, k1 = logits.shape
        probs = logits.softmax(-1)
        index = inverse_cdf_sample(probs)  # [B, S, h, w]
        keep = probs.argmax(-1) != k1 - 1  # drop pixels whose most likely bin is "ray empty"
        dirs, origin = ray_basis(lidar2img, image_size, (h, w))
        pts = dirs * self.depths[index.clamp(max=k1 - 2)][..., None] + origin  # a sampled empty bin -> last bin
        keep = keep & _inside(pts, self.pc_range)
        return self._fps([self._pad(pts[i][keep[i]]) for i in range(b)])

    def _pad(self, scan: Tensor) -> Tensor:
        """Pad ``scan [n, 3]`` to >= ``J_dist`` points with jittered copies (reference ``random_sampling=False``)."""
        j = self.num_distribution
        lo, hi = scan.new_tensor(self.pc_range[:3]), scan.new_tensor(self.pc_range[3:])
        if scan.shape[0] == 0:
            return lo + torch.rand(j, 3, device=scan.device) * (hi - lo)
        if scan.shape[0] < j:
            copies = scan.repeat(math.ceil(j / scan.shape[0]) - 1, 1)
            copies = (copies + torch.randn_like(copies) * self.jitter_std).clamp(lo, hi)
            scan = torch.cat([scan, copies])
        return scan

    def _fps(self, clouds: list[Tensor]) -> Tensor:
        """FPS every cloud to ``J_dist`` points (in ``fps_subsets`` random parts of ``J_dist / m`` picks each)."""
        j, m = self.num_distribution, min(self.fps_subsets, self.num_distribution)
        quotas = [j // m + (1 if q < j % m else 0) for q in range(m)]
        parts, picks = [], []
        for cloud in clouds:
            if m > 1:
                cloud = cloud[torch.randperm(cloud.shape[0], device=cloud.device)]
            # part sizes proportional to the quotas (floored), so each part holds at least its quota
            bounds = [cloud.shape[0] * sum(quotas[:q]) // j for q in range(m + 1)]
            parts += [cloud[bounds[q]:bounds[q + 1]] for q in range(m)]
            picks += quotas
        n = max(p.shape[0] for p in parts)
        padded = torch.zeros(len(parts), n, 3, device=parts[0].device)
        for i, p in enumerate(parts):
            padded[i, :p.shape[0]] = p
        counts = torch.tensor([p.shape[0] for p in parts], device=padded.device)
        idx = farthest_point_sampling(padded, counts, max(picks))
        chosen = [padded[i, idx[i, :picks[i]]] for i in range(len(parts))]
        return torch.stack([torch.cat(chosen[c * m:(c + 1) * m]) for c in range(len(clouds))])
