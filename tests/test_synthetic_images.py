"""Tests of the synthetic images :mod:`matching.synthetic_images`."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from matching.synthetic_images import (
    RasterTexture,
    apply_transform,
    corner_image,
    make_pair,
    make_texture,
    pixel_grid,
    render,
    similarity_transform,
)

#: A real photograph (the bundled sample) for the natural-texture test.
REAL_IMAGE = Path(__file__).resolve().parents[1] / "datasets" / "fountain_sample" / "images" / "0002.jpg"

SHAPE = (96, 128)
EXTENT = (-32.0, -32.0, 160.0, 128.0)


@pytest.fixture(scope="module")
def texture():
    return make_texture(EXTENT, 7)


def bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``image`` at points ``xy (N, 2)`` (our convention), bilinear."""
    return map_coordinates(image, [xy[:, 1], xy[:, 0]], order=1, mode="nearest")


def test_similarity_transform_and_apply():
    t = similarity_transform((10.0, 20.0), 30.0, 2.0, shift=(1.0, -1.0))
    np.testing.assert_allclose(apply_transform(t, [[10.0, 20.0]]), [[11.0, 19.0]], atol=1e-12)
    a = math.radians(30.0)
    np.testing.assert_allclose(apply_transform(t, [[11.0, 20.0]]), [[11.0 + 2 * math.cos(a), 19.0 + 2 * math.sin(a)]], atol=1e-12)
    h = np.array([[1.0, 0.1, 3.0], [0.0, 1.2, -2.0], [1e-3, 2e-3, 1.0]])
    xy = np.array([[5.0, 7.0], [100.0, -3.0]])
    expected = [(h[:2, :2] @ p + h[:2, 2]) / (h[2, :2] @ p + 1.0) for p in xy]
    np.testing.assert_allclose(apply_transform(h, xy), expected, rtol=1e-13)
    with pytest.raises(ValueError, match="scale"):
        similarity_transform((0.0, 0.0), 0.0, 0.0)
    with pytest.raises(ValueError, match="transform"):
        apply_transform(np.eye(2), xy)


def test_pixel_grid_is_row_major_in_our_convention():
    grid = pixel_grid((2, 3))
    np.testing.assert_array_equal(grid, [[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [2, 1]])


def test_texture_is_seeded_in_range_and_textured(texture):
    a = render(texture, SHAPE)
    np.testing.assert_array_equal(a, render(make_texture(EXTENT, 7), SHAPE))
    assert np.abs(a - render(make_texture(EXTENT, 8), SHAPE)).mean() > 0.05
    assert a.min() >= 0.0 and a.max() <= 1.0
    assert 0.35 < a.mean() < 0.65
    assert 0.1 < a.std() < 0.3
    assert len(texture.polygons) > 3


def test_texture_is_continuous(texture):
    rng = np.random.default_rng(0)
    xy = rng.uniform(0.0, 90.0, (5000, 2))
    delta = 1e-5
    diff = np.abs(texture.sample(xy + delta) - texture.sample(xy))
    # the steepest slope is a polygon edge: contrast / (sqrt(2 pi) edge_sigma) < 0.6 per pixel
    assert diff.max() < 2.0 * delta
    assert diff.max() > 0.0


def test_texture_fades_to_mean_grey_outside_its_extent(texture):
    far = np.array([[-500.0, 40.0], [40.0, 900.0], [1e4, 1e4]])
    np.testing.assert_allclose(texture.sample(far), 0.5, atol=1e-12)


def test_pair_under_an_integer_translation_is_exact(texture):
    t = np.array([[1.0, 0.0, 7.0], [0.0, 1.0, -3.0], [0.0, 0.0, 1.0]])
    pair = make_pair(texture, SHAPE, t)
    # image2(x + 7, y - 3) = image1(x, y)
    np.testing.assert_array_equal(pair.image2[:-3, 7:], pair.image1[3:, :-7])
    np.testing.assert_array_equal(pair.transform, t)


def test_pair_under_a_quarter_turn_about_a_pixel_corner_is_a_permutation(texture):
    """About the image centre (63.5, 47.5) of a 128 x 96 image: pixel centres map onto pixel centres."""
    shape = (96, 128)
    t = similarity_transform(((shape[1] - 1) / 2, (shape[0] - 1) / 2), 90.0, 1.0)
    pair = make_pair(texture, shape, t)
    x1 = pixel_grid(shape)
    x2 = apply_transform(t, x1)
    np.testing.assert_allclose(x2, np.round(x2), atol=1e-9)
    x2 = np.round(x2).astype(int)
    inside = (x2[:, 0] >= 0) & (x2[:, 0] < shape[1]) & (x2[:, 1] >= 0) & (x2[:, 1] < shape[0])
    assert inside.mean() > 0.5
    x1 = x1.astype(int)
    np.testing.assert_allclose(
        pair.image2[x2[inside, 1], x2[inside, 0]], pair.image1[x1[inside, 1], x1[inside, 0]], rtol=0, atol=1e-12
    )


def test_pair_under_a_scale_of_two_about_the_origin(texture):
    t = np.diag([2.0, 2.0, 1.0])
    pair = make_pair(texture, SHAPE, t, shape2=(2 * SHAPE[0], 2 * SHAPE[1]))
    assert pair.image2.shape == (2 * SHAPE[0], 2 * SHAPE[1])
    np.testing.assert_allclose(pair.image2[::2, ::2], pair.image1, rtol=0, atol=1e-12)


def test_pair_agrees_with_opencv_warp_convention():
    """cv2.warpPerspective of image 1 by T matches image 2 on a smooth texture (same pixel-centre convention)."""
    smooth = make_texture(EXTENT, 3, scales=(6.0, 12.0, 24.0), amplitude=0.1, polygon_density=0.0)
    t = similarity_transform((63.5, 47.5), 17.0, 1.1, shift=(2.3, -1.7))
    t[2, :2] = [2e-4, -1e-4]
    pair = make_pair(smooth, SHAPE, t)
    warped = cv2.warpPerspective(pair.image1, t, (SHAPE[1], SHAPE[0]), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    inner = np.zeros(SHAPE, dtype=bool)
    inner[10:-10, 10:-10] = True
    valid = inner & (cv2.erode((warped >= 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
    assert valid.sum() > 0.4 * valid.size
    err = np.abs(warped - pair.image2)[valid]
    assert err.max() < 0.01 and err.mean() < 1.5e-3  # bicubic interpolation error only
    # a half-pixel error in the convention would be far larger
    shifted = t.copy()
    shifted[:2, 2] += 0.5
    wrong = cv2.warpPerspective(pair.image1, shifted, (SHAPE[1], SHAPE[0]), flags=cv2.INTER_CUBIC)
    assert np.abs(wrong - pair.image2)[valid].mean() > 5 * err.mean()


def test_pair_noise_level_and_independence(texture):
    t = similarity_transform((63.5, 47.5), 10.0, 1.0)
    clean = make_pair(texture, SHAPE, t)
    noisy = make_pair(texture, SHAPE, t, 5, noise_sigma=3.0)
    n1 = (noisy.image1 - clean.image1) * 255.0
    n2 = (noisy.image2 - clean.image2) * 255.0
    assert 2.85 < n1.std() < 3.15 and 2.85 < n2.std() < 3.15
    assert abs(np.corrcoef(n1.ravel(), n2.ravel())[0, 1]) < 0.05
    np.testing.assert_array_equal(noisy.image1, make_pair(texture, SHAPE, t, 5, noise_sigma=3.0).image1)
    with pytest.raises(ValueError, match="noise_sigma"):
        make_pair(texture, SHAPE, t, noise_sigma=-1.0)
    with pytest.raises(ValueError, match="singular"):
        make_pair(texture, SHAPE, np.zeros((3, 3)))


def test_raster_texture_factor_one_is_the_blurred_raster():
    rng = np.random.default_rng(1)
    raster = cv2.GaussianBlur(rng.random((64, 80)), (0, 0), 2.0)
    tex = RasterTexture.from_image(raster, 1.0)
    blurred = cv2.GaussianBlur(raster.astype(np.float32), (7, 7), 0.5, sigmaY=0.5, borderType=cv2.BORDER_REFLECT_101)
    np.testing.assert_allclose(render(tex, raster.shape), blurred, rtol=0, atol=1e-5)
    t = np.array([[1.0, 0.0, 5.0], [0.0, 1.0, 2.0], [0.0, 0.0, 1.0]])
    pair = make_pair(tex, raster.shape, t)
    np.testing.assert_allclose(pair.image2[2:, 5:], pair.image1[:-2, :-5], rtol=0, atol=1e-6)


def test_raster_texture_maps_pixel_centres():
    """With 4 raster pixels per pixel, pixel x sees raster coordinate 4 (x + 0.5) - 0.5: a ramp shows it."""
    xs = np.arange(400, dtype=np.float64)
    raster = np.tile(0.001 * xs, (200, 1))
    image = render(RasterTexture.from_image(raster, 4.0), (50, 100))
    expected = 0.001 * (4.0 * (np.arange(100) + 0.5) - 0.5)
    np.testing.assert_allclose(image[:, 5:-5], np.tile(expected[5:-5], (50, 1)), rtol=0, atol=2e-4)


def test_real_texture_pair():
    from matching.image_io import load_image

    gray = load_image(REAL_IMAGE).gray[100:612, 256:768]
    tex = RasterTexture.from_image(gray, 2.0)
    t = similarity_transform((127.5, 127.5), 20.0, 0.9)
    pair = make_pair(tex, (256, 256), t)
    x1 = pixel_grid((256, 256))
    x2 = apply_transform(t, x1)
    inside = (x2 >= 10).all(axis=1) & (x2 <= 245).all(axis=1)
    diff = np.abs(bilinear(pair.image2, x2[inside]) - pair.image1.ravel()[inside])
    assert np.median(diff) < 0.01


def test_x_corners():
    image = corner_image((120, 150), 2, kind="x", spacing=30)
    assert image.kind == "x"
    assert image.xy.shape == (4 * 5, 2)
    cells = np.floor((image.xy + 0.5) / 30.0)
    centres = (cells + 0.5) * 30 - 0.5
    assert np.abs(image.xy - centres).max() <= 30 / 8
    assert np.unique(cells, axis=0).shape[0] == 20
    # the junction is where the alternating quadrants meet: mid grey (seen with a blur that
    # makes bilinear interpolation of the saddle accurate)
    smooth = corner_image((120, 150), 2, kind="x", spacing=30, edge_sigma=2.0)
    np.testing.assert_array_equal(smooth.xy, image.xy)
    np.testing.assert_allclose(bilinear(smooth.image, smooth.xy), 0.5, atol=0.01)
    # a grey of +- contrast / 2 around it, and 0.5 far from every junction
    assert image.image.min() < 0.26 and image.image.max() > 0.74
    np.testing.assert_allclose(image.image[::30, ::30], 0.5, atol=1e-6)
    assert np.abs(image.xy - image.xy.round()).max() > 0.3  # sub-pixel positions


def test_l_corners():
    image = corner_image((128, 160), 3, kind="l", spacing=32, contrast=0.5, opening_deg=(70.0, 110.0))
    v = image.xy.reshape(-1, 4, 2)
    assert v.shape == (4 * 5, 4, 2)
    np.testing.assert_allclose(v[:, 0] + v[:, 2], v[:, 1] + v[:, 3], atol=1e-9)  # parallelograms
    e1, e2 = v[:, 1] - v[:, 0], v[:, 3] - v[:, 0]
    sides = np.concatenate([np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1)])
    assert sides.min() >= 0.3 * 32 - 1e-9 and sides.max() <= 0.4 * 32 + 1e-9
    cos = np.einsum("ij,ij->i", e1, e2) / np.linalg.norm(e1, axis=1) / np.linalg.norm(e2, axis=1)
    opening = np.degrees(np.arccos(cos))
    assert opening.min() >= 70.0 - 1e-6 and opening.max() <= 110.0 + 1e-6
    # at a vertex two blurred edges meet: 0.25 + contrast * Phi(0)^2
    np.testing.assert_allclose(bilinear(image.image, image.xy), 0.25 + 0.5 / 4.0, atol=0.03)
    # inside the shape the full contrast, outside the background
    np.testing.assert_allclose(bilinear(image.image, v.mean(axis=1)), 0.75, atol=1e-3)
    np.testing.assert_allclose(image.image[::32, ::32], 0.25, atol=1e-6)


def test_corner_image_noise_and_validation():
    clean = corner_image((96, 96), 4)
    noisy = corner_image((96, 96), 4, noise_sigma=2.0)
    assert 1.85 < (noisy.image - clean.image).std() * 255.0 < 2.15
    np.testing.assert_array_equal(noisy.xy, clean.xy)
    with pytest.raises(ValueError, match="kind"):
        corner_image((96, 96), kind="t")
    with pytest.raises(ValueError, match="spacing"):
        corner_image((96, 96), spacing=8)
    with pytest.raises(ValueError, match="contrast"):
        corner_image((96, 96), contrast=0.9)
    with pytest.raises(ValueError, match="opening_deg"):
        corner_image((96, 96), opening_deg=(100.0, 50.0))
    with pytest.raises(ValueError, match="holds no"):
        corner_image((20, 96), spacing=24)


def test_make_texture_validation():
    with pytest.raises(ValueError, match="extent"):
        make_texture((0.0, 0.0, -1.0, 10.0))
    with pytest.raises(ValueError, match="amplitude"):
        make_texture(EXTENT, amplitude=-0.1)
    with pytest.raises(ValueError, match="polygon_radius"):
        make_texture(EXTENT, polygon_radius=(10.0, 5.0))
    with pytest.raises(ValueError, match="scales"):
        make_texture(EXTENT, scales=(2.0, 0.0))
    with pytest.raises(ValueError, match="edge_sigma"):
        make_texture(EXTENT, edge_sigma=0.0)
