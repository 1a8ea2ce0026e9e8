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
from scipy.ndimage import convolve
from scipy.signal import convolve2d

import matching.foerstner as foerstner
from matching.foerstner import (
    DUPLICATE_DISTANCE,
    NOISE_SAMPLE_PIXELS,
    SUBPIXEL_ITERATIONS,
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
from matching.pyramid import noise_kernel as pyramid_noise_kernel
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
        ("side_per_sigma_i", 0.0),
        ("side_per_sigma_i", -256.0),
        ("min_sigma_i", 0.0),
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
    """A 90-degree turn permutes the pixels: the same points, turned, with orientations + 90 degrees.

    Up to the float32 rounding of the gradients and the iteration (measured: 1.1e-5 px, 2e-4
    degrees, 6e-5 relative in the covariance); the float64 implementation met 1e-6 here."""
    p1, p2, t, inside, j, d = repeatability(texture, 90.0, 1.0, 0.0, 0)
    assert inside.sum() > 300
    # the turned image is filtered along the other axes (other float32 sums): a maximum at one of the
    # thresholds may go either way by rounding; none does here
    same = d < 1e-4
    assert same.sum() >= inside.sum() - 2
    j, k = j[same], np.flatnonzero(inside)[same]
    np.testing.assert_allclose(angle_diff_deg(p2.orientation[j], p1.orientation[k] + np.pi / 2), 0.0, atol=2e-3)
    rot = t[:2, :2]
    np.testing.assert_allclose(p2.cov[j], rot @ p1.cov[k] @ rot.T, rtol=1e-3, atol=1e-16)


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


def test_no_converged_estimate_gives_no_points_and_logs_why(texture, caplog):
    """Every estimate moves more than max_shift from its maximum: empty batches all the way."""
    with caplog.at_level(logging.INFO, logger="sfm"):
        p = detect(render(texture, (120, 120)), FoerstnerOptions(max_shift=1e-3))
    assert len(p) == 0 and p.cov.shape == (0, 2, 2)
    assert "no sub-pixel estimate passes" in caplog.text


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


@pytest.mark.parametrize(
    "side_per_sigma_i, tolerances",
    # level-0 pixels; measured 0.003, 0.031, 0.032 with the scale rule (sigma_i 2, 1.1, 1.1) and
    # 0.003, 0.005, 0.22 with sigma_i = 2 on every level (level 2 is slightly biased then)
    [(256.0, (0.01, 0.06, 0.06)), (None, (0.01, 0.01, 0.3))],
)
def test_detect_pyramid_finds_the_junctions_on_every_level(side_per_sigma_i, tolerances):
    corners = corner_image((512, 512), 4, kind="x", spacing=64, edge_sigma=1.0)
    points = detect_pyramid(build_pyramid(corners.image), FoerstnerOptions(side_per_sigma_i=side_per_sigma_i))
    assert [p.level for p in points] == [0, 1, 2]
    for p, tolerance in zip(points, tolerances):
        _, d = nearest(corners.xy, p.xy_level0())
        assert (d < tolerance).all(), (p.level, d.max())


# ---------------------------------------------------------------------------- scales of small levels


def test_for_level_keeps_large_levels_and_shrinks_the_scale_of_small_ones():
    o = FoerstnerOptions()
    for shape in ((2048, 3072), (1024, 1536), (512, 768), (480, 640), (512, 512)):
        assert o.for_level(shape) == o
    level = o.for_level((256, 384))  # fountain-P11 level 3: sqrt(H W) / 256 = 1.22
    assert level.sigma_i == pytest.approx(math.sqrt(256 * 384) / 256.0, rel=1e-12)
    assert level.nms_radius == 1 and level.window_radius == 4
    assert level.max_points == o.max_points and level.sigma_d == o.sigma_d
    for shape in ((128, 192), (64, 96), (240, 320), (120, 160)):  # sqrt(H W) / 256 below 1.1
        assert o.for_level(shape).sigma_i == 1.1 and o.for_level(shape).nms_radius == 1
    assert o.for_level((300, 400)).sigma_i == pytest.approx(math.sqrt(300 * 400) / 256.0, rel=1e-12)
    wide = FoerstnerOptions(sigma_i=3.0, nms_radius=4, min_sigma_i=1.5)
    assert wide.for_level((64, 96)).sigma_i == 1.5 and wide.for_level((64, 96)).nms_radius == 2
    assert FoerstnerOptions(side_per_sigma_i=None).for_level((64, 96)).sigma_i == 2.0


def test_detect_pyramid_uses_the_level_options():
    corners = corner_image((512, 512), 4, kind="x", spacing=64, edge_sigma=1.0)
    pyramid = build_pyramid(corners.image)
    options, sigma = FoerstnerOptions(), 2.0 * GREY
    points = detect_pyramid(pyramid, options, noise_sigma=sigma)
    for level, p in enumerate(points):
        q = detect(pyramid[level], options.for_level(pyramid.shapes[level]), noise_sigma=sigma,
                   noise_kernel=pyramid_noise_kernel(level, pyramid.sigma), level=level)
        np.testing.assert_array_equal(p.xy, q.xy)
        np.testing.assert_array_equal(p.cov, q.cov)


def test_small_levels_get_more_points_at_the_same_repeatability():
    """A 768 x 512 textured pair under a 5-degree similarity: levels 1 to 3 (384 x 256 to 96 x 64).

    Measured (points, repeatability within 1 px, repeated): with the scale rule 1212 / 0.77 / 923,
    376 / 0.75 / 277, 86 / 0.73 / 61; with sigma_i = 2 on every level 515 / 0.81 / 412,
    153 / 0.74 / 109, 28 / 0.82 / 23; level 0 is the same."""
    shape = (512, 768)
    texture = make_texture((-64.0, -64.0, 832.0, 576.0), 5)
    t = similarity_transform((383.5, 255.5), 5.0, 0.95)
    rng = np.random.default_rng(9)
    p1 = build_pyramid(render(texture, shape) + rng.normal(0.0, GREY, shape))
    p2 = build_pyramid(render(texture, shape, t) + rng.normal(0.0, GREY, shape))
    assert p1.shapes[-1] == (64, 96)
    results = {}
    for rule in (256.0, None):
        options = FoerstnerOptions(side_per_sigma_i=rule)
        a, b = detect_pyramid(p1, options), detect_pyramid(p2, options)
        per_level = []
        for level in range(len(p1)):
            scale = np.diag([2.0**-level, 2.0**-level, 1.0])
            scale[:2, 2] = 0.5 * 2.0**-level - 0.5  # level_to_level as a matrix
            mapped = apply_transform(scale @ t @ np.linalg.inv(scale), a[level].xy)
            h, w = p1.shapes[level]
            inside = (mapped[:, 0] > 4) & (mapped[:, 0] < w - 5) & (mapped[:, 1] > 4) & (mapped[:, 1] < h - 5)
            _, d = nearest(mapped[inside], b[level].xy)
            per_level.append((a[level], (d < 1.0).mean(), (d < 1.0).sum()))
        results[rule] = per_level
    ours, fixed = results[256.0], results[None]
    np.testing.assert_array_equal(ours[0][0].xy, fixed[0][0].xy)
    for level in (1, 2, 3):
        (p, rate, repeated), (p_fixed, rate_fixed, repeated_fixed) = ours[level], fixed[level]
        assert len(p) >= 2.0 * len(p_fixed), level
        assert repeated >= 2.0 * repeated_fixed, level
        assert 0.65 < rate < 0.9 and rate > rate_fixed - 0.15, (level, rate, rate_fixed)
    assert len(ours[3][0]) > 60


# ---------------------------------------------------------------------------- against a float64 reference


def reference_detect(image: np.ndarray, options: FoerstnerOptions, noise_sigma: float, kernel) -> dict:
    """A straightforward float64 implementation of the documented pipeline (one point at a time).

    Valid for fewer than 1024 candidates (one chunk of the batched implementation) and no
    ``max_points`` cut; returns the accepted points strongest first.
    """
    gx, gy = gradients(image, options.sigma_d)
    w, q = interest_maps(image, options)
    height, width = image.shape
    # candidates: largest w in the disk, ties to the first in raster order, thresholds, border
    r = options.nms_radius
    padded = np.pad(w, r, constant_values=-np.inf)
    is_max = np.ones_like(w, dtype=bool)
    for oy in range(-r, r + 1):
        for ox in range(-r, r + 1):
            if (oy, ox) == (0, 0) or ox * ox + oy * oy > r * r:
                continue
            other = padded[r + oy : r + oy + height, r + ox : r + ox + width]
            is_max &= (w > other) if (oy < 0 or (oy == 0 and ox < 0)) else (w >= other)
    w_min = options.precision_factor * noise_w(noise_sigma, options.sigma_d, kernel)
    b = options.effective_border
    inner = np.zeros_like(is_max)
    inner[b : height - b, b : width - b] = True
    rows, cols = np.nonzero(is_max & inner & (w >= w_min) & (w > 0.0) & (q >= options.q_min))
    order = np.argsort(-w[rows, cols], kind="stable")
    rows, cols = rows[order], cols[order]
    assert len(rows) < 1024

    s2, cut2 = options.sigma_i**2, (3.0 * options.sigma_i) ** 2
    half = options.window_radius + 1
    pad = half + int(math.ceil(options.max_shift)) + 2
    gxp, gyp = np.pad(gx, pad), np.pad(gy, pad)

    def system(x0):
        c = np.round(x0).astype(int)
        ys, xs = np.mgrid[c[1] - half : c[1] + half + 1, c[0] - half : c[0] + half + 1]
        g = np.stack([gxp[ys + pad, xs + pad], gyp[ys + pad, xs + pad]], -1)
        rv = np.stack([xs - x0[0], ys - x0[1]], -1)
        r2 = (rv**2).sum(-1)
        wts = np.exp(-0.5 * r2 / s2) * (r2 <= cut2)
        gr = (g * rv).sum(-1)
        n = np.einsum("ij,ija,ijb->ab", wts, g, g)
        f = np.einsum("ij,ij,ija->a", wts, gr, g)
        a = n - np.einsum("ij,ij,ija,ijb->ab", wts, gr, g, rv) / s2
        u = wts[..., None, None] * (gr[..., None, None] * np.eye(2) + g[..., :, None] * rv[..., None, :])
        return n, f, a, u, wts, g

    smooth, deriv = noise_filters(options.sigma_d, kernel)
    k_gx, k_gy = np.outer(smooth, deriv), np.outer(deriv, smooth)  # (rows y, columns x)
    limit = options.max_shift + 0.5
    xy, cov, orientation, w_out, q_out = [], [], [], [], []
    for row, col in zip(rows, cols):
        pixel = np.array([col, row], dtype=np.float64)
        x, ok, step = pixel.copy(), True, np.zeros(2)
        for it in range(SUBPIXEL_ITERATIONS):
            n, f, a, _, _, _ = system(x)
            m = n if it < 3 else a
            if abs(np.linalg.det(m)) <= 1e-12 * (abs(m[0, 0]) + abs(m[1, 1])) ** 2:
                ok = False
                break
            step = np.linalg.solve(m, f)
            shift = x + step - pixel
            if it >= 6 and (np.abs(shift) > limit).any():  # drifted away
                ok = False
                break
            x = pixel + np.clip(shift, -limit, limit)
        inside = -0.5 <= x[0] <= width - 0.5 and -0.5 <= x[1] <= height - 0.5
        if not (ok and np.linalg.norm(step) <= 1e-3 and np.linalg.norm(x - pixel) <= options.max_shift and inside):
            continue
        n, _, a, u, wts, g = system(x)
        v = [convolve2d(u[..., i, 0], k_gx) + convolve2d(u[..., i, 1], k_gy) for i in range(2)]
        m = np.array([[(v[i] * v[j]).sum() for j in range(2)] for i in range(2)])
        a_inv = np.linalg.inv(a)
        c = noise_sigma**2 * a_inv @ m @ a_inv.T
        if np.sqrt(np.linalg.eigvalsh(c)[1]) > options.max_std:
            continue
        theta = 0.5 * math.atan2(2.0 * n[0, 1], n[0, 0] - n[1, 1])
        mean_g = np.einsum("ij,ija->a", wts, g)
        if mean_g @ [math.cos(theta), math.sin(theta)] < 0.0:
            theta += math.pi
        xy.append(x), cov.append(c), orientation.append(theta - 2.0 * math.pi if theta > math.pi else theta)
        w_out.append(w[row, col]), q_out.append(q[row, col])
    xy = np.array(xy)
    # one chunk: a point is dropped if a stronger point that passed is within DUPLICATE_DISTANCE
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    keep = ~np.any(np.triu(d < DUPLICATE_DISTANCE, 1), axis=0)
    return {k: np.array(v)[keep] for k, v in
            (("xy", xy), ("cov", cov), ("orientation", orientation), ("w", w_out), ("q", q_out))}


@pytest.mark.parametrize("level", [0, 1])
def test_fast_path_equals_a_float64_reference(texture, level):
    """Level 0: a 200 x 200 texture with white noise; level 1: its pyramid level (shaped noise).

    Measured (float32 gradients and iteration against float64): positions within 4e-6 px
    (median 4e-7), covariances within 8e-6 relative, orientations within 1.2e-4 degrees."""
    image = render(texture, (200, 200)) + np.random.default_rng(10).normal(0.0, 2.0 * GREY, (200, 200))
    kernel = None
    if level:
        image, kernel = np.asarray(build_pyramid(image, top_size=50.0)[1]), pyramid_noise_kernel(1)
    options = FoerstnerOptions(max_points=100000)
    sigma = 2.0 * GREY
    fast = detect(image, options, noise_sigma=sigma, noise_kernel=kernel)
    ref = reference_detect(image, options, sigma, kernel)
    # two code paths (float32 against float64): a maximum at one of the thresholds (q_min, w_min, the
    # NMS, max_shift, the duplicate distance) may go either way, by rounding; none does here
    assert abs(len(fast) - len(ref["xy"])) <= 2 and len(fast) > (150 if level == 0 else 40)
    j, d = nearest(ref["xy"], fast.xy)
    same = d < 1e-3  # the same point (distinct points are DUPLICATE_DISTANCE apart at least)
    assert same.sum() >= len(ref["xy"]) - 2 and len(np.unique(j[same])) == same.sum()  # one to one
    j, d, ref = j[same], d[same], {k: v[same] for k, v in ref.items()}
    assert d.max() < 2e-5 and np.median(d) < 2e-6
    scale = np.abs(ref["cov"]).max(axis=(1, 2))[:, None, None]
    assert (np.abs(fast.cov[j] - ref["cov"]) / scale).max() < 5e-5
    assert angle_diff_deg(fast.orientation[j], ref["orientation"]).max() < 1e-3
    np.testing.assert_allclose(fast.w[j], ref["w"], rtol=1e-5)
    np.testing.assert_allclose(fast.q[j], ref["q"], rtol=0, atol=1e-5)


def test_noise_estimate_of_a_large_image_is_sampled():
    """Above NOISE_SAMPLE_PIXELS a grid of tiles is used: the same estimate within the sampling error."""
    rng = np.random.default_rng(11)
    sigma = 0.01
    ys, xs = np.mgrid[0:900, 0:1200]
    image = 0.3 + 0.4 * ((xs // 150 + ys // 150) % 2) + 1e-4 * xs + rng.normal(0.0, sigma, (900, 1200))
    assert image.size > 2 * NOISE_SAMPLE_PIXELS
    sampled = estimate_noise(image)
    # the documented estimator over the whole interior
    response = convolve(image, np.outer([1.0, -2.0, 1.0], [1.0, -2.0, 1.0]), mode="mirror")[3:-3, 3:-3]
    gx, gy = gradients(image, 1.0)
    g2 = (gx * gx + gy * gy)[3:-3, 3:-3]
    full = 1.4826 * np.median(np.abs(response[g2 <= np.median(g2)])) / 6.0
    assert abs(full / sigma - 1.0) < 0.01
    assert abs(sampled / full - 1.0) < 0.02


# ---------------------------------------------------------------------------- batched internals


def _texture_gradients(texture, shape=(160, 224), seed=12):
    """Float32 gradients of a noisy texture, as :func:`detect` computes them."""
    image = render(texture, shape) + np.random.default_rng(seed).normal(0.0, 2.0 * GREY, shape)
    gray32 = image.astype(np.float32)
    gx, gy = np.empty_like(gray32), np.empty_like(gray32)
    foerstner._gradients_into(gray32, 0.7, gx, gy)
    return image, gx, gy


def test_patch_gathers_are_the_padded_gradients(texture):
    """Both gathers return exactly the zero-padded gradients around each pixel, also beyond the image edge."""
    _, gx, gy = _texture_gradients(texture)
    pad, half = 12, 6
    grads = foerstner._padded_gradients(gx, gy, pad)
    rng = np.random.default_rng(13)
    h, w = gx.shape
    centers = np.stack([rng.integers(-pad + half, w + pad - half, 300), rng.integers(-pad + half, h + pad - half, 300)], -1)
    px, py = np.pad(gx, pad), np.pad(gy, pad)
    ref_x = np.stack([px[y + pad - half : y + pad + half + 1, x + pad - half : x + pad + half + 1] for x, y in centers])
    ref_y = np.stack([py[y + pad - half : y + pad + half + 1, x + pad - half : x + pad + half + 1] for x, y in centers])
    a, b = grads.gather(centers, half)
    assert a.dtype == np.float64 and a.shape == (300, 13, 13)
    np.testing.assert_array_equal(a, ref_x)
    np.testing.assert_array_equal(b, ref_y)
    c, d = grads.gather_columns(centers, half)
    assert c.dtype == np.float32 and c.shape == (169, 300)
    np.testing.assert_array_equal(c, ref_x.reshape(300, -1).T)
    np.testing.assert_array_equal(d, ref_y.reshape(300, -1).T)
    assert np.abs(ref_x).max() > 0.01  # patches with signal, and zeros beyond the edge
    assert (ref_x == 0.0).mean() > 0.01


def _system_rounding_bounds(gx, gy, offset, half, sigma_i):
    """How far :func:`_system` and :func:`_system_columns` may differ on the patch columns ``gx``, ``gy``
    ``(P^2, N)``: bounds on ``N`` (N, 2, 2), ``F`` (N, 2) and ``A`` (N, 2, 2).

    Both take the moments ``m = sum_k W_k P_k b_k`` (``P^2`` terms: ``P`` the gradient products, ``b`` the
    monomials ``1, ox, oy, ox^2, ox oy, oy^2``) from BLAS products with other operand layouts, which may
    sum in another order or with another kernel (in float32 they differed by 1.5e-5, 5.6e-6 relative, on
    another machine). Each is within ``gamma_K sum_k |W_k P_k b_k|`` of the exact sum, ``gamma_K = K u /
    (1 - K u)`` for the unit roundoff ``u`` of the dtype (Higham, Accuracy and Stability of Numerical
    Algorithms, 2nd ed., sec. 3.1), so the two differ by at most twice that; ``K = P^2 + 8`` also covers
    the rounding of the products ``W_k P_k`` and of the float64 shift to moments about the estimate,
    whose linear combinations carry the bounds with the absolute values of their coefficients.
    """
    u = np.finfo(gx.dtype).eps / 2.0
    k = gx.shape[0] + 8
    gamma = k * u / (1.0 - k * u)
    g = np.abs(np.stack([gx * gx, gx * gy, gy * gy]).astype(np.float64))  # (3, P^2, N)
    w = np.abs(foerstner._weights_columns(offset, half, sigma_i))  # (P^2, N)
    e = 2.0 * gamma * np.einsum("pkn,kn,kb->pnb", g, w, np.abs(foerstner._moment_basis(half)))  # (3, N, 6)
    dx, dy = np.abs(offset[:, 0]), np.abs(offset[:, 1])
    e0, ex, ey = e[..., 0], e[..., 1], e[..., 2]
    s10, s01 = ex + dx * e0, ey + dy * e0
    s20 = e[..., 3] + 2.0 * dx * ex + dx * dx * e0
    s11 = e[..., 4] + dx * ey + dy * ex + dx * dy * e0
    s02 = e[..., 5] + 2.0 * dy * ey + dy * dy * e0
    xx, xy, yy = 0, 1, 2
    bound_n = np.stack([np.stack([e0[xx], e0[xy]], -1), np.stack([e0[xy], e0[yy]], -1)], -2)
    bound_f = np.stack([s10[xx] + s01[xy], s10[xy] + s01[yy]], -1)
    dw = np.stack([np.stack([s20[xx] + s11[xy], s11[xx] + s02[xy]], -1),
                   np.stack([s20[xy] + s11[yy], s11[xy] + s02[yy]], -1)], -2)
    return bound_n, bound_f, bound_n + dw / sigma_i**2


def _assert_within(actual, expected, bound, name):
    assert actual.shape == expected.shape == bound.shape, name
    excess = (np.abs(actual - expected) / bound).max()
    assert excess <= 1.0, f"{name}: differs by {excess:.3g} times its rounding bound"


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_window_weights_and_batched_system(dtype):
    """The weights are the truncated Gaussian of the module docstring; the batched (points last) system
    is :func:`_system` within the rounding of their sums (:func:`_system_rounding_bounds`), for both
    the fixed-point and the Newton matrix."""
    rng = np.random.default_rng(14)
    n, half, sigma_i = 257, 6, 2.0
    offset = rng.uniform(-0.99, 0.99, (n, 2))
    wts = foerstner._weights_columns(offset, half, sigma_i, dtype)
    assert wts.dtype == dtype and wts.shape == (169, n)
    o = np.arange(-half, half + 1, dtype=np.float64)
    oy, ox = (a.ravel() for a in np.meshgrid(o, o, indexing="ij"))
    r2 = (ox[:, None] - offset[:, 0]) ** 2 + (oy[:, None] - offset[:, 1]) ** 2
    ref = np.exp(-0.5 * r2 / sigma_i**2) * (r2 <= (3.0 * sigma_i) ** 2)
    np.testing.assert_allclose(wts, ref, rtol=2e-6 if dtype == np.float32 else 1e-14, atol=0.0)
    assert 100 < (ref > 0).sum(axis=0).min() <= (ref > 0).sum(axis=0).max() < 169  # the disk cuts the corners

    gx, gy = rng.normal(0.0, 1.0, (2, 169, n)).astype(dtype)
    nmat, f, a = foerstner._system(foerstner._products(gx.T.reshape(n, 13, 13), gy.T.reshape(n, 13, 13)), offset, half, sigma_i)
    fixed, f1 = foerstner._system_columns(gx, gy, offset, half, sigma_i, False)
    newton, f2 = foerstner._system_columns(gx, gy, offset, half, sigma_i, True)
    # two BLAS products (other operand layouts): the same values within the rounding of their sums
    # (with the float32 sums correctly rounded instead of BLAS's: at most 3 % of the bounds)
    bound_n, bound_f, bound_a = _system_rounding_bounds(gx, gy, offset, half, sigma_i)
    assert (bound_n < 1e-4 * np.abs(nmat).max()).all()  # float32: 2e-5 of the sums of |terms|
    _assert_within(fixed.transpose(2, 0, 1), nmat, bound_n, "N")
    _assert_within(newton.transpose(2, 0, 1), a, bound_a, "A")
    _assert_within(f1.T, f, bound_f, "F (fixed point)")
    _assert_within(f2.T, f, bound_f, "F (Newton)")
    np.testing.assert_array_equal(f1, f2)  # the same code on the same values
    assert np.abs(a - nmat).max() > 1e-3 * np.abs(nmat).max()  # the Newton matrix is another one
    # the same elementwise float64 operations in the same order (no sums, no BLAS): the same bits
    x, regular = foerstner._solve2_columns(newton, f2)
    y, regular2 = foerstner._solve2(newton.transpose(2, 0, 1), f2.T)
    np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(regular, regular2)
    assert regular.all()


def test_w_map_in_bands_equals_the_formula():
    """Several bands of rows (and a last short one): the same values as the formula on the whole map."""
    rng = np.random.default_rng(15)
    shape = (700, 1000)
    assert shape[0] * shape[1] > 2 * foerstner._BAND_ELEMENTS
    g = rng.normal(size=(4,) + shape)  # sums of two gradient products: positive semi-definite
    nxx, nxy, nyy = g[0] ** 2 + g[2] ** 2, g[0] * g[1] + g[2] * g[3], g[1] ** 2 + g[3] ** 2
    nxx[:5, :7] = nxy[:5, :7] = nyy[:5, :7] = 0.0  # tr N = 0 gives w = 0
    det = np.maximum(nxx * nyy - nxy * nxy, 0.0)
    ref = det / np.maximum(nxx + nyy, np.finfo(np.float64).tiny)
    for dtype in (np.float64, np.float32):
        w = foerstner._w_map(*(a.astype(dtype) for a in (nxx, nxy, nyy)))
        assert w.dtype == dtype
        # float64: the formula's elementwise operations in the same order (no sums), each correctly
        # rounded, so the same bits on any IEEE machine; float32: rounded inputs, 1e-4 relative
        np.testing.assert_allclose(w, ref, rtol=0 if dtype == np.float64 else 1e-4, atol=1e-6 if dtype == np.float32 else 0)
    assert (ref[:5, :7] == 0).all() and ref.min() >= 0.0 and ref.max() > 1.0


@pytest.mark.parametrize("radius, border", [(2, 4), (2, 0), (1, 1), (3, 2)])
def test_maxima_with_plateaus_match_a_direct_suppression(radius, border):
    """Quantized values make plateaus: the first pixel in raster order of each is kept, as a direct loop does."""
    rng = np.random.default_rng(16)
    w = np.round(rng.uniform(0.0, 1.0, (60, 80)) * 12.0) / 12.0
    rows, cols = foerstner._maxima(w.astype(np.float32), radius, 0.2, border)
    h, wd = w.shape
    expected = []
    for y in range(border, h - border):
        for x in range(border, wd - border):
            if w[y, x] < 0.2 or w[y, x] <= 0.0:
                continue
            best = True
            for oy in range(-radius, radius + 1):
                for ox in range(-radius, radius + 1):
                    yy, xx = y + oy, x + ox
                    if (oy, ox) == (0, 0) or ox * ox + oy * oy > radius * radius or not (0 <= yy < h and 0 <= xx < wd):
                        continue
                    earlier = oy < 0 or (oy == 0 and ox < 0)
                    if w[yy, xx] > w[y, x] or (earlier and w[yy, xx] == w[y, x]):
                        best = False
            if best:
                expected.append((y, x))
    assert len(expected) > 50
    np.testing.assert_array_equal(np.stack([rows, cols], -1), np.array(expected))


def test_refinement_is_per_point_and_independent_of_the_batch(texture):
    """A batch of a multiple of 512 maxima (padded inside) gives each point what a larger batch gives it."""
    image, gx, gy = _texture_gradients(texture, (256, 320))
    options = FoerstnerOptions()
    rows, cols, _, _ = foerstner._candidates(gx, gy, 1e-7, options)
    assert len(rows) > 600
    grads = foerstner._padded_gradients(gx, gy, foerstner._patch_reach(options))
    pixels = np.stack([cols, rows], -1)
    a_center, a_ok = foerstner._refine(grads, pixels[:512], options)
    b_center, b_ok = foerstner._refine(grads, pixels[:601], options)
    # Each point's arithmetic is the same in both batches, but its BLAS products have other shapes (and
    # the settled points are compacted away, so the batches differ at every iteration): BLAS may pick
    # another kernel, which sums in another order. The float32 iterations then differ by their rounding,
    # and both are polished to the same float64 root (steps below 1e-5 px leave errors of the order of
    # their square). Measured with the float32 products correctly rounded instead (another summation):
    # 7e-11 px at most, and no point's convergence changed among 4000.
    assert (a_ok != b_ok[:512]).sum() <= 2  # a point at a convergence limit may flip
    both = a_ok & b_ok[:512]
    np.testing.assert_allclose(a_center[both], b_center[:512][both], rtol=0, atol=1e-8)
    assert 0.3 < a_ok.mean() < 0.95


def test_duplicates_across_chunks_match_a_test_of_all_pairs():
    """Points added chunk by chunk (strongest first): a point within DUPLICATE_DISTANCE of a kept or a
    stronger point of its chunk is dropped, as a test of all pairs of the kept and new points drops it."""
    rng = np.random.default_rng(17)
    shape = (40, 60)
    kept = foerstner._KeptPoints(shape)
    reference = np.zeros((0, 2))
    dropped = 0
    for _ in range(6):
        xy = rng.uniform(-0.5, [shape[1] - 0.5, shape[0] - 0.5], (150, 2))
        xy[1::7] = xy[::7][: len(xy[1::7])] + rng.uniform(-0.4, 0.4, (len(xy[1::7]), 2))  # near pairs
        dup = kept.duplicates(xy)
        kept.add(xy[~dup])
        both = np.concatenate([reference, xy])
        d = np.linalg.norm(both[:, None] - both[None], axis=2)
        first = ~np.any(np.triu(d <= DUPLICATE_DISTANCE, 1), axis=0)
        np.testing.assert_array_equal(~dup, first[len(reference):])
        reference = both[first]
        dropped += dup.sum()
    assert len(reference) == len(kept.xy) and dropped > 100
    np.testing.assert_array_equal(np.sort(kept.xy, axis=0), np.sort(reference, axis=0))
