"""Tests of matching.tracking: LSM tracks from pyramid level 2 down to the original images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from matching.lsm import LsmOptions
from matching.tracking import TrackOptions, to_finer_level, track_to_level0
from texture_warps import noise_texture, render

NOISE = 2.0 / 255.0
LEVEL = 2


def texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Supersampled texture: smoothed noise at 1 to 8 output pixels (structure on every level)."""
    return noise_texture(rng, shape, ((1.0, 1.0), (2.0, 1.4), (4.0, 2.0), (8.0, 2.8)))


def pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    """Level 0 = the image, each next level = cv2.pyrDown of the previous."""
    out = [image]
    for _ in range(levels):
        out.append(cv2.pyrDown(out[-1]))
    return out


def to_coarser(xy: np.ndarray, levels: int, convention: str) -> np.ndarray:
    """Inverse of :func:`to_finer_level`."""
    f = 2.0**levels
    return (xy - 0.5 * (f - 1.0)) / f if convention == "area" else xy / f


M_TRUE = 1.05 * np.array([[np.cos(0.17), -np.sin(0.17)], [np.sin(0.17), np.cos(0.17)]])


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(1)
    shape = (240, 240)
    hi = texture(rng, shape)
    t = np.array([120.0, 120.0]) - M_TRUE @ [120.0, 120.0] + [1.37, -0.61]
    im1, im2 = render(hi, np.eye(2), np.zeros(2), shape), render(hi, M_TRUE, t, shape)
    return im1, im2, t


def level2_matches(t: np.ndarray, convention: str, rng: np.random.Generator, n: int = 80):
    """Points on level 2 and their (perturbed) partners, from the level-0 truth."""
    x1_l = rng.uniform(15, 45, (n, 2))
    x2_true_l = to_coarser(to_finer_level(x1_l, LEVEL, convention) @ M_TRUE.T + t, LEVEL, convention)
    return x1_l, x2_true_l + rng.uniform(-0.5, 0.5, (n, 2))


def test_level_conventions():
    xy = np.array([[0.0, 0.0], [3.25, 7.5]])
    np.testing.assert_allclose(to_finer_level(xy, 1, "area"), (xy + 0.5) * 2 - 0.5)
    np.testing.assert_allclose(to_finer_level(xy, 3, "area"), to_finer_level(to_finer_level(to_finer_level(xy))))
    np.testing.assert_allclose(to_finer_level(xy, 2, "pyrdown"), 4 * xy)
    np.testing.assert_allclose(to_finer_level(xy, 0, "area"), xy)
    with pytest.raises(ValueError, match="convention"):
        to_finer_level(xy, 1, "nearest")


def test_pyrdown_keeps_the_even_pixels():
    """cv2.pyrDown puts level-l pixel i on pixel 2i of level l-1: the "pyrdown" convention, not "area"."""
    y, x = np.mgrid[0:128, 0:128]
    centre = np.array([60.3, 41.7])
    blob = np.exp(-((x - centre[0]) ** 2 + (y - centre[1]) ** 2) / (2 * 6.0**2))
    down = cv2.pyrDown(blob)
    yy, xx = np.mgrid[0:down.shape[0], 0:down.shape[1]]
    found = np.array([(down * xx).sum(), (down * yy).sum()]) / down.sum()
    np.testing.assert_allclose(to_finer_level(found[None], 1, "pyrdown")[0], centre, atol=1e-3)
    assert np.abs(to_finer_level(found[None], 1, "area")[0] - centre).min() > 0.49


@pytest.mark.parametrize("convention", ["pyrdown", "area"])
def test_tracks_from_level2_end_at_the_truth(scene, convention):
    im1, im2, t = scene
    rng = np.random.default_rng(2)
    x1_l, x2_l = level2_matches(t, convention, rng)
    res = track_to_level0(pyramid(im1, LEVEL), pyramid(im2, LEVEL), x1_l, x2_l, None, LEVEL,
                          TrackOptions(convention=convention))
    np.testing.assert_allclose(res.x1, to_finer_level(x1_l, LEVEL, convention))
    assert res.success.all() and (res.level_failed == -1).all()
    assert np.abs(res.x2 - (res.x1 @ M_TRUE.T + t)).max() <= 0.05
    np.testing.assert_allclose(res.A, np.broadcast_to(M_TRUE, res.A.shape), atol=0.01)
    assert (res.ccc > 0.99).all() and (res.sigma < 0.01).all()


def test_noisy_tracks_are_accurate_and_their_covariance_fits(scene):
    im1, im2, t = scene
    rng = np.random.default_rng(3)
    a, b = im1 + rng.normal(0, NOISE, im1.shape), im2 + rng.normal(0, NOISE, im2.shape)
    x1_l, x2_l = level2_matches(t, "pyrdown", rng, n=150)
    res = track_to_level0(pyramid(a, LEVEL), pyramid(b, LEVEL), x1_l, x2_l, None, LEVEL,
                          TrackOptions(convention="pyrdown"))
    assert res.success.mean() >= 0.95
    ok = res.success
    e = res.x2[ok] - (res.x1[ok] @ M_TRUE.T + t)
    dist = np.linalg.norm(e, axis=1)
    assert np.quantile(dist, 0.95) <= 0.05 and dist.max() <= 0.1
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(res.cov[ok]), e)
    assert 1.4 <= nees.mean() <= 2.8
    assert np.isnan(res.x2[~ok]).all() and (res.level_failed[~ok] >= 0).all()


def test_failed_tracks_are_dropped_and_their_level_recorded(scene):
    im1, im2, t = scene
    rng = np.random.default_rng(4)
    x1_l, x2_l = level2_matches(t, "pyrdown", rng, n=40)
    x2_l[::2] += 12.0  # half start on a wrong texture location of level 2
    p1, p2 = pyramid(im1, LEVEL), pyramid(im2, LEVEL)
    opt = TrackOptions(lsm=LsmOptions(max_shift=4.0), convention="pyrdown")
    res = track_to_level0(p1, p2, x1_l, x2_l, None, LEVEL, opt)
    assert (res.level_failed[::2] == LEVEL).all() and (res.level_failed[1::2] == -1).all()
    assert np.isnan(res.x2[::2]).all() and np.isnan(res.cov[::2]).all() and not res.success[::2].any()
    assert res.success[1::2].all()
    # an unrelated level 0 in image 2: the tracks survive levels 2 and 1 and die on level 0
    other = render(texture(np.random.default_rng(5), im1.shape), np.eye(2), np.zeros(2), im1.shape)
    res = track_to_level0(p1, [other] + p2[1:], x1_l[1::2], x2_l[1::2], None, LEVEL, opt)
    assert (res.level_failed == 0).all() and not res.success.any()


def test_arguments_are_validated(scene):
    im1, im2, _ = scene
    p1, p2 = pyramid(im1, 1), pyramid(im2, 1)
    x = np.full((3, 2), 20.0)
    with pytest.raises(ValueError, match="pyramid1"):
        track_to_level0(p1, p2, x, x, None, 2)
    with pytest.raises(ValueError, match="level"):
        track_to_level0(p1, p2, x, x, None, -1)
    with pytest.raises(ValueError, match="A_l"):
        track_to_level0(p1, p2, x, x, np.eye(2), 1)
    with pytest.raises(ValueError, match="x2_l"):
        track_to_level0(p1, p2, x, x[:2], None, 1)
    with pytest.raises(ValueError, match="convention"):
        TrackOptions(convention="bilinear")
    empty = track_to_level0(p1, p2, np.zeros((0, 2)), np.zeros((0, 2)), None, 1)
    assert empty.x2.shape == (0, 2) and empty.level_failed.shape == (0,)
