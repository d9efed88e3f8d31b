import numpy as np
import pytest
from PIL import Image

from vg3s.data.config import DataError
from vg3s.data.transforms import flip_matrix, photometric_distortion, resize_crop_for


def _dot_image(h, w, u, v):
    img = np.zeros((h, w, 3), dtype=np.uint8)
    img[v - 2:v + 2, u - 2:u + 2] = 255  # a 4 x 4 square centred on the pixel corner (u, v)
    return img


def _centroid(img):
    g = img[..., 0].astype(np.float64)
    ys, xs = np.mgrid[:g.shape[0], :g.shape[1]]
    return np.array([(g * (xs + 0.5)).sum() / g.sum(), (g * (ys + 0.5)).sum() / g.sum()])


@pytest.mark.parametrize("native, target", [((90, 160), (42, 70)), ((90, 160), (56, 84)), ((48, 80), (48, 80))])
def test_resize_crop_moves_content_where_the_matrix_says(native, target):
    u, v = native[1] * 5 // 8, native[0] * 3 // 4  # a point in the lower half (kept by the top crop)
    rc = resize_crop_for(native, target)
    out = rc.apply(Image.fromarray(_dot_image(*native, u, v)))
    assert out.shape == (*target, 3)
    want = (rc.matrix @ np.array([u, v, 1.0, 1.0]))[:2]
    np.testing.assert_allclose(_centroid(out), want, atol=0.35)


def test_crop_mode_is_width_first_and_crops_the_top():
    rc = resize_crop_for((900, 1600), (864, 1600))  # the reference's nuScenes setting
    assert rc.resized == (900, 1600) and rc.top == 36 and rc.left == 0
    rc = resize_crop_for((900, 1600), (294, 518))  # taller than 518 / 1600 allows: cover, crop columns
    assert rc.resized[0] == 294 and rc.resized[1] >= 518 and rc.top == 0
    with pytest.raises(DataError, match="native size"):
        rc.apply(Image.new("RGB", (10, 10)))


def test_flip_matrix_mirrors_pixels():
    img = _dot_image(20, 30, 8, 10)
    flipped = img[:, ::-1]
    want = (flip_matrix(30) @ np.array([8.0, 10.0, 1.0, 1.0]))[:2]
    np.testing.assert_allclose(_centroid(flipped), want, atol=1e-6)


def test_photometric_distortion_seeded_ranges_and_grey_invariance():
    rng_img = np.random.default_rng(0)
    img = rng_img.random((8, 8, 3)).astype(np.float32)
    a = photometric_distortion(img, np.random.default_rng([3, 0, 1]))
    b = photometric_distortion(img, np.random.default_rng([3, 0, 1]))
    np.testing.assert_array_equal(a, b)
    outs = [photometric_distortion(img, np.random.default_rng(i)) for i in range(20)]
    assert sum(not np.allclose(o, img) for o in outs) >= 15
    assert all(o.min() >= 0 and o.max() <= 1 and o.dtype == np.float32 for o in outs)
    # hue and saturation leave grey pixels grey; brightness / contrast keep them grey too
    grey = np.full((4, 4, 3), 0.4, dtype=np.float32)
    for i in range(10):
        g = photometric_distortion(grey, np.random.default_rng(i))
        np.testing.assert_allclose(g[..., 0], g[..., 1], atol=1e-6)
        np.testing.assert_allclose(g[..., 1], g[..., 2], atol=1e-6)
