"""Tests of matching.lsm on seeded synthetic texture pairs built here.

Test images: smoothed random noise at several scales on a 4x supersampled grid, mapped by a known
affine ``x2 = M x1 + t`` with a cubic spline (scipy) and box-averaged to pixels. Not with
``cv2.warpAffine(INTER_CUBIC)``: its kernel is biased by up to 0.045 (supersampled) pixels at some
sub-pixel shifts, i.e. 0.01 px of error in the ground truth.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from matching import lsm
from matching.lsm import LsmOptions, SplineImage, interpolated_noise_factor, least_squares_match, sample_spline
from texture_warps import noise_texture, render

NOISE = 2.0 / 255.0  # grey levels of [0, 1]


# --------------------------------------------------------------------------- test images


def texture(rng: np.random.Generator, shape: tuple[int, int], sigmas=(1.0, 2.0, 4.0)) -> np.ndarray:
    """Supersampled texture: sum of smoothed noises, sigmas in output pixels, grey ~0.5 +- 0.13."""
    return noise_texture(rng, shape, tuple(zip(sigmas, (1.0, 0.7, 0.5, 0.4))), normalize_components=True)


def affine(rot_deg: float = 0.0, scale: float = 1.0, shear: float = 0.0) -> np.ndarray:
    c, s = np.cos(np.radians(rot_deg)), np.sin(np.radians(rot_deg))
    return scale * np.array([[c, -s], [s, c]]) @ np.array([[1.0, shear], [0.0, 1.0]])


def pair(seed: int, M: np.ndarray, shift, shape=(160, 160)):
    """Noise-free pair and the map (M, t) about the image centre plus ``shift``."""
    rng = np.random.default_rng(seed)
    hi = texture(rng, shape)
    c = np.array([shape[1], shape[0]]) / 2.0
    t = c - M @ c + np.asarray(shift, dtype=np.float64)
    return render(hi, np.eye(2), np.zeros(2), shape), render(hi, M, t, shape), t


def grid_points(lo: float, hi: float, step: float, rng: np.random.Generator) -> np.ndarray:
    g = np.arange(lo, hi, step)
    xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    return xy + rng.uniform(-0.5, 0.5, xy.shape)


SHIFT = np.array([2.37, -1.71])
AFFINE = affine(10.0, 1.1, 0.05)


@pytest.fixture(scope="module")
def shift_pair():
    return pair(1, np.eye(2), SHIFT)


@pytest.fixture(scope="module")
def affine_pair():
    return pair(2, AFFINE, SHIFT)


def add_noise(img: np.ndarray, seed: int) -> np.ndarray:
    return img + np.random.default_rng(seed).normal(0.0, NOISE, img.shape)


def nees(result, truth: np.ndarray) -> np.ndarray:
    e = result.x2 - truth
    return np.einsum("ni,nij,nj->n", e, np.linalg.inv(result.cov), e)


# --------------------------------------------------------------------------- interpolation


def test_spline_passes_through_pixels_and_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.random((40, 50)), (0, 0), 1.0)
    ij = np.stack(np.meshgrid(np.arange(2, 47), np.arange(2, 37)), -1).reshape(-1, 2).astype(float)
    v, _, inside = sample_spline(img, ij)
    assert inside.all()
    np.testing.assert_allclose(v, img[ij[:, 1].astype(int), ij[:, 0].astype(int)], atol=1e-6)
    xy = rng.uniform(2, 36, (200, 2))
    _, g, _ = sample_spline(img, xy)
    h = 1e-5
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        fd = (sample_spline(img, xy + e)[0] - sample_spline(img, xy - e)[0]) / (2 * h)
        np.testing.assert_allclose(g[:, k], fd, atol=1e-6)
    _, _, inside = sample_spline(img, np.array([[0.5, 10.0], [1.0, 10.0], [47.99, 10.0], [48.0, 10.0]]))
    assert inside.tolist() == [False, True, True, False]


def test_interpolated_noise_factor_against_monte_carlo():
    rng = np.random.default_rng(1)
    noise = rng.standard_normal((400, 400))
    for t in ([0.0, 0.0], [0.5, 0.5], [0.25, 0.8]):
        xy = np.stack(np.meshgrid(np.arange(20, 380, 3.0), np.arange(20, 380, 3.0)), -1).reshape(-1, 2) + t
        v, _, _ = sample_spline(noise, xy)
        predicted = interpolated_noise_factor(np.array(t))
        assert abs(v.var() / predicted - 1.0) < 0.05, (t, v.var(), predicted)
    assert interpolated_noise_factor(np.array([0.5, 0.5])) == pytest.approx(0.5717, abs=1e-3)


# --------------------------------------------------------------------------- derivatives


def test_jacobian_against_central_differences():
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.random((60, 60)), (0, 0), 1.5)
    coeffs = lsm.spline_coefficients(img)
    _, d, _ = lsm._template(img, np.array([[30.3, 29.6], [25.0, 33.2]]), 5)
    p = np.array([[30.7, 29.1, 1.05, 0.1, -0.08, 0.95, 1.2, 0.1], [25.4, 33.0, 0.9, 0.0, 0.05, 1.1, 0.8, -0.2]])

    def model(p):
        _, v, g, _ = lsm._sample(coeffs, p[:, :2], p[:, 2:6].reshape(-1, 2, 2), d)
        return p[:, 6:7] * v + p[:, 7:8], v, g

    _, v, g = model(p)
    Jt = lsm._jacobian(g, v, d, p[:, 6])
    h = 1e-6
    for k in range(lsm.N_PARAMS):
        e = np.zeros_like(p)
        e[:, k] = h
        fd = (model(p + e)[0] - model(p - e)[0]) / (2 * h)
        np.testing.assert_allclose(Jt[:, k], fd, atol=1e-6)


def test_noise_cost_gradient_against_central_differences():
    rng = np.random.default_rng(4)
    coeffs = np.zeros((60, 60))
    _, d, _ = lsm._template(coeffs, np.array([[30.3, 29.6]]), 5)
    wts = rng.uniform(0.5, 1.0, d.shape[2])
    p = np.array([[30.7, 29.1, 1.05, 0.1, -0.08, 0.95, 1.2, 0.1]])

    def cost(p):
        taps, v, _, _ = lsm._sample(coeffs, p[:, :2], p[:, 2:6].reshape(-1, 2, 2), d)
        k2, dk2 = lsm._noise_factors(taps, v.shape)
        return p[:, 6] ** 2 * (k2 @ wts), k2, dk2

    _, k2, dk2 = cost(p)
    grad = lsm._noise_gradient(k2, dk2, d, p[:, 6], wts)
    h = 1e-6
    for k in range(lsm.N_PARAMS):
        e = np.zeros_like(p)
        e[:, k] = h
        fd = (cost(p + e)[0] - cost(p - e)[0]) / (2 * h)
        np.testing.assert_allclose(grad[:, k], fd, rtol=1e-5, atol=1e-6)


def test_interpolation_gram_equals_explicit_matrix():
    """|K^T b|^2 from the local accumulation equals b^T K K^T b with K built from impulse images."""
    rng = np.random.default_rng(5)
    shape = (50, 50)
    x2, A = np.array([[24.3, 25.6]]), affine(20.0, 1.1)[None]
    d = rng.uniform(-5, 5, (1, 2, 30))
    taps, _, _, _ = lsm._sample(lsm.spline_coefficients(np.zeros(shape)), x2, A, d)
    K = np.empty((30, shape[0] * shape[1]))
    for j in range(K.shape[1]):
        impulse = np.zeros(shape)
        impulse.flat[j] = 1.0
        K[:, j] = lsm._sample(lsm.spline_coefficients(impulse), x2, A, d)[1][0]
    b = rng.standard_normal((1, 2, 30))
    np.testing.assert_allclose(lsm._interpolation_gram(taps, b)[0], b[0] @ K @ K.T @ b[0].T, rtol=1e-6)


def test_gradient_noise_normal_against_monte_carlo():
    """E[Jn^T Jn] of a Jacobian computed on pure noise matches the closed form."""
    rng = np.random.default_rng(6)
    shape = (60, 60)
    x2 = np.array([[15.3, 15.8], [44.6, 15.1], [15.9, 44.4], [44.2, 44.7]])
    A = np.broadcast_to(affine(15.0, 1.05), (4, 2, 2)).copy()
    _, d, _ = lsm._template(np.zeros(shape), np.array([[30.0, 30.0]] * 4), 4)
    gain, wts = np.full(4, 1.3), np.ones(d.shape[2])
    taps, _, _, _ = lsm._sample(lsm.spline_coefficients(np.zeros(shape)), x2, A, d)
    predicted = lsm._gradient_noise_normal(taps, d, gain, wts)
    acc = np.zeros_like(predicted)
    runs = 300
    for _ in range(runs):
        _, v, g, _ = lsm._sample(lsm.spline_coefficients(rng.standard_normal(shape)), x2, A, d)
        Jt = lsm._jacobian(g, v, d, gain)
        Jt[:, 7] = 0.0  # the offset column carries no noise
        acc += Jt @ Jt.transpose(0, 2, 1)
    mean = acc.sum(0) / (4 * runs)
    scale = np.sqrt(np.outer(np.diag(mean), np.diag(mean))) + 1e-12
    np.testing.assert_allclose(mean[:7, :7] / scale[:7, :7], predicted.mean(0)[:7, :7] / scale[:7, :7], atol=0.06)


# --------------------------------------------------------------------------- accuracy


def test_recovers_subpixel_shift(shift_pair):
    im1, im2, t = shift_pair
    rng = np.random.default_rng(10)
    x1 = grid_points(20, 140, 10, rng)
    truth = x1 + t
    start = truth + rng.uniform(-1.0, 1.0, truth.shape)
    res = least_squares_match(im1, im2, x1, start)
    assert res.success.all()
    assert np.abs(res.x2 - truth).max() <= 0.02
    np.testing.assert_allclose(res.A, np.broadcast_to(np.eye(2), res.A.shape), atol=5e-3)
    np.testing.assert_allclose(res.gain, 1.0, atol=0.01)
    np.testing.assert_allclose(res.offset, 0.0, atol=0.01)
    assert (res.ccc > 0.999).all() and (res.ccc <= 1.0).all()

    noisy = least_squares_match(add_noise(im1, 11), add_noise(im2, 12), x1, start)
    assert noisy.success.all()
    assert np.abs(noisy.x2 - truth).max() <= 0.1
    assert np.median(noisy.noise) == pytest.approx(NOISE, rel=0.1)
    assert ((noisy.sigma > 0.005) & (noisy.sigma < 0.05)).all()


def test_recovers_affine_distortion(affine_pair):
    im1, im2, t = affine_pair
    rng = np.random.default_rng(20)
    x1 = grid_points(35, 125, 10, rng)
    truth = x1 @ AFFINE.T + t
    start = truth + rng.uniform(-1.0, 1.0, truth.shape)  # A starts at the identity
    for a, b, tol in ((im1, im2, 0.02), (add_noise(im1, 21), add_noise(im2, 22), 0.1)):
        res = least_squares_match(a, b, x1, start)
        assert res.success.all()
        assert np.abs(res.x2 - truth).max() <= tol
        np.testing.assert_allclose(res.A, np.broadcast_to(AFFINE, res.A.shape), atol=0.01)


def test_covariance_is_calibrated(shift_pair, affine_pair):
    """Mean e^T cov^-1 e over 1000 matches (2 geometries x 5 noise seeds x 100 points) is 2 +- 20%.

    The textbook covariance (``noise_model="white"``) is over-confident on sub-pixel translations:
    interpolation averages image 2's noise, so s0 underestimates it, and the plain least-squares
    estimate is biased towards half-pixel positions (see the matching.lsm docstring)."""
    rng = np.random.default_rng(30)
    values, white = [], []
    for (im1, im2, t), M, lo, hi in ((shift_pair, np.eye(2), 20, 140), (affine_pair, AFFINE, 35, 125)):
        for seed in range(5):
            x1 = grid_points(lo, hi, (hi - lo) / 10, rng)
            truth = x1 @ M.T + t
            start = truth + rng.uniform(-0.5, 0.5, truth.shape)
            a, b = add_noise(im1, 100 + seed), add_noise(im2, 200 + seed)
            res = least_squares_match(a, b, x1, start)
            assert res.converged.all()
            values.append(nees(res, truth))
            if M is not AFFINE:
                white.append(nees(least_squares_match(a, b, x1, start, options=LsmOptions(noise_model="white")), truth))
    values = np.concatenate(values)
    assert len(values) == 1000
    assert 1.6 <= values.mean() <= 2.4, values.mean()
    assert 1.6 <= values[:500].mean() <= 2.4 and 1.6 <= values[500:].mean() <= 2.4
    assert np.concatenate(white).mean() > 2.5


def test_gaussian_weighting_is_accurate_and_calibrated(affine_pair):
    im1, im2, t = affine_pair
    rng = np.random.default_rng(40)
    opt = LsmOptions(patch_size=21, gaussian_sigma=5.0)
    values = []
    for seed in range(4):
        x1 = grid_points(40, 120, 10, rng)
        truth = x1 @ AFFINE.T + t
        res = least_squares_match(add_noise(im1, 300 + seed), add_noise(im2, 400 + seed), x1,
                                  truth + rng.uniform(-0.5, 0.5, truth.shape), options=opt)
        assert res.success.all()
        assert np.abs(res.x2 - truth).max() <= 0.1
        values.append(nees(res, truth))
    assert 1.5 <= np.concatenate(values).mean() <= 2.5


# --------------------------------------------------------------------------- rejection


def test_ccc_and_accuracy_filters_reject_wrong_matches(affine_pair):
    """Started on a different texture location, LSM either diverges or converges to a poor fit
    that the CCC >= 0.8 and sigma <= 0.1 px tests reject; started right, it succeeds."""
    im1, im2, t = affine_pair
    a, b = add_noise(im1, 50), add_noise(im2, 51)
    rng = np.random.default_rng(50)
    x1 = grid_points(40, 120, 5, rng)
    truth = x1 @ AFFINE.T + t
    angle = rng.uniform(0, 2 * np.pi, len(x1))
    wrong = truth + rng.uniform(8, 20, len(x1))[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    # plain Gauss-Newton (the default): more of the wrong starts converge to a poor fit
    # (over-relaxed steps make more of them diverge), which is what exercises the filters
    plain = {"max_relaxation": 1.0, "max_coarse_relaxation": 1.0}
    opt = LsmOptions(max_shift=4.0, **plain)
    res = least_squares_match(a, b, x1, wrong, options=opt)
    far = np.linalg.norm(res.x2 - truth, axis=1) > 1.0
    assert far.all()  # nothing found its way back to the truth
    assert not res.success.any()
    assert res.converged.sum() >= 5  # the filters, not only divergence, did the rejecting
    fits = res.converged
    assert ((res.ccc[fits] < 0.8) | (res.sigma[fits] > 0.1)).all()
    loose = least_squares_match(a, b, x1, wrong, options=LsmOptions(max_shift=4.0, ccc_min=-1.0, max_sigma=1e6, **plain))
    assert (loose.success == loose.converged).all() and loose.success.sum() == res.converged.sum()

    relaxed = LsmOptions(max_shift=4.0, max_relaxation=1.5, max_coarse_relaxation=1.2)
    for options in (opt, relaxed):  # started right, it succeeds (plain or over-relaxed)
        right = least_squares_match(a, b, x1, truth + rng.uniform(-1, 1, truth.shape), options=options)
        assert right.success.mean() >= 0.98


def test_unrelated_images_are_rejected(affine_pair):
    im1, _, _ = affine_pair
    other = render(texture(np.random.default_rng(60), im1.shape), np.eye(2), np.zeros(2), im1.shape)
    rng = np.random.default_rng(61)
    x1 = grid_points(30, 130, 8, rng)
    res = least_squares_match(im1, other, x1, x1 + rng.uniform(-1, 1, x1.shape))
    assert not res.success.any()


def test_points_near_the_border_fail_cleanly(shift_pair):
    im1, im2, t = shift_pair
    x1 = np.array([[3.0, 80.0], [80.0, 80.0], [80.0, 157.0], [150.0, 80.0]])
    x2 = x1 + t
    x2[3] = [158.5, 80.0]  # patch would leave image 2
    res = least_squares_match(im1, im2, x1, x2)
    assert res.success.tolist() == [False, True, False, False]
    assert np.isnan(res.cov[[0, 2, 3]]).all() and np.isnan(res.sigma[[0, 2, 3]]).all()
    empty = least_squares_match(im1, im2, np.zeros((0, 2)), np.zeros((0, 2)))
    assert empty.x2.shape == (0, 2) and empty.success.shape == (0,)


def test_arguments_are_validated(shift_pair):
    im1, im2, _ = shift_pair
    for bad in ({"patch_size": 14}, {"patch_size": 3}, {"ccc_min": 1.5}, {"max_sigma": 0.0},
                {"gaussian_sigma": -1.0}, {"scale_range": (2.0, 1.0)}, {"noise_model": "pink"},
                {"max_iterations": 0}, {"block_size": 0}, {"coarse_step": 0}, {"coarse_tolerance": 0.0},
                {"max_relaxation": 0.9}, {"max_coarse_relaxation": 5.0}):
        with pytest.raises(ValueError):
            LsmOptions(**bad)
    with pytest.raises(ValueError, match="x2"):
        least_squares_match(im1, im2, np.zeros((3, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="A"):
        least_squares_match(im1, im2, np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 3, 3)))
    with pytest.raises(ValueError, match="image2"):
        least_squares_match(im1, im2[..., None], np.zeros((3, 2)), np.zeros((3, 2)))


# --------------------------------------------------------------------------- precomputed spline, blocks


def _assert_same_results(a, b) -> None:
    for field in ("x2", "A", "gain", "offset", "ccc", "cov", "sigma", "noise"):
        np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=1e-9, atol=1e-12, err_msg=field)
    for field in ("iterations", "converged", "success"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def test_spline_image_gives_the_same_results_and_is_immutable(affine_pair):
    im1, im2, t = affine_pair
    rng = np.random.default_rng(80)
    a, b = add_noise(im1, 81), add_noise(im2, 82)
    x1 = grid_points(35, 125, 10, rng)
    start = x1 @ AFFINE.T + t + rng.uniform(-1, 1, x1.shape)
    spline = SplineImage.from_image(b)
    assert spline.coefficients.dtype == np.float32  # as LSM samples them: single precision
    err = np.abs(spline.coefficients - lsm.spline_coefficients(b))
    assert 0 < err.max() < 1e-5  # rounded, not recomputed differently
    for opt in (LsmOptions(), LsmOptions(gaussian_sigma=4.0), LsmOptions(noise_model="white")):
        res = least_squares_match(a, b, x1, start, options=opt)
        assert res.success.mean() > 0.9
        _assert_same_results(least_squares_match(a, spline, x1, start, options=opt), res)
    before = spline.coefficients.copy()
    b[:] = 0.0  # later changes of the source image are not seen
    np.testing.assert_array_equal(spline.coefficients, before)
    with pytest.raises(ValueError):
        spline.coefficients[0, 0] = 1.0
    with pytest.raises(ValueError, match="image"):
        SplineImage.from_image(np.zeros((3, 50)))


def test_results_do_not_depend_on_the_block_size(affine_pair):
    im1, im2, t = affine_pair
    rng = np.random.default_rng(90)
    a, b = add_noise(im1, 91), add_noise(im2, 92)
    x1 = np.vstack([grid_points(35, 125, 10, rng), [[1.0, 80.0], [150.0, 3.0]]])  # two templates outside
    start = x1 @ AFFINE.T + t + rng.uniform(-1, 1, x1.shape)
    start[5] += 30.0  # diverges
    ref = least_squares_match(a, b, x1, start, options=LsmOptions(patch_size=25))
    assert ref.success.sum() > 0.8 * len(x1) and not ref.converged[[5, -2, -1]].any()
    for block in (1, 7, 1000):
        _assert_same_results(least_squares_match(a, b, x1, start, options=LsmOptions(patch_size=25, block_size=block)),
                             ref)


def _perturbed_grid(affine_pair, seed: int):
    """Noisy copies of the affine pair (seeds ``seed + 1``, ``seed + 2``), a grid of template centres,
    their true positions in image 2 and starts up to 1.5 px off: ``a, b, x1, truth, start``."""
    im1, im2, t = affine_pair
    rng = np.random.default_rng(seed)
    a, b = add_noise(im1, seed + 1), add_noise(im2, seed + 2)
    x1 = grid_points(35, 125, 6, rng)
    truth = x1 @ AFFINE.T + t
    return a, b, x1, truth, truth + rng.uniform(-1.5, 1.5, x1.shape)


def test_coarse_phase_reaches_the_same_solution(affine_pair):
    """The coarse phase only brings the start closer: the result is that of the whole template
    (within the tolerance), with fewer full-template iterations."""
    a, b, x1, truth, start = _perturbed_grid(affine_pair, 95)
    plain = least_squares_match(a, b, x1, start, options=LsmOptions(patch_size=25, coarse_step=1, tolerance=1e-4))
    coarse = least_squares_match(a, b, x1, start, options=LsmOptions(patch_size=25, coarse_step=2, tolerance=1e-4))
    both = plain.success & coarse.success
    assert both.mean() > 0.9 and (plain.success == coarse.success).mean() > 0.97
    assert np.abs(coarse.x2[both] - plain.x2[both]).max() < 1e-3
    np.testing.assert_allclose(coarse.sigma[both], plain.sigma[both], rtol=0.01)
    assert np.abs(coarse.x2[both] - truth[both]).max() < 0.1
    assert lsm._coarse_samples(LsmOptions(patch_size=25)).size == 13 * 13


def test_relaxed_steps_reach_the_same_solution(affine_pair):
    """Over-relaxed Gauss-Newton steps converge to the fixed point of plain Gauss-Newton (the same
    matches, within the tolerance); here, without model misfit, Gauss-Newton converges fast and the
    relaxation costs at most a few iterations."""
    a, b, x1, _, start = _perturbed_grid(affine_pair, 98)
    runs = {w: least_squares_match(a, b, x1, start, options=LsmOptions(patch_size=25, tolerance=1e-4, max_relaxation=w,
                                                                        max_coarse_relaxation=min(w, 1.2)))
            for w in (1.0, 1.5)}
    plain, relaxed = runs[1.0], runs[1.5]
    both = plain.success & relaxed.success
    assert both.mean() > 0.9 and (plain.success == relaxed.success).mean() > 0.97
    assert np.abs(relaxed.x2[both] - plain.x2[both]).max() < 1e-3
    np.testing.assert_allclose(relaxed.sigma[both], plain.sigma[both], rtol=0.01)
    assert 0.6 < relaxed.iterations[both].mean() / plain.iterations[both].mean() < 1.15



# --------------------------------------------------------------------------- a large batch


def test_2000_matches_with_15x15_patches_against_the_truth():
    """2000 matches of the default 15 x 15 patches in one call, from starts up to 1 px off: found, and
    as precise as their covariances say. (Its time is not asserted: any bound fails on a slow or busy
    machine.)"""
    rng = np.random.default_rng(70)
    shape = (300, 300)
    hi = texture(rng, shape)
    M = affine(5.0, 1.05)
    t = np.array([150.0, 150.0]) - M @ [150.0, 150.0] + [0.3, 0.2]
    im1, im2 = add_noise(render(hi, np.eye(2), np.zeros(2), shape), 71), add_noise(render(hi, M, t, shape), 72)
    x1 = rng.uniform(25, 275, (2000, 2))
    truth = x1 @ M.T + t
    start = truth + rng.uniform(-1, 1, truth.shape)
    res = least_squares_match(im1, im2, x1, start)
    assert res.success.mean() > 0.95
    ok = res.success
    # measured: median error 0.014 px, at most 0.05 px; mean NEES 1.86 (2 degrees of freedom)
    err = np.linalg.norm(res.x2[ok] - truth[ok], axis=1)
    assert 0.004 < np.median(err) < 0.05 and err.max() < 0.2
    assert 1.5 <= nees(res, truth)[ok].mean() <= 2.5
