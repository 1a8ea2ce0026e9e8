"""Tests of sfm.geometry.triangulation on seeded synthetic scenes built here with numpy."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from sfm.conventions import make_rng
from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3, so3_exp
from sfm.geometry.triangulation import (
    Triangulation,
    _smallest_eigenvectors,
    reprojection_residuals_and_jacobian,
    triangulate_multiview,
    triangulate_two_view,
    triangulation_angle_deg,
)

SIGMA = 1e-3  # observation noise per coordinate, normalized units


# --------------------------------------------------------------------------- scenes


def random_cameras(rng: np.random.Generator, n_views: int) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (V, 3, 3) and translations (V, 3) ``cam_from_world``; the box of
    :func:`random_points` lies 3.5 to 12.5 units in front of every camera."""
    R = so3_exp(rng.normal(scale=0.3, size=(n_views, 3)))
    t = np.concatenate([rng.uniform(-1.0, 1.0, (n_views, 2)), np.full((n_views, 1), 8.0)], axis=1)
    return R, t


def random_points(rng: np.random.Generator, n: int, offset: float = 0.0) -> np.ndarray:
    """(n, 3) points in a box of side 2 around (1, -1, 1) (+ offset), away from the origin."""
    return rng.uniform(-1.0, 1.0, (n, 3)) + np.array([1.0, -1.0, 1.0]) + offset


def project(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalized observations (N, V, 2) and depths (N, V)."""
    x_cam = np.einsum("vij,nj->nvi", R, points) + t
    return x_cam[..., :2] / x_cam[..., 2:], x_cam[..., 2]


def random_mask(rng: np.random.Generator, n: int, n_views: int) -> np.ndarray:
    """(n, V) visibility with every point seen in at least two (random) views."""
    valid = rng.random((n, n_views)) < 0.5
    first_two = np.argsort(rng.random((n, n_views)), axis=1)[:, :2]
    valid[np.arange(n)[:, None], first_two] = True
    return valid


def poses(R: np.ndarray, t: np.ndarray) -> list[Rigid3]:
    return [Rigid3(Ri, ti) for Ri, ti in zip(R, t)]


def relative_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1)


def squared_residuals(points: np.ndarray, xn: np.ndarray, valid: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N,) sum over observing views of the squared reprojection residuals."""
    r, _ = reprojection_residuals_and_jacobian(points, xn, valid, R, t)
    return np.sum(r * r, axis=(1, 2))


# --------------------------------------------------------------------------- noise-free


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("refine", [False, True])
def test_two_view_noise_free_recovers_points(seed: int, refine: bool) -> None:
    rng = make_rng(seed)
    R, t = random_cameras(rng, 2)
    cam2_from_cam1 = Rigid3(R[1], t[1]) * Rigid3(R[0], t[0]).inverse()
    X1 = Rigid3(R[0], t[0]).apply(random_points(rng, 400))  # in the frame of camera 1
    x1 = X1[:, :2] / X1[:, 2:]
    X2 = cam2_from_cam1.apply(X1)
    x2 = X2[:, :2] / X2[:, 2:]
    for pose in (cam2_from_cam1, cam2_from_cam1.matrix):
        tri = triangulate_two_view(x1, x2, pose, refine=refine)
        assert relative_error(tri.points, X1).max() <= 1e-9
        assert tri.valid.all() and tri.cheirality.all()
        assert tri.reproj_error.shape == (400, 2)
        assert np.nanmax(tri.reproj_error) <= 1e-12


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("refine", [False, True])
def test_two_view_small_baseline_noise_free(seed: int, refine: bool) -> None:
    """Baseline 0.1 at distances 5 to 13: angles below 1.2 deg (the linear solver's eigh path)."""
    rng = make_rng(50 + seed)
    direction = rng.normal(size=3)
    cam2_from_cam1 = Rigid3(so3_exp(rng.normal(scale=0.02, size=3)), 0.1 * direction / np.linalg.norm(direction))
    X1 = random_points(rng, 300) + np.array([0.0, 0.0, 8.0])
    X2 = cam2_from_cam1.apply(X1)
    tri = triangulate_two_view(X1[:, :2] / X1[:, 2:], X2[:, :2] / X2[:, 2:], cam2_from_cam1, refine=refine)
    assert tri.angle_deg.max() < 1.2
    assert relative_error(tri.points, X1).max() <= 1e-9
    assert tri.valid.all()


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("refine", [False, True])
def test_multiview_noise_free_random_masks(seed: int, refine: bool) -> None:
    rng = make_rng(100 + seed)
    n, n_views = 600, 5
    R, t = random_cameras(rng, n_views)
    X = random_points(rng, n)
    xn, depth = project(X, R, t)
    assert depth.min() > 3.0
    valid = random_mask(rng, n, n_views)
    xn[~valid] = np.nan  # unobserved entries are ignored, NaN allowed there
    for cams in (poses(R, t), np.concatenate([R, t[:, :, None]], axis=2)):
        tri = triangulate_multiview(xn, valid, cams, refine=refine)
        assert relative_error(tri.points, X).max() <= 1e-9
        assert tri.valid.all() and tri.cheirality.all()
        np.testing.assert_array_equal(np.isnan(tri.reproj_error), ~valid)
        assert np.nanmax(tri.reproj_error) <= 1e-12


def test_far_from_origin_world_is_conditioned() -> None:
    """Georeferenced coordinates (offset 1e5, scene of size 2): error stays far below the scene size."""
    rng = make_rng(7)
    n_views, offset = 4, 1e5
    R, t = random_cameras(rng, n_views)
    t = t - R @ np.full(3, offset)  # the same cameras, world moved by -offset
    X = random_points(rng, 300, offset)
    xn, _ = project(X, R, t)
    valid = random_mask(rng, 300, n_views)
    tri = triangulate_multiview(xn, valid, poses(R, t), refine=False)
    assert np.abs(tri.points - X).max() <= 1e-8
    assert tri.valid.all()


def test_min_views_marks_but_does_not_drop() -> None:
    rng = make_rng(8)
    R, t = random_cameras(rng, 4)
    X = random_points(rng, 200)
    xn, _ = project(X, R, t)
    valid = random_mask(rng, 200, 4)
    tri = triangulate_multiview(xn, valid, poses(R, t), min_views=3)
    np.testing.assert_array_equal(tri.valid, valid.sum(axis=1) >= 3)
    assert relative_error(tri.points, X).max() <= 1e-9


# --------------------------------------------------------------------------- noise


def expected_sum_of_squares(valid: np.ndarray) -> float:
    """Expected sum of squared residuals at the maximum-likelihood points, in units of sigma^2.

    Linearized at the optimum, the residual vector of a point seen in V views is
    ``(I - J (J^T J)^-1 J^T) n`` with noise ``n ~ N(0, sigma^2 I_2V)``: a projection of
    rank 2V - 3, so ``E |r|^2 = (2V - 3) sigma^2``; the mean squared error per view is
    ``2 sigma^2 (1 - 3 / (2V))``.
    """
    return float(np.sum(2 * valid.sum(axis=1) - 3))


@pytest.mark.parametrize("seed", range(3))
def test_two_view_noise_statistics(seed: int) -> None:
    rng = make_rng(200 + seed)
    n = 4000
    R, t = random_cameras(rng, 2)
    X = random_points(rng, n)
    xn, _ = project(X, R, t)
    xn = xn + rng.normal(scale=SIGMA, size=xn.shape)
    valid = np.ones((n, 2), dtype=bool)
    cam2_from_cam1 = Rigid3(R[1], t[1]) * Rigid3(R[0], t[0]).inverse()
    world_from_cam1 = Rigid3(R[0], t[0]).inverse()

    linear = triangulate_two_view(xn[:, 0], xn[:, 1], cam2_from_cam1, refine=False)
    refined = triangulate_two_view(xn[:, 0], xn[:, 1], cam2_from_cam1, refine=True)
    p_lin, p_ref = world_from_cam1.apply(linear.points), world_from_cam1.apply(refined.points)

    cost_lin = squared_residuals(p_lin, xn, valid, R, t)
    cost_ref = squared_residuals(p_ref, xn, valid, R, t)
    assert np.all(cost_ref <= cost_lin * (1 + 1e-12))
    assert np.mean(np.linalg.norm(p_ref - X, axis=1)) <= np.mean(np.linalg.norm(p_lin - X, axis=1))

    # chi-square with 4000 degrees of freedom: relative std 2.2 %, bounds at 4.5 std
    ratio = cost_ref.sum() / (SIGMA**2 * expected_sum_of_squares(valid))
    assert 0.9 <= ratio <= 1.1
    per_view_rms = np.sqrt(np.mean(refined.reproj_error**2))
    expected_rms = SIGMA * np.sqrt(2.0) * np.sqrt(1.0 - 3.0 / 4.0)
    assert 0.95 * expected_rms <= per_view_rms <= 1.05 * expected_rms
    np.testing.assert_allclose(np.sum(refined.reproj_error**2, axis=1), cost_ref, rtol=1e-9, atol=1e-20)
    assert refined.valid.all()


@pytest.mark.parametrize("seed", range(3))
def test_multiview_noise_statistics(seed: int) -> None:
    rng = make_rng(300 + seed)
    n, n_views = 2000, 5
    R, t = random_cameras(rng, n_views)
    X = random_points(rng, n)
    xn, _ = project(X, R, t)
    xn = xn + rng.normal(scale=SIGMA, size=xn.shape)
    valid = random_mask(rng, n, n_views)

    linear = triangulate_multiview(xn, valid, poses(R, t), refine=False)
    refined = triangulate_multiview(xn, valid, poses(R, t), refine=True)
    cost_lin = squared_residuals(linear.points, xn, valid, R, t)
    cost_ref = squared_residuals(refined.points, xn, valid, R, t)
    assert np.all(cost_ref <= cost_lin * (1 + 1e-12))
    assert np.mean(np.linalg.norm(refined.points - X, axis=1)) <= np.mean(np.linalg.norm(linear.points - X, axis=1))

    dof = expected_sum_of_squares(valid)  # about 9000: relative std 1.5 %
    ratio = np.nansum(refined.reproj_error**2) / (SIGMA**2 * dof)
    assert 0.93 <= ratio <= 1.07
    # Mean over views of the error norms, against the RMS sigma * sqrt(2 (1 - 3 / (2V))): by Jensen the
    # expected ratio is <= 1; a view's residual is a Gaussian of rank <= 2, whose mean norm is at least
    # sqrt(2 / pi) = 0.80 of its RMS (rank 1). Seen: 0.86.
    n_obs = valid.sum(axis=1)
    expected = SIGMA * np.sqrt(2.0 * (1.0 - 3.0 / (2.0 * n_obs)))
    mean_ratio = np.mean(refined.mean_reproj_error / expected)
    assert 0.75 <= mean_ratio <= 1.0


def test_refinement_converges_to_a_stationary_point() -> None:
    """At the refined points the gradient J^T r of the cost vanishes (relative to its scale)."""
    rng = make_rng(400)
    n, n_views = 500, 4
    R, t = random_cameras(rng, n_views)
    X = random_points(rng, n)
    xn, _ = project(X, R, t)
    xn = xn + rng.normal(scale=SIGMA, size=xn.shape)
    valid = random_mask(rng, n, n_views)
    tri = triangulate_multiview(xn, valid, poses(R, t))
    r, J = reprojection_residuals_and_jacobian(tri.points, xn, valid, R, t)
    gradient = np.einsum("nvki,nvk->ni", J, r)
    scale = np.sqrt(np.sum(J * J, axis=(1, 2, 3)) * np.sum(r * r, axis=(1, 2)))
    assert np.all(np.linalg.norm(gradient, axis=1) <= 1e-4 * scale)


# --------------------------------------------------------------------------- Jacobian


@pytest.mark.parametrize("seed", range(5))
def test_jacobian_matches_central_differences(seed: int) -> None:
    rng = make_rng(500 + seed)
    n, n_views = 50, 4
    R, t = random_cameras(rng, n_views)
    X = random_points(rng, n)
    xn, _ = project(X + rng.normal(scale=0.05, size=X.shape), R, t)
    valid = random_mask(rng, n, n_views)
    xn[~valid] = np.nan
    r, J = reprojection_residuals_and_jacobian(X, xn, valid, R, t)
    assert r.shape == (n, n_views, 2) and J.shape == (n, n_views, 2, 3)

    x_cam = np.einsum("vij,nj->nvi", R, X) + t
    # two code paths (the library's products against einsum) on values of order 1: a few ulps
    np.testing.assert_allclose(r[valid], (x_cam[..., :2] / x_cam[..., 2:] - xn)[valid], rtol=0, atol=1e-13)
    assert np.all(r[~valid] == 0.0) and np.all(J[~valid] == 0.0)

    h = 1e-6
    J_fd = np.empty_like(J)
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        r_plus, _ = reprojection_residuals_and_jacobian(X + e, xn, valid, R, t)
        r_minus, _ = reprojection_residuals_and_jacobian(X - e, xn, valid, R, t)
        J_fd[..., k] = (r_plus - r_minus) / (2 * h)
    scale = np.abs(J).max()
    assert np.abs(J - J_fd).max() <= 1e-6 * scale
    np.testing.assert_allclose(J[valid], J_fd[valid], rtol=1e-6, atol=1e-9 * scale)


def test_residuals_nan_on_principal_plane_without_warning() -> None:
    R = np.eye(3)[None]
    t = np.zeros((1, 3))
    with np.errstate(all="raise"):
        r, J = reprojection_residuals_and_jacobian(np.array([[1.0, 2.0, 0.0]]), np.zeros((1, 1, 2)), np.ones((1, 1), bool), R, t)
    assert np.isnan(r).all() and np.isnan(J).all()


# --------------------------------------------------------------------------- linear solver


@pytest.mark.parametrize("spectrum", [(0.0, 0.3, 0.5, 1.0), (1e-8, 1e-3, 0.2, 0.8), (1e-4, 2e-4, 0.5, 0.5), (1e-9, 1e-7, 0.1, 1.0)])
def test_smallest_eigenvectors_match_eigh(spectrum: tuple[float, ...]) -> None:
    """The adjugate fast path and its eigh fallback give the eigenvector of the smallest eigenvalue."""
    rng = make_rng(600)
    n = 200
    Q, _ = np.linalg.qr(rng.normal(size=(n, 4, 4)))
    M = Q @ (np.array(spectrum)[:, None] * np.swapaxes(Q, 1, 2))
    v, degenerate = _smallest_eigenvectors(np.transpose(M, (1, 2, 0)))
    v1 = Q[:, :, 0]
    gap = spectrum[1] - spectrum[0]
    sin_angle = np.linalg.norm(v.T - np.sum(v.T * v1, axis=1, keepdims=True) * v1, axis=1)
    assert np.all(sin_angle <= 1e-14 / gap + 1e-15)  # eigh's own accuracy is about 1e-16 / gap
    np.testing.assert_allclose(np.linalg.norm(v, axis=0), 1.0, atol=1e-12)
    assert not degenerate.any()


def test_smallest_eigenvectors_flag_two_dimensional_null_space() -> None:
    rng = make_rng(601)
    Q, _ = np.linalg.qr(rng.normal(size=(50, 4, 4)))
    M = Q @ (np.array([0.0, 0.0, 0.4, 1.0])[:, None] * np.swapaxes(Q, 1, 2))
    with np.errstate(all="raise"):
        v, degenerate = _smallest_eigenvectors(np.transpose(M, (1, 2, 0)))
    assert degenerate.all()
    null_part = np.einsum("nij,jn->ni", np.swapaxes(Q, 1, 2)[:, :2], v)  # components in the null space
    np.testing.assert_allclose(np.linalg.norm(null_part, axis=1), 1.0, atol=1e-9)


# --------------------------------------------------------------------------- cheirality, degeneracies


def test_points_behind_cameras_fail_cheirality() -> None:
    cam2_from_cam1 = Rigid3(so3_exp(np.array([0.0, 0.3, 0.0])), np.array([-1.0, 0.0, 0.2]))
    X = np.array(
        [
            [0.5, 0.2, 4.0],  # in front of both
            [0.0, 0.1, -3.0],  # behind both
            [-1.0, 0.3, 5.0],  # in front of both
        ]
    )
    behind2 = np.array([3.0, 0.0, 0.5])  # in front of camera 1, behind camera 2
    assert cam2_from_cam1.apply(behind2)[2] < -0.1
    X = np.vstack([X, behind2])
    x_cam2 = cam2_from_cam1.apply(X)
    x1, x2 = X[:, :2] / X[:, 2:], x_cam2[:, :2] / x_cam2[:, 2:]
    for refine in (False, True):
        tri = triangulate_two_view(x1, x2, cam2_from_cam1, refine=refine)
        np.testing.assert_array_equal(tri.cheirality, [True, False, True, False])
        np.testing.assert_array_equal(tri.valid, tri.cheirality)
        assert relative_error(tri.points, X).max() <= 1e-9  # still the right (projective) point


def _no_warnings(func, *args, **kwargs) -> Triangulation:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(all="raise"):
            return func(*args, **kwargs)


@pytest.mark.parametrize("refine", [False, True])
def test_zero_baseline_is_degenerate_without_warnings(refine: bool) -> None:
    rng = make_rng(700)
    cam2_from_cam1 = Rigid3(so3_exp(np.array([0.05, 0.3, -0.1])), np.zeros(3))  # same centre
    X = random_points(rng, 20) + np.array([0.0, 0.0, 3.0])
    x_cam2 = cam2_from_cam1.apply(X)
    tri = _no_warnings(triangulate_two_view, X[:, :2] / X[:, 2:], x_cam2[:, :2] / x_cam2[:, 2:], cam2_from_cam1, refine=refine)
    assert not tri.valid.any()
    assert np.all(tri.angle_deg <= 1e-6)


@pytest.mark.parametrize("refine", [False, True])
def test_parallel_rays_point_at_infinity(refine: bool) -> None:
    """Two cameras with a baseline, same orientation, same observations: rays are parallel."""
    rng = make_rng(701)
    good_X = random_points(rng, 10) + np.array([0.0, 0.0, 3.0])
    cam2_from_cam1 = Rigid3(np.eye(3), np.array([-1.0, 0.0, 0.0]))
    directions = np.array([[0.1, 0.2], [0.0, 0.0], [-0.3, 0.05]])
    x_cam2 = cam2_from_cam1.apply(good_X)
    x1 = np.vstack([directions, good_X[:, :2] / good_X[:, 2:]])
    x2 = np.vstack([directions, x_cam2[:, :2] / x_cam2[:, 2:]])
    tri = _no_warnings(triangulate_two_view, x1, x2, cam2_from_cam1, refine=refine)
    assert np.all(tri.angle_deg[:3] <= 1e-6)
    assert np.isnan(tri.points[:3]).all()
    assert not tri.valid[:3].any() and not tri.cheirality[:3].any()
    assert tri.valid[3:].all()
    assert relative_error(tri.points[3:], good_X).max() <= 1e-9


def test_multiview_degenerate_point_among_good_ones() -> None:
    """Three cameras sharing one centre see one point; others are fine; no warnings."""
    rng = make_rng(702)
    R, t = random_cameras(rng, 4)
    R_same = so3_exp(rng.normal(scale=0.1, size=(3, 3)))
    center = np.array([0.0, 0.0, -8.0])
    R = np.concatenate([R_same, R[:1]])
    t = np.concatenate([-R_same @ center, t[:1]])
    X = random_points(rng, 30)
    xn, _ = project(X, R, t)
    valid = np.ones((30, 4), dtype=bool)
    valid[0, 3] = False  # point 0 only seen from the common centre
    tri = _no_warnings(triangulate_multiview, xn, valid, poses(R, t))
    assert not tri.valid[0] and tri.angle_deg[0] <= 1e-6
    assert tri.valid[1:].all()
    assert relative_error(tri.points[1:], X[1:]).max() <= 1e-9


# --------------------------------------------------------------------------- angles


def test_two_view_angle_hand_computed() -> None:
    """Centres (0,0,0) and (2,0,0), point (1,0,sqrt(3)): rays at +-30 deg from the vertical, 60 deg apart."""
    X = np.array([[1.0, 0.0, np.sqrt(3.0)]])
    cam2_from_cam1 = Rigid3(np.eye(3), np.array([-2.0, 0.0, 0.0]))
    x1 = X[:, :2] / X[:, 2:]
    X2 = cam2_from_cam1.apply(X)
    x2 = X2[:, :2] / X2[:, 2:]
    tri = triangulate_two_view(x1, x2, cam2_from_cam1)
    np.testing.assert_allclose(tri.angle_deg, [60.0], rtol=1e-12)
    np.testing.assert_allclose(tri.points, X, rtol=1e-12, atol=1e-12)


def test_multiview_largest_angle_hand_computed() -> None:
    """Centres (-1,0,0), (0,0,0), (1,0,0), point (0,0,1): pair angles 45, 45 and 90 deg."""
    R = np.stack([np.eye(3)] * 3)
    centers = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    t = -centers
    X = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    xn, _ = project(X, R, t)
    valid = np.array([[True, True, True], [False, True, True]])
    tri = triangulate_multiview(xn, valid, np.concatenate([R, t[:, :, None]], axis=2))
    np.testing.assert_allclose(tri.angle_deg, [90.0, 45.0], rtol=1e-12)


def test_triangulation_angle_helper() -> None:
    points = np.array([[1.0, 0.0, 1.0], [1.0, 0.0, np.sqrt(3.0)], [5.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    angles = triangulation_angle_deg(np.zeros(3), np.array([2.0, 0.0, 0.0]), points)
    np.testing.assert_allclose(angles, [90.0, 60.0, 0.0, 0.0], atol=1e-12)
    per_point = triangulation_angle_deg(np.zeros((4, 3)), np.tile([2.0, 0.0, 0.0], (4, 1)), points)
    np.testing.assert_array_equal(per_point, angles)


def test_angle_matches_helper_on_random_scene() -> None:
    rng = make_rng(800)
    R, t = random_cameras(rng, 2)
    X = random_points(rng, 300)
    xn, _ = project(X, R, t)
    tri = triangulate_multiview(xn, np.ones((300, 2), bool), poses(R, t))
    centers = -np.einsum("vji,vj->vi", R, t)
    np.testing.assert_allclose(tri.angle_deg, triangulation_angle_deg(centers[0], centers[1], X), rtol=1e-9)
    assert tri.angle_deg.min() > 1.0


# --------------------------------------------------------------------------- pixels


def test_pixel_errors_exact_and_approximate() -> None:
    rng = make_rng(900)
    n, n_views = 300, 3
    R, t = random_cameras(rng, n_views)
    X = random_points(rng, n)
    xn, _ = project(X, R, t)
    xn = xn + rng.normal(scale=SIGMA, size=xn.shape)
    valid = random_mask(rng, n, n_views)
    cameras = [
        Camera.pinhole(800.0, 800.0, 320.0, 240.0, 640, 480),
        Camera.pinhole(1200.0, 1200.0, 500.0, 400.0, 1000, 800),
        Camera.pinhole(900.0, 700.0, 300.0, 200.0, 600, 400),
    ]
    tri = triangulate_multiview(xn, valid, poses(R, t), cameras=cameras)
    assert tri.reproj_error_px is not None
    np.testing.assert_array_equal(np.isnan(tri.reproj_error_px), ~valid)

    approx = tri.approx_reproj_error_px(np.array([800.0, 1200.0, 800.0]))
    np.testing.assert_allclose(tri.reproj_error_px[:, :2], approx[:, :2], rtol=1e-9)  # fx = fy: exact

    r, _ = reprojection_residuals_and_jacobian(tri.points, xn, valid, R, t)
    by_hand = np.hypot(900.0 * r[:, 2, 0], 700.0 * r[:, 2, 1])
    np.testing.assert_allclose(tri.reproj_error_px[valid[:, 2], 2], by_hand[valid[:, 2]], rtol=1e-9)
    between = tri.reproj_error_px[valid[:, 2], 2]
    assert np.all(between <= 900.0 * tri.reproj_error[valid[:, 2], 2] * (1 + 1e-12))
    assert np.all(between >= 700.0 * tri.reproj_error[valid[:, 2], 2] * (1 - 1e-12))

    mean_px = tri.mean_reproj_error_px
    np.testing.assert_allclose(mean_px, np.nanmean(tri.reproj_error_px, axis=1), rtol=1e-12)
    np.testing.assert_allclose(tri.mean_reproj_error, np.nanmean(tri.reproj_error, axis=1), rtol=1e-12)
    np.testing.assert_allclose(tri.approx_reproj_error_px(1000.0), tri.reproj_error * 1000.0)
    assert triangulate_multiview(xn, valid, poses(R, t)).reproj_error_px is None


def test_result_is_frozen() -> None:
    rng = make_rng(901)
    R, t = random_cameras(rng, 2)
    xn, _ = project(random_points(rng, 5), R, t)
    tri = triangulate_multiview(xn, np.ones((5, 2), bool), poses(R, t))
    with pytest.raises(dataclasses.FrozenInstanceError):
        tri.points = np.zeros((5, 3))  # type: ignore[misc]


def test_empty_input() -> None:
    tri = triangulate_two_view(np.zeros((0, 2)), np.zeros((0, 2)), Rigid3(np.eye(3), np.array([1.0, 0.0, 0.0])))
    assert tri.points.shape == (0, 3) and tri.reproj_error.shape == (0, 2)
    assert tri.valid.shape == (0,) and tri.angle_deg.shape == (0,)


# --------------------------------------------------------------------------- validation


def _two_view_args() -> dict:
    return {"x1": np.zeros((4, 2)) + 0.1, "x2": np.zeros((4, 2)), "cam2_from_cam1": Rigid3(np.eye(3), np.array([1.0, 0.0, 0.0]))}


@pytest.mark.parametrize(
    ("change", "name"),
    [
        ({"x1": np.zeros((4, 3))}, "x1"),
        ({"x1": np.array([[0.0, np.nan]] * 4)}, "x1"),
        ({"x2": np.array([[np.inf, 0.0]] * 4)}, "x2"),
        ({"x2": np.zeros((5, 2))}, "x1"),
        ({"cam2_from_cam1": np.zeros((3, 3))}, "cam2_from_cam1"),
        ({"cam2_from_cam1": np.hstack([2.0 * np.eye(3), np.ones((3, 1))])}, "cam2_from_cam1"),
        ({"cam2_from_cam1": np.hstack([np.eye(3), np.full((3, 1), np.nan)])}, "cam2_from_cam1"),
        ({"cam2_from_cam1": "identity"}, "cam2_from_cam1"),
        ({"cameras": [Camera.pinhole(1, 1, 0, 0, 2, 2)]}, "cameras"),
        ({"cameras": Camera.pinhole(1, 1, 0, 0, 2, 2)}, "cameras"),
    ],
)
def test_two_view_bad_inputs(change: dict, name: str) -> None:
    args = _two_view_args() | change
    with pytest.raises(ValueError, match=name):
        triangulate_two_view(args.pop("x1"), args.pop("x2"), args.pop("cam2_from_cam1"), **args)


def _multiview_args() -> dict:
    rng = make_rng(1000)
    R, t = random_cameras(rng, 3)
    xn, _ = project(random_points(rng, 6), R, t)
    return {"xn": xn, "valid": np.ones((6, 3), bool), "cams_from_world": poses(R, t)}


def _with_nan_observation() -> np.ndarray:
    xn = _multiview_args()["xn"]
    xn[2, 1, 0] = np.nan
    return xn


@pytest.mark.parametrize(
    ("change", "name"),
    [
        ({"xn": np.zeros((6, 2, 2))}, "xn"),
        ({"xn": np.zeros((6, 3, 3))}, "xn"),
        ({"xn": _with_nan_observation()}, "xn"),
        ({"valid": np.ones((6, 2), bool)}, "valid"),
        ({"valid": np.full((6, 3), 0.5)}, "valid"),
        ({"valid": np.array([[True, False, False]] + [[True] * 3] * 5)}, "valid"),
        ({"cams_from_world": np.zeros((3, 3, 3))}, "cams_from_world"),
        ({"cams_from_world": np.zeros((3, 3, 4))}, "cams_from_world"),
        ({"cams_from_world": Rigid3.identity()}, "cams_from_world"),
        ({"min_views": 1}, "min_views"),
        ({"min_views": 4}, "min_views"),
        ({"cameras": [Camera.pinhole(1, 1, 0, 0, 2, 2)] * 2}, "cameras"),
    ],
)
def test_multiview_bad_inputs(change: dict, name: str) -> None:
    args = _multiview_args() | change
    with pytest.raises(ValueError, match=name):
        triangulate_multiview(args.pop("xn"), args.pop("valid"), args.pop("cams_from_world"), **args)


def test_integer_mask_accepted() -> None:
    args = _multiview_args()
    a = triangulate_multiview(args["xn"], args["valid"].astype(int), args["cams_from_world"])
    b = triangulate_multiview(args["xn"], args["valid"], args["cams_from_world"])
    np.testing.assert_array_equal(a.points, b.points)


@pytest.mark.parametrize(
    ("change", "name"),
    [
        ({"points": np.zeros((6, 2))}, "points"),
        ({"points": np.zeros((5, 3))}, "points"),
        ({"R": np.zeros((3, 3, 3))}, "R"),
        ({"R": np.stack([np.eye(3)] * 2)}, "t"),
        ({"t": np.zeros((3, 2))}, "t"),
        ({"xn": np.zeros((6, 3))}, "xn"),
    ],
)
def test_jacobian_bad_inputs(change: dict, name: str) -> None:
    args = {"points": np.ones((6, 3)), "xn": np.zeros((6, 3, 2)), "valid": np.ones((6, 3), bool), "R": np.stack([np.eye(3)] * 3), "t": np.zeros((3, 3))} | change
    with pytest.raises(ValueError, match=name):
        reprojection_residuals_and_jacobian(**args)


def test_angle_helper_and_focal_bad_inputs() -> None:
    with pytest.raises(ValueError, match="center1"):
        triangulation_angle_deg(np.zeros((2, 3)), np.zeros(3), np.ones((3, 3)))
    with pytest.raises(ValueError, match="center2"):
        triangulation_angle_deg(np.zeros(3), np.zeros(2), np.ones((3, 3)))
    with pytest.raises(ValueError, match="points"):
        triangulation_angle_deg(np.zeros(3), np.zeros(3), np.ones((3, 2)))
    args = _multiview_args()
    tri = triangulate_multiview(args["xn"], args["valid"], args["cams_from_world"])
    with pytest.raises(ValueError, match="focal_px"):
        tri.approx_reproj_error_px(-1.0)
    with pytest.raises(ValueError, match="focal_px"):
        tri.approx_reproj_error_px(np.ones(2))


# --------------------------------------------------------------------------- a large batch


def test_two_view_100k_points_against_ground_truth() -> None:
    """100k noisy points in one call: all valid, with the noise statistics of the small problems.
    (Its time is not asserted: any bound fails on a slow or busy machine.)"""
    rng = make_rng(1100)
    n = 100_000
    R, t = random_cameras(rng, 2)
    X = random_points(rng, n)
    xn, _ = project(X, R, t)
    xn = xn + rng.normal(scale=SIGMA, size=xn.shape)
    cam2_from_cam1 = Rigid3(R[1], t[1]) * Rigid3(R[0], t[0]).inverse()
    tri = triangulate_two_view(xn[:, 0], xn[:, 1], cam2_from_cam1)
    assert tri.valid.all() and tri.cheirality.all()
    points = Rigid3(R[0], t[0]).inverse().apply(tri.points)
    valid = np.ones((n, 2), dtype=bool)
    # chi-square with 100k degrees of freedom (2 V - 3 = 1 per point): relative std 0.45 %, bounds at 4.5 std
    ratio = squared_residuals(points, xn, valid, R, t).sum() / (SIGMA**2 * expected_sum_of_squares(valid))
    assert 0.98 <= ratio <= 1.02
    # rays 37 degrees apart in the median, 3.5 to 12.5 units away: measured median error 0.017 units, at most 0.095
    err = np.linalg.norm(points - X, axis=1)
    assert 0.005 < np.median(err) < 0.05 and err.max() < 0.5
