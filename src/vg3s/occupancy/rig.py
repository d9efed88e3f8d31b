"""A synthetic surround camera rig (``lidar2img``) for decoder tests, benchmarks and smoke runs."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["surround_rig"]


def surround_rig(batch: int, num_cams: int, image_size: tuple[int, int], height: float = 1.5,
                 fov_deg: float = 70.0) -> Tensor:
    """``lidar2img [batch, num_cams, 4, 4]`` of ``num_cams`` pinhole cameras evenly spaced in yaw.

    Camera ``s`` sits ``height`` m above the LiDAR origin looking horizontally along yaw ``2 pi s / S``
    (x forward, y left, z up in the LiDAR frame; camera x right, y down, z forward) with a horizontal
    field of view of ``fov_deg`` and the principal point at the image centre.
    """
    h, w = image_size
    f = 0.5 * w / math.tan(math.radians(fov_deg) / 2)
    k = torch.tensor([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
    mats = []
    for s in range(num_cams):
        yaw = 2 * math.pi * s / num_cams
        c, sn = math.cos(yaw), math.sin(yaw)
        forward, right, down = (c, sn, 0.0), (sn, -c, 0.0), (0.0, 0.0, -1.0)
        rot = torch.tensor([right, down, forward])  # rows: camera axes in LiDAR coordinates
        centre = torch.tensor([0.0, 0.0, height])
        m = torch.eye(4)
        m[:3, :3] = k @ rot
        m[:3, 3] = -(k @ rot @ centre)
        mats.append(m)
    return torch.stack(mats)[None].repeat(batch, 1, 1, 1)
