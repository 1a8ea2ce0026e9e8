"""Tests of the Förstner operator :mod:`matching.foerstner`.

Measured with these seeds (the bounds below are two-sided around them):

- sub-pixel error on noise-free X-junctions at most 0.004 px (mean 0.0014); L-corner bias 0.19 to
  0.25 px into the wedge;
- mean squared normalized error at 2 grey levels of noise: 1.94 for X-junctions against the truth
  (450 corners; 1.90 with the estimated noise), 1.98 for L-corners against the noise-free estimate
  (397 corners); with 4 grey levels on level 0 carried through the pyramid: 1.98, 1.85 and 2.23 on
  levels 0, 1 and 2 (288 corners each);
- repeatability within 1.5 px at 2 grey levels of noise: 0.81 under a 30-degree rotation (0.88 for
  the strongest quarter), 0.42 under a scale of 0.7 (0.64 for the strongest quarter);
- orientation within 5 degrees of the rotation for 0.84 of the points repeated under the rotation
  (median error 1.6 degrees)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from matching.foerstner import (
    FoerstnerOptions,
    Points,
    detect,
    detect_pyramid,
    estimate_noise,
    gaussian_kernels,
    gradients,
    interest_maps,
    noise_filters,
    noise_w,
)
from matching.pyramid import build_pyramid, level_to_level
from matching.synthetic_images import apply_transform, corner_image, make_pair, make_texture, render, similarity_transform

GREY = 1.0 / 255.0
#: 95 % quantile of the chi-square distribution with 2 degrees of freedom.
CHI2_2_95 = -2.0 * math.log(0.05)
TEXTURE_SHAPE = (384, 384)
TEXTURE_CENTER = (191.5, 191.5)


def nearest(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each row of ``a (N, 2)``: index of and distance to the nearest row of ``b (M, 2)``."""
    if len(b) == 0:
        return np.zeros(len(a), dtype=int), np.full(len(a), np.inf)
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    return d.argmin(axis=1), d.min(axis=1)


def nse(e: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Squared normalized errors ``e^T cov^-1 e`` of ``e (N, 2)``."""
    return np.einsum("ni,nij,nj->n", e, np.linalg.inv(cov), e)


def angle_diff_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs(np.angle(np.exp(1j * (a - b)))))


@pytest.fixture(scope="module")
def x_corners():
    return corner_image((360, 360), 0, kind="x", spacing=24)


@pytest.fixture(scope="module")
def l_corners():
    return corner_image((320, 320), 1, kind="l", spacing=32)


@pytest.fixture(scope="module")
def texture():
    return make_texture((-64.0, -64.0, 448.0, 448.0), 0)


def repeatability(texture, angle_deg: float, scale: float, noise: float, seed: int):
    """Points of both images of a pair, the transform, and which image-1 points inside image 2 are repeated."""
    t = similarity_transform(TEXTURE_CENTER, angle_deg, scale)
    pair = make_pair(texture, TEXTURE_SHAPE, t, seed, noise_sigma=noise)
    p1, p2 = detect(pair.image1), detect(pair.image2)
    mapped = apply_transform(t, p1.xy)
    inside = (mapped >= 10.0).all(axis=1) & (mapped <= TEXTURE_SHAPE[0] - 11.0).all(axis=1)
    j, d = nearest(mapped[inside], p2.xy)
    return p1, p2, t, inside, j, d


# ---------------------------------------------------------------------------- options, Points


@pytest.mark.parametrize(
    "field, value",
    [
        ("sigma_d", 0.0),
        ("sigma_i", -1.0),
        ("precision_factor", -1.0),
        ("q_min", 1.0),
        ("q_min", -0.1),
        ("nms_radius", 0),
        ("nms_radius", 2.5),
        ("max_points", 0),
        ("border", -1),
        ("max_shift", 0.0),
        ("max_std", float("nan")),
        ("noise_floor", -1e-3),
    ],
)
def test_options_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        FoerstnerOptions(**{field: value})


def test_options_defaults_and_border():
    o = FoerstnerOptions()
    assert o.window_radius == 6
    assert o.effective_border == 4  # ceil(3 * 0.7) + 1
    assert FoerstnerOptions(border=0).effective_border == 0
    with pytest.raises(ValueError, match="options"):
        detect(np.zeros((50, 50)), options={"sigma_d": 1.0})


def test_points_container():
    xy = np.array([[1.0, 2.0], [3.0, 4.0]])
    cov = np.stack([np.eye(2) * 0.01, np.eye(2) * 0.04])
    p = Points(xy, 2, cov, [0.1, -3.0], [1.0, 2.0], [0.5, 0.9])
    assert len(p) == 2
    np.testing.assert_allclose(p.xy_level0(), level_to_level(xy, 2, 0))
    np.testing.assert_allclose(p.xy_level0(), (xy + 0.5) * 4.0 - 0.5)
    np.testing.assert_allclose(p.cov_level0(), cov * 16.0)
    with pytest.raises(ValueError):
        p.xy[0, 0] = 5.0  # read-only
    assert len(Points.empty(3)) == 0 and Points.empty(3).level == 3
    with pytest.raises(ValueError, match="cov"):
        Points(xy, 0, np.eye(2), [0.0, 0.0], [1.0, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="orientation"):
        Points(xy, 0, cov, [0.0], [1.0, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="level"):
        Points(xy, -1, cov, [0.0, 0.0], [1.0, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="xy"):
        Points(np.zeros((2, 3)), 0, cov, [0.0, 0.0], [1.0, 1.0], [1.0, 1.0])


# ---------------------------------------------------------------------------- filters and noise


def test_gaussian_derivative_kernels_and_gradients_of_a_ramp():
    smooth, deriv = gaussian_kernels(0.7)
    o = np.arange(-3, 4)
    assert len(smooth) == 7
    np.testing.assert_allclose(smooth.sum(), 1.0)
    np.testing.assert_allclose(deriv @ o, 1.0)
    np.testing.assert_allclose(deriv, -deriv[::-1])
    ys, xs = np.mgrid[0:40, 0:50].astype(np.float64)
    gx, gy = gradients(0.3 + 0.002 * xs - 0.005 * ys, 0.7)
    np.testing.assert_allclose(gx[3:-3, 3:-3], 0.002, rtol=1e-12)
    np.testing.assert_allclose(gy[3:-3, 3:-3], -0.005, rtol=1e-12)
    # the band that would see the border is zero
    assert np.all(gx[:3] == 0.0) and np.all(gy[:, -3:] == 0.0)


@pytest.mark.parametrize("sigma", [0.002, 0.01, 0.05])
def test_noise_estimate_on_white_noise(sigma):
    noise = 0.5 + np.random.default_rng(1).normal(0.0, sigma, (300, 300))
    assert abs(estimate_noise(noise) / sigma - 1.0) < 0.03


@pytest.mark.parametrize("grey_levels", [2.0, 5.0, 10.0])
def test_noise_estimate_on_texture_within_20_percent(texture, grey_levels):
    image = render(texture, (256, 256)) + np.random.default_rng(2).normal(0.0, grey_levels * GREY, (256, 256))
    ratio = estimate_noise(image) / (grey_levels * GREY)
    assert 0.95 < ratio < 1.1


def test_noise_estimate_on_corner_images(x_corners, l_corners):
    rng = np.random.default_rng(3)
    for corners in (x_corners, l_corners):
        image = corners.image + rng.normal(0.0, 2.0 * GREY, corners.image.shape)
        assert abs(estimate_noise(image) / (2.0 * GREY) - 1.0) < 0.05


def test_noise_estimate_scales_with_the_image():
    image = 0.3 + np.random.default_rng(4).normal(0.0, 0.02, (100, 120))
    np.testing.assert_allclose(estimate_noise(2.0 * image + 0.1), 2.0 * estimate_noise(image), rtol=1e-12)
    assert estimate_noise(np.full((20, 20), 0.4)) == 0.0


def test_w_of_pure_noise_is_about_w_noise_and_gives_no_points():
    sigma = 0.02
    noise = 0.5 + np.random.default_rng(5).normal(0.0, sigma, (256, 256))
    w, q = interest_maps(noise)
    ratio = w[10:-10, 10:-10] / noise_w(sigma, 0.7)
    assert 0.9 < ratio.mean() < 0.98  # 0.94: the finite window
    assert ratio.max() < 4.0
    assert len(detect(noise)) == 0
    # it is the precision threshold (and the predicted-precision limit) that removes them
    assert len(detect(noise, FoerstnerOptions(precision_factor=0.0, max_std=1e3))) > 50
    smooth, deriv = gaussian_kernels(0.7)
    np.testing.assert_allclose(noise_w(sigma, 0.7), 0.5 * sigma**2 * (deriv @ deriv) * (smooth @ smooth))
    # w is quadratic in the grey values
    w2, q2 = interest_maps(3.0 * noise)
    np.testing.assert_allclose(w2, 9.0 * w, rtol=1e-9, atol=1e-18)
    np.testing.assert_allclose(q2, q, atol=1e-9)


def test_interest_maps_on_an_edge_and_a_junction(x_corners):
    xs = np.arange(60, dtype=np.float64)
    edge = np.tile((xs > 30.0).astype(np.float64), (50, 1))
    w, q = interest_maps(edge)
    assert np.abs(q[10:-10, 10:-10]).max() < 1e-9 and np.abs(w[10:-10, 10:-10]).max() < 1e-9
    w, q = interest_maps(x_corners.image)
    assert w.min() >= 0.0 and q.min() >= 0.0 and q.max() <= 1.0
    c = np.round(x_corners.xy).astype(int)
    assert np.median(q[c[:, 1], c[:, 0]]) > 0.7


# ---------------------------------------------------------------------------- sub-pixel accuracy


def test_x_junctions_without_noise_are_found_exactly(x_corners):
    p = detect(x_corners.image)
    _, d = nearest(x_corners.xy, p.xy)
    found = d < 1.0
    assert found.mean() > 0.97
    assert d[found].max() < 0.05
    assert d[found].mean() < 0.01


def test_l_corners_without_noise_have_the_known_inward_bias(l_corners):
    p = detect(l_corners.image)
    j, d = nearest(l_corners.xy, p.xy)
    found = d < 1.5
    assert found.mean() > 0.98  # a few with q just below q_min are not
    assert 0.1 < d[found].min() and d[found].max() < 0.35
    centres = np.repeat(l_corners.xy.reshape(-1, 4, 2).mean(axis=1), 4, axis=0)
    inward = centres - l_corners.xy
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    along = np.einsum("ij,ij->i", p.xy[j] - l_corners.xy, inward)
    assert (along[found] > 0.0).mean() > 0.95


def test_covariance_is_calibrated_on_x_junctions(x_corners):
    """Error against the truth: mean squared normalized error ~ 2 (chi-square, 2 dof) over > 400 corners."""
    rng = np.random.default_rng(6)
    known, estimated = [], []
    for _ in range(2):
        image = x_corners.image + rng.normal(0.0, 2.0 * GREY, x_corners.image.shape)
        for noise_sigma, out in ((2.0 * GREY, known), (None, estimated)):
            p = detect(image, noise_sigma=noise_sigma)
            j, d = nearest(x_corners.xy, p.xy)
            ok = d < 1.0
            out.append(nse(p.xy[j[ok]] - x_corners.xy[ok], p.cov[j[ok]]))
    known, estimated = np.concatenate(known), np.concatenate(estimated)
    assert len(known) > 400
    assert 1.5 < known.mean() < 2.5
    assert 0.02 < (known > CHI2_2_95).mean() < 0.09
    assert 1.5 < estimated.mean() < 2.5


def test_covariance_is_calibrated_on_l_corners(l_corners):
    """L-corners are biased: their noise is measured against the noise-free estimate."""
    reference = detect(l_corners.image)
    j0, d0 = nearest(l_corners.xy, reference.xy)
    ref = reference.xy[j0[d0 < 1.5]]
    image = l_corners.image + np.random.default_rng(7).normal(0.0, 2.0 * GREY, l_corners.image.shape)
    p = detect(image, noise_sigma=2.0 * GREY)
    j, d = nearest(ref, p.xy)
    ok = d < 0.5
    assert ok.sum() > 380
    assert 1.5 < nse(p.xy[j[ok]] - ref[ok], p.cov[j[ok]]).mean() < 2.5


def test_covariance_scales_with_the_noise_variance(l_corners):
    options = FoerstnerOptions(precision_factor=0.0)
    a = detect(l_corners.image, options, noise_sigma=GREY)
    b = detect(l_corners.image, options, noise_sigma=2.0 * GREY)
    np.testing.assert_array_equal(a.xy, b.xy)
    np.testing.assert_allclose(b.cov, 4.0 * a.cov, rtol=1e-12)
    assert (np.linalg.eigvalsh(a.cov) > 0.0).all()


# ---------------------------------------------------------------------------- invariance


def test_quarter_turn_is_exactly_equivariant(texture):
    """A 90-degree turn permutes the pixels: the same points, turned, with orientations + 90 degrees."""
    p1, p2, t, inside, j, d = repeatability(texture, 90.0, 1.0, 0.0, 0)
    assert inside.sum() > 300
    assert d.max() < 1e-6
    np.testing.assert_allclose(angle_diff_deg(p2.orientation[j], p1.orientation[inside] + np.pi / 2), 0.0, atol=1e-6)
    rot = t[:2, :2]
    np.testing.assert_allclose(p2.cov[j], rot @ p1.cov[inside] @ rot.T, rtol=1e-6, atol=1e-16)


def test_repeatability_and_orientation_under_rotation(texture):
    p1, p2, t, inside, j, d = repeatability(texture, 30.0, 1.0, 2.0, 1)
    repeated = d < 1.5
    assert inside.sum() > 300
    assert 0.72 < repeated.mean() < 0.92
    dth = angle_diff_deg(p2.orientation[j[repeated]], p1.orientation[inside][repeated] + math.radians(30.0))
    assert 0.7 < (dth < 5.0).mean() < 0.95
    assert np.median(dth) < 3.0


def test_repeatability_under_scale(texture):
    p1, p2, t, inside, j, d = repeatability(texture, 0.0, 0.7, 2.0, 2)
    repeated = d < 1.5
    assert inside.sum() > 300
    # a fixed-scale operator: the scale change alters what it sees
    assert 0.32 < repeated.mean() < 0.52
    strongest = repeated[: len(repeated) // 4]  # points are sorted by w
    assert 0.5 < strongest.mean() < 0.85
    dth = angle_diff_deg(p2.orientation[j[repeated]], p1.orientation[inside][repeated])
    assert np.median(dth) < 8.0


# ---------------------------------------------------------------------------- interface


def test_blank_image_gives_no_points_and_logs_why(caplog):
    with caplog.at_level(logging.INFO, logger="sfm"):
        p = detect(np.full((80, 90), 0.3))
    assert len(p) == 0 and p.xy.shape == (0, 2) and p.cov.shape == (0, 2, 2)
    assert "constant" in caplog.text


def test_max_points_keeps_the_strongest(x_corners):
    everything = detect(x_corners.image)
    few = detect(x_corners.image, FoerstnerOptions(max_points=20))
    assert len(few) == 20
    np.testing.assert_array_equal(few.xy, everything.xy[:20])
    assert np.all(np.diff(everything.w) <= 0.0)


def test_points_lie_in_the_image_with_wrapped_orientations(texture):
    image = render(texture, (200, 260))
    p = detect(image, level=2)
    assert p.level == 2 and len(p) > 50
    assert (p.xy >= -0.5).all() and (p.xy[:, 0] <= 259.5).all() and (p.xy[:, 1] <= 199.5).all()
    assert (p.orientation > -np.pi).all() and (p.orientation <= np.pi).all()
    assert (p.q >= 0.5).all() and (p.q <= 1.0).all()
    assert (np.sqrt(np.linalg.eigvalsh(p.cov)[:, 1]) <= 1.0).all()
    # no two points on the same junction
    distances = np.linalg.norm(p.xy[:, None] - p.xy[None], axis=2) + np.eye(len(p)) * 1e9
    assert distances.min() >= 0.5


def test_detect_validates_its_arguments():
    with pytest.raises(ValueError, match="gray"):
        detect(np.zeros((30, 30, 3)))
    with pytest.raises(ValueError, match="gray"):
        detect(np.zeros((2, 30)))
    with pytest.raises(ValueError, match="noise_sigma"):
        detect(np.zeros((30, 30)), noise_sigma=-1.0)
    with pytest.raises(ValueError, match="level"):
        detect(np.zeros((30, 30)), level=-1)
    with pytest.raises(ValueError, match="pyramid"):
        detect_pyramid(np.zeros((30, 30)))


def test_noise_filters_with_a_shaping_kernel():
    smooth, deriv = gaussian_kernels(0.7)
    s1, d1 = noise_filters(0.7, [1.0])
    np.testing.assert_allclose(s1, smooth)
    np.testing.assert_allclose(d1, deriv)
    k = np.array([0.1, 0.5, 0.1])
    s2, d2 = noise_filters(0.7, k)
    np.testing.assert_allclose(d2, np.convolve(deriv, k))
    np.testing.assert_allclose(noise_w(0.01, 0.7, k), 0.5 * 1e-4 * (d2 @ d2) * (s2 @ s2))
    with pytest.raises(ValueError, match="noise_kernel"):
        noise_filters(0.7, [0.2, 0.5])
    with pytest.raises(ValueError, match="noise_kernel"):
        detect(np.zeros((30, 30)) + 0.1 * np.eye(30), noise_kernel=[0.1, 0.5, 0.2])


def test_covariance_is_calibrated_on_pyramid_levels():
    """Level-0 white noise, carried through the pyramid: MSNE ~ 2 on levels 0 to 2."""
    corners = corner_image((576, 576), 4, kind="x", spacing=48, edge_sigma=1.0)
    sigma = 4.0 * GREY
    reference = detect_pyramid(build_pyramid(corners.image), noise_sigma=sigma)
    rng = np.random.default_rng(8)
    errors = {0: [], 1: [], 2: []}
    for _ in range(2):
        points = detect_pyramid(build_pyramid(corners.image + rng.normal(0.0, sigma, corners.image.shape)))
        for level in errors:
            truth = level_to_level(corners.xy, 0, level)
            j0, d0 = nearest(truth, reference[level].xy)
            ref = reference[level].xy[j0[d0 < 1.0]]  # the noise-free estimates (level 2 is slightly biased)
            j, d = nearest(ref, points[level].xy)
            ok = d < 0.5
            errors[level].append(nse(points[level].xy[j[ok]] - ref[ok], points[level].cov[j[ok]]))
    for level, e in errors.items():
        e = np.concatenate(e)
        assert len(e) > 250, level
        assert 1.5 < e.mean() < 2.5, (level, e.mean())


def test_detect_pyramid_finds_the_junctions_on_every_level():
    corners = corner_image((512, 512), 4, kind="x", spacing=64, edge_sigma=1.0)
    points = detect_pyramid(build_pyramid(corners.image))
    assert [p.level for p in points] == [0, 1, 2]
    for p, tolerance in zip(points, (0.02, 0.02, 0.3)):
        _, d = nearest(corners.xy, p.xy_level0())
        assert (d < tolerance).all(), (p.level, d.max())
