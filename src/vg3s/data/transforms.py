"""Image transforms with the matching ``lidar2img`` updates, and seeded photometric distortion.

Resize / crop follows the reference's test-time "crop" mode (GaussianFormer ``ResizeCropFlipImage``
with VGGT-style width-first sizing): scale the image so it covers the target (width first, height when
the aspect ratio needs it), crop the surplus rows from the **top** (the sky) and surplus columns
symmetrically. The image-space affine ``ida`` is folded into the projection as
``lidar2img <- ida @ lidar2img``; a horizontal flip is ``u -> W - u``. Photometric distortion follows
``PhotoMetricDistortionMultiViewImage`` (mmdet order: brightness, contrast before or after, saturation,
hue; each with probability 0.5; independent per camera) without its random channel swap, which would
break colour semantics. Normalisation is the VFM's job.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.colors import hsv_to_rgb, rgb_to_hsv
from PIL import Image

from .config import DataError

__all__ = ["ResizeCrop", "resize_crop_for", "flip_matrix", "photometric_distortion"]


@dataclass(frozen=True)
class ResizeCrop:
    """Resize ``native -> resized`` then crop ``[top:top + H, left:left + W]`` (all ``(H, W)`` / pixels)."""

    native: tuple[int, int]
    resized: tuple[int, int]
    top: int
    left: int
    target: tuple[int, int]

    @property
    def matrix(self) -> np.ndarray:
        """``[4, 4]`` image-space affine: ``[u', v'] = [sx u - left, sy v - top]``."""
        m = np.eye(4)
        m[0, 0] = self.resized[1] / self.native[1]
        m[1, 1] = self.resized[0] / self.native[0]
        m[0, 3], m[1, 3] = -self.left, -self.top
        return m

    @property
    def identity(self) -> bool:
        return self.native == self.target

    def apply(self, image: Image.Image) -> np.ndarray:
        """``[H, W, 3]`` uint8 of a PIL image of the native size."""
        if (image.height, image.width) != self.native:
            raise DataError(f"image is {image.height}x{image.width}, expected the native size "
                            f"{self.native[0]}x{self.native[1]}")
        if not self.identity:
            if self.resized != self.native:
                image = image.resize((self.resized[1], self.resized[0]), Image.BILINEAR)
            image = image.crop((self.left, self.top, self.left + self.target[1], self.top + self.target[0]))
        return np.asarray(image, dtype=np.uint8)


def resize_crop_for(native: tuple[int, int], target: tuple[int, int]) -> ResizeCrop:
    """The resize + crop that maps images of ``native (H, W)`` onto ``target (H, W)``."""
    (h, w), (th, tw) = (int(x) for x in native), (int(x) for x in target)
    if min(th, tw) <= 0:
        raise DataError(f"data.image_size must be positive, got {list(target)}")
    s = max(tw / w, th / h)
    rh, rw = max(th, round(h * s)), max(tw, round(w * s))
    return ResizeCrop((h, w), (rh, rw), rh - th, (rw - tw) // 2, (th, tw))


def flip_matrix(width: int) -> np.ndarray:
    """``[4, 4]`` image-space affine of a horizontal flip of an image ``width`` pixels wide: ``u' = W - u``."""
    m = np.eye(4)
    m[0, 0], m[0, 3] = -1.0, float(width)
    return m


def photometric_distortion(image: np.ndarray, rng: np.random.Generator, brightness: float = 32.0 / 255.0,
                           contrast: tuple[float, float] = (0.5, 1.5), saturation: tuple[float, float] = (0.5, 1.5),
                           hue_deg: float = 18.0) -> np.ndarray:
    """Randomly distort one ``[H, W, 3]`` float image in [0, 1] (the reference's ranges); result clipped to [0, 1]."""
    img = image.astype(np.float32, copy=True)
    if rng.random() < 0.5:
        img += rng.uniform(-brightness, brightness)
    contrast_first = rng.random() < 0.5
    if contrast_first and rng.random() < 0.5:
        img *= rng.uniform(*contrast)
    do_sat, sat = rng.random() < 0.5, rng.uniform(*saturation)
    do_hue, hue = rng.random() < 0.5, rng.uniform(-hue_deg, hue_deg) / 360.0
    if do_sat or do_hue:
        hsv = rgb_to_hsv(np.clip(img, 0.0, 1.0))
        if do_sat:
            hsv[..., 1] = np.clip(hsv[..., 1] * sat, 0.0, 1.0)
        if do_hue:
            hsv[..., 0] = (hsv[..., 0] + hue) % 1.0
        img = hsv_to_rgb(hsv).astype(np.float32)
    if not contrast_first and rng.random() < 0.5:
        img *= rng.uniform(*contrast)
    return np.clip(img, 0.0, 1.0)
