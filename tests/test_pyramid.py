"""Tests of the image pyramid :mod:`matching.pyramid`."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.ndimage import convolve1d

from matching.pyramid import DEFAULT_TOP_SIZE, Pyramid, build_pyramid, level_to_level, noise_kernel, pyramid_shapes


def gaussian_blob(shape: tuple[int, int], center: np.ndarray, sigma: float) -> np.ndarray:
    """A Gaussian blob of amplitude 1 on 0 centred at ``center = (x, y)`` (our pixel convention)."""
    ys, xs = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    return np.exp(-((xs - center[0]) ** 2 + (ys - center[1]) ** 2) / (2.0 * sigma * sigma))


def centroid(image: np.ndarray) -> np.ndarray:
    """Intensity centroid ``(x, y)`` of a non-negative image."""
    ys, xs = np.mgrid[0 : image.shape[0], 0 : image.shape[1]].astype(np.float64)
    total = image.sum()
    return np.array([(xs * image).sum() / total, (ys * image).sum() / total])


def test_level_sizes_of_a_6_megapixel_image():
    assert pyramid_shapes((2048, 3072)) == ((2048, 3072), (1024, 1536), (512, 768), (256, 384), (128, 192), (64, 96))


def test_level_sizes_of_vga():
    assert pyramid_shapes((480, 640)) == ((480, 640), (240, 320), (120, 160))


@pytest.mark.parametrize("shape", [(2048, 3072), (480, 640), (1001, 777), (3000, 4000), (300, 2000), (100, 100)])
def test_top_level_is_about_top_size(shape):
    shapes = pyramid_shapes(shape)
    top = math.sqrt(shapes[-1][0] * shapes[-1][1])
    assert DEFAULT_TOP_SIZE / math.sqrt(2.0) <= top < DEFAULT_TOP_SIZE * math.sqrt(2.0) * 1.05
    # each level halves the previous one, dropping an odd last row or column
    for (h0, w0), (h1, w1) in zip(shapes[:-1], shapes[1:]):
        assert (h1, w1) == (h0 // 2, w0 // 2)


def test_top_size_option_moves_the_top():
    assert pyramid_shapes((2048, 3072), top_size=200)[-1] == (128, 192)
    assert pyramid_shapes((2048, 3072), top_size=50)[-1] == (32, 48)


def test_built_pyramid_matches_the_shapes_and_keeps_level_0():
    rng = np.random.default_rng(0)
    image = rng.random((480, 640))
    pyramid = build_pyramid(image)
    assert isinstance(pyramid, Pyramid)
    assert pyramid.shapes == pyramid_shapes(image.shape)
    assert len(pyramid) == 3
    assert np.array_equal(pyramid[0], image)
    assert pyramid[0] is not image
    assert not any(level.flags.writeable for level in pyramid)
    assert all(level.dtype == np.float64 for level in pyramid)
    # the low-pass keeps the mean (up to the border) and removes most of the white noise
    for level in list(pyramid)[1:]:
        assert abs(level.mean() - image.mean()) < 5e-3
    assert 0.1 < pyramid[1].std() / image.std() < 0.35


def test_odd_sized_image_drops_the_last_row_and_column():
    xs = np.arange(219, dtype=np.float64)
    image = np.tile(0.01 * xs, (139, 1))  # a ramp along x: level 1 must be the ramp at x_0 = 2 x_1 + 0.5
    pyramid = build_pyramid(image)
    assert pyramid.shapes[1] == (69, 109)
    expected = 0.01 * (2.0 * np.arange(109) + 0.5)
    # away from the reflected border the ramp is reproduced exactly on the new grid
    np.testing.assert_allclose(pyramid[1][:, 3:-3], np.tile(expected[3:-3], (69, 1)), rtol=0, atol=1e-12)


def test_levels_equal_a_straightforward_blur_and_block_mean():
    """Reference: separable sampled Gaussian (scipy, mirrored border) of std sqrt(1 - 1/4), then 2 x 2 means."""
    image = np.random.default_rng(2).random((401, 353))
    pyramid = build_pyramid(image)
    assert pyramid.shapes == ((401, 353), (200, 176), (100, 88))
    sigma_g = math.sqrt(1.0 - 0.25)
    radius = int(math.ceil(3.0 * sigma_g))
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_g) ** 2)
    taps /= taps.sum()
    expected = image
    for level in range(1, len(pyramid)):
        blurred = convolve1d(convolve1d(expected, taps, axis=0, mode="mirror"), taps, axis=1, mode="mirror")
        h, w = blurred.shape[0] // 2, blurred.shape[1] // 2
        expected = blurred[: 2 * h, : 2 * w].reshape(h, 2, w, 2).mean(axis=(1, 3))
        np.testing.assert_allclose(pyramid[level], expected, rtol=0, atol=1e-14)


def test_nyquist_checkerboard_vanishes_on_level_1():
    """The 2 x 2 block mean removes the highest frequency exactly (pyrDown would too, but shifted)."""
    ys, xs = np.mgrid[0:200, 0:300]
    image = 0.5 + 0.5 * (-1.0) ** (xs + ys)
    pyramid = build_pyramid(image)
    np.testing.assert_allclose(pyramid[1], 0.5, atol=1e-12)


@pytest.mark.parametrize("center", [(400.0, 300.0), (401.3, 299.6), (437.75, 311.2), (500.5, 400.5)])
def test_blob_position_follows_level_to_level_on_every_level(center):
    c0 = np.array(center)
    image = gaussian_blob((768, 1024), c0, sigma=12.0)
    pyramid = build_pyramid(image)
    assert len(pyramid) == 4
    for level in range(len(pyramid)):
        expected = level_to_level(c0[None], 0, level)[0]
        found = centroid(pyramid[level])
        assert np.abs(found - expected).max() < 0.05, (level, found, expected)
        # the real accuracy is far better: the filters are symmetric about the new sample grid
        assert np.abs(found - expected).max() < 1e-6


def test_blob_test_is_sensitive_to_the_pyrdown_grid():
    """cv2.pyrDown centres coarse pixel i on fine pixel 2i: a quarter-pixel shift the test above would catch."""
    c0 = np.array([401.3, 299.6])
    image = gaussian_blob((768, 1024), c0, sigma=12.0)
    ours = level_to_level(c0[None], 0, 1)[0]
    pyrdown = centroid(cv2.pyrDown(image))
    np.testing.assert_allclose(ours - pyrdown, [-0.25, -0.25], atol=1e-3)


def test_level_to_level_formula_and_round_trip():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.5, 3000.0, (50, 2))
    np.testing.assert_allclose(level_to_level(xy, 0, 3), (xy + 0.5) / 8.0 - 0.5, rtol=0, atol=1e-12)
    np.testing.assert_allclose(level_to_level(level_to_level(xy, 0, 4), 4, 0), xy, rtol=0, atol=1e-9)
    np.testing.assert_allclose(level_to_level(level_to_level(xy, 0, 1), 1, 3), level_to_level(xy, 0, 3), rtol=0, atol=1e-12)
    np.testing.assert_allclose(level_to_level(xy, 2, 2), xy, rtol=0, atol=0)
    # image corners: the extent [-0.5, W - 0.5] maps onto the coarse extent
    np.testing.assert_allclose(level_to_level([[-0.5, -0.5], [3071.5, 2047.5]], 0, 5), [[-0.5, -0.5], [95.5, 63.5]])


def test_level_to_level_validates():
    with pytest.raises(ValueError, match="from_level"):
        level_to_level([[0.0, 0.0]], -1, 0)
    with pytest.raises(ValueError, match="to_level"):
        level_to_level([[0.0, 0.0]], 0, 1.5)
    with pytest.raises(ValueError, match="xy"):
        level_to_level([[0.0, 0.0, 1.0]], 0, 1)
    with pytest.raises(ValueError, match="xy"):
        level_to_level([[np.nan, 0.0]], 0, 1)


def test_image_smaller_than_the_top_level_is_an_error_naming_its_size():
    with pytest.raises(ValueError, match="60 x 50 px is smaller than the top pyramid level"):
        build_pyramid(np.zeros((50, 60)))
    with pytest.raises(ValueError, match="smaller than the top pyramid level"):
        pyramid_shapes((1, 4000))
    # just above the limit: a one-level pyramid
    assert len(build_pyramid(np.zeros((71, 71)))) == 1


def test_build_pyramid_validates():
    with pytest.raises(ValueError, match="gray"):
        build_pyramid(np.zeros((200, 200, 3)))
    bad = np.zeros((200, 200))
    bad[3, 4] = np.inf
    with pytest.raises(ValueError, match="gray"):
        build_pyramid(bad)
    with pytest.raises(ValueError, match="sigma"):
        build_pyramid(np.zeros((200, 200)), sigma=0.4)
    with pytest.raises(ValueError, match="top_size"):
        build_pyramid(np.zeros((200, 200)), top_size=0)
    with pytest.raises(ValueError, match="shape"):
        pyramid_shapes((200, 0))


def test_noise_kernel_reproduces_the_noise_of_the_levels():
    """White level-0 noise of std 1 on level l: autocorrelation c(dx) c(dy) with c = k * k."""
    noise = np.random.default_rng(3).normal(0.0, 1.0, (1024, 1024))
    pyramid = build_pyramid(noise)
    assert np.array_equal(noise_kernel(0), [1.0])
    for level in (1, 2, 3):
        k = noise_kernel(level, pyramid.sigma)
        np.testing.assert_allclose(k, k[::-1])
        np.testing.assert_allclose(k.sum(), 2.0 ** (-level / 2.0), rtol=2e-3)  # white at DC: variance 4^-l
        c = np.convolve(k, k)
        mid = len(k) - 1
        image = pyramid[level][12:-12, 12:-12]
        h, w = image.shape
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1), (2, 0)):
            measured = np.mean(image[: h - dy, : w - dx] * image[dy:, dx:])
            predicted = c[mid + dx] * c[mid + dy]
            assert abs(measured - predicted) < 0.03 * c[mid] ** 2 + 3.0 * c[mid] ** 2 / math.sqrt(h * w), (level, dx, dy)


def test_noise_kernel_validates():
    with pytest.raises(ValueError, match="level"):
        noise_kernel(-1)
    with pytest.raises(ValueError, match="sigma"):
        noise_kernel(2, sigma=0.3)
