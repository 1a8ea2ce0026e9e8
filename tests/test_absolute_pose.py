"""Absolute pose (sfm.estimators.absolute_pose): P3P on many seeded minimal problems, the
near-degenerate ones with measured recovery rates, RANSAC with outliers, distortion, failures
and the refinement's Jacobian."""

from __future__ import annotations

import numpy as np
import pytest

from sfm.estimators.absolute_pose import (
    AbsolutePoseEstimator,
    AbsolutePoseOptions,
    estimate_absolute_pose,
    p3p,
    refine_absolute_pose,
    reprojection_residuals_and_jacobian,
    retract_pose,
)
from sfm.estimators.ransac import RansacOptions, ransac
from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3, quaternion_to_rotation, rotation_angle_deg, so3_exp
from sfm.synthetic import default_camera

RADIAL = Camera("SIMPLE_RADIAL", 1024, 768, np.array([900.0, 515.0, 380.0, -0.15]))
OPENCV = Camera("OPENCV", 1024, 768, np.array([910.0, 905.0, 515.0, 380.0, -0.12, 0.03, 1e-3, -2e-3]))


# ----------------------------------------------------------------------------- problems


def _look_at(center: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A cam_from_world rotation of a camera at ``center`` looking at ``target``, rolled at random."""
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross(rng.normal(size=3), z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def _solution_errors(bearings, points, R_true, t_true):
    """Per problem, the distance of the closest returned pose to the true one (inf: none),
    ``|R - R_true|_F + |t - t_true| / max(1, |t_true|)``; and the solutions per problem."""
    R, t, sample = p3p(bearings, points)
    err = np.full(len(R_true), np.inf)
    d = (np.linalg.norm(R - R_true[sample], axis=(1, 2))
         + np.linalg.norm(t - t_true[sample], axis=1) / np.maximum(1.0, np.linalg.norm(t_true[sample], axis=1)))
    np.minimum.at(err, sample, d)
    return err, np.bincount(sample, minlength=len(R_true)), (R, t, sample)


def _bearings(R, t, X):
    Xc = np.einsum("kij,knj->kni", R, X) + t[:, None]
    return Xc / np.linalg.norm(Xc, axis=2, keepdims=True)


def general_problems(count: int, seed: int, depth=(4.0, 12.0)):
    """Random poses; three points at random pixels of the default camera, at random depths."""
    rng = np.random.default_rng(seed)
    cam = default_camera()
    R = quaternion_to_rotation(rng.normal(size=(count, 4)))
    t = 5.0 * rng.normal(size=(count, 3))
    px = rng.uniform([0, 0], [cam.width - 1, cam.height - 1], size=(count * 3, 2))
    xn = cam.cam_from_img(px).reshape(count, 3, 2)
    Xc = np.concatenate([xn, np.ones((count, 3, 1))], axis=2) * rng.uniform(*depth, (count, 3, 1))
    X = np.einsum("kji,knj->kni", R, Xc - t[:, None])
    return _bearings(R, t, X), X, R, t


def collinear_problems(count: int, offset: float, seed: int):
    """Points at -1, s, 1 along a random line (|s| <= 0.5), the middle one moved off it by
    ``offset`` (relative to the half length); the camera 8 units away looking at them."""
    rng = np.random.default_rng(seed)
    Rs, ts, Xs = [], [], []
    for _ in range(count):
        c = 2.0 * rng.normal(size=3)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        perp = np.cross(d, rng.normal(size=3))
        perp /= np.linalg.norm(perp)
        X = c + np.array([-1.0, rng.uniform(-0.5, 0.5), 1.0])[:, None] * d
        X[1] += offset * perp
        away = rng.normal(size=3)
        C = c + 8.0 * away / np.linalg.norm(away)
        R = _look_at(C, c, rng)
        Rs.append(R), ts.append(-R @ C), Xs.append(X)
    R, t, X = np.array(Rs), np.array(ts), np.array(Xs)
    return _bearings(R, t, X), X, R, t


def cylinder_problems(count: int, distance: float, seed: int):
    """Points on the unit circle (at least 0.5 rad apart), the camera centre at ``distance``
    (relative to the radius) outside the danger cylinder through them, 2 to 6 above their
    plane; everything moved by a random rigid motion."""
    rng = np.random.default_rng(seed)
    Rs, ts, Xs = [], [], []
    for _ in range(count):
        ang = rng.uniform(0, 2 * np.pi) + np.cumsum([0.0, rng.uniform(0.5, 2.5), rng.uniform(0.5, 2.5)])
        X = np.stack([np.cos(ang), np.sin(ang), np.zeros(3)], axis=1)
        phi = rng.uniform(0, 2 * np.pi)
        C = np.array([(1 + distance) * np.cos(phi), (1 + distance) * np.sin(phi), rng.uniform(2, 6)])
        R = _look_at(C, X.mean(axis=0), rng)
        G, shift = so3_exp(rng.normal(size=3)), 3.0 * rng.normal(size=3)
        Rg = R @ G.T
        Rs.append(Rg), ts.append(-Rg @ (G @ C + shift)), Xs.append(X @ G.T + shift)
    R, t, X = np.array(Rs), np.array(ts), np.array(Xs)
    return _bearings(R, t, X), X, R, t


def scene(n: int, seed: int, camera: Camera, noise_px: float = 1.0, outlier_fraction: float = 0.5):
    """2D-3D correspondences of one image: points in the field of view at depths 4 to 12."""
    rng = np.random.default_rng(seed)
    R = quaternion_to_rotation(rng.normal(size=4))
    t = 5.0 * rng.normal(size=3)
    pose = Rigid3(R, t)
    px_true = rng.uniform([10, 10], [camera.width - 11, camera.height - 11], size=(n, 2))
    Xc = np.hstack([camera.cam_from_img(px_true), np.ones((n, 1))]) * rng.uniform(4.0, 12.0, (n, 1))
    X = pose.inverse().apply(Xc)
    px = px_true + rng.normal(0.0, noise_px, (n, 2))
    out = np.zeros(n, bool)
    out[rng.choice(n, int(round(outlier_fraction * n)), replace=False)] = True
    px[out] = rng.uniform([-0.5, -0.5], [camera.width - 0.5, camera.height - 0.5], size=(int(out.sum()), 2))
    return px, X, pose, out


# ----------------------------------------------------------------------------- P3P


def test_p3p_recovers_the_true_pose_in_1000_problems():
    y, X, R, t = general_problems(1000, 0)
    err, counts, (Rs, ts, sample) = _solution_errors(y, X, R, t)
    assert (err < 1e-8).mean() >= 0.998
    assert np.median(err) < 1e-12
    assert counts.min() >= 1 and counts.max() <= 4
    # every returned pose is a solution: the three points lie on their bearings, in front
    Xc = np.einsum("mij,mnj->mni", Rs, X[sample]) + ts[:, None]
    assert (Xc[..., 2] > 0).all()
    cos = np.einsum("mni,mni->mn", Xc / np.linalg.norm(Xc, axis=2, keepdims=True), y[sample])
    assert np.median(1.0 - cos.min(axis=1)) < 1e-14 and (1.0 - cos < 1e-9).mean() > 0.999
    assert np.allclose(np.einsum("mji,mjk->mik", Rs, Rs), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(Rs), 1.0, atol=1e-12)


def test_p3p_single_problem_and_argument_checks():
    y, X, R, t = general_problems(1, 5)
    Rs, ts, sample = p3p(y[0], X[0])
    assert (sample == 0).all() and 1 <= len(Rs) <= 4
    assert min(np.linalg.norm(Ri - R[0]) + np.linalg.norm(ti - t[0]) for Ri, ti in zip(Rs, ts)) < 1e-9
    with pytest.raises(ValueError, match="bearings"):
        p3p(np.ones((2, 4, 3)), np.ones((2, 4, 3)))
    with pytest.raises(ValueError, match="points"):
        p3p(y, X[:, :2])
    with pytest.raises(ValueError, match="NaN"):
        p3p(np.full((3, 3), np.nan), X[0])
    # coincident and collinear points give no pose, never an exception
    line = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0], [2.0, 0.0, 5.0]])
    assert len(p3p(line / np.linalg.norm(line, axis=1, keepdims=True), line)[0]) == 0
    same = np.array([[0.0, 0.0, 5.0]] * 3)
    assert len(p3p(np.array([[0.0, 0.0, 1.0]] * 3), same)[0]) == 0


@pytest.mark.parametrize("offset, tol, rate", [
    (1e-1, 1e-8, 0.99),   # measured 1.000 (500 problems)
    (1e-2, 1e-6, 0.98),   # measured 0.994
    (1e-3, 1e-6, 0.93),   # measured 0.966 (errors grow as 1 / offset^2: median 3e-8)
    (1e-4, 1e-4, 0.80),   # measured 0.852
])
def test_nearly_collinear_points(offset, tol, rate):
    err, _, _ = _solution_errors(*collinear_problems(500, offset, 1))
    assert rate <= (err < tol).mean() <= 1.0
    assert np.isfinite(err).mean() >= 0.99  # some pose is found nearly always


@pytest.mark.parametrize("distance, tol, rate", [
    (1e-2, 1e-8, 0.99),   # measured 1.000
    (1e-4, 1e-8, 0.99),   # measured 0.998 (median 1e-10: error ~ 1e-14 / distance)
    (0.0, 1e-6, 0.90),    # on the cylinder: two solutions merge, error ~ sqrt(eps); measured 0.936
])
def test_danger_cylinder(distance, tol, rate):
    err, _, _ = _solution_errors(*cylinder_problems(500, distance, 1))
    assert rate <= (err < tol).mean() <= 1.0
    assert np.isfinite(err).all()


@pytest.mark.parametrize("depth, tol, rate", [(1e2, 1e-8, 0.99), (1e4, 1e-6, 0.99)])
def test_far_points(depth, tol, rate):
    # bearings 3e-5 to 1e-2 rad apart at depth 1e4 (measured: 0.992 within 1e-8, 1.000 within 1e-6)
    y, X, R, t = general_problems(500, 2, depth=(depth, 1.5 * depth))
    err, _, _ = _solution_errors(y, X, R, t)
    assert rate <= (err < tol).mean() <= 1.0


# ----------------------------------------------------------------------------- refinement


@pytest.mark.parametrize("camera", [default_camera(), RADIAL, OPENCV], ids=lambda c: c.model)
def test_jacobian_matches_central_differences(camera):
    px, X, pose, _ = scene(40, 3, camera, noise_px=0.5, outlier_fraction=0.0)
    r, J, front = reprojection_residuals_and_jacobian(pose, px, X, camera)
    assert front.all() and r.shape == (40, 2) and J.shape == (40, 2, 6)
    h = 1e-6
    num = np.zeros_like(J)
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        rp = reprojection_residuals_and_jacobian(retract_pose(pose, e), px, X, camera)[0]
        rm = reprojection_residuals_and_jacobian(retract_pose(pose, -e), px, X, camera)[0]
        num[:, :, k] = (rp - rm) / (2 * h)
    assert np.abs(J - num).max() < 1e-5 * np.abs(J).max()
    # the residual is zero at the truth without noise, and so is the gradient
    clean = camera.img_from_cam(pose.apply(X))
    r0, J0, _ = reprojection_residuals_and_jacobian(pose, clean, X, camera)
    assert np.abs(r0).max() < 1e-9 and np.abs(np.einsum("nij,ni->j", J0, r0)).max() < 1e-6


def test_retract_pose_is_a_left_increment():
    pose = Rigid3.from_axis_angle([0.1, -0.2, 0.3], [1.0, 2.0, 3.0])
    delta = np.array([0.01, 0.02, -0.03, 0.1, 0.0, -0.2])
    new = retract_pose(pose, delta)
    expected = Rigid3(so3_exp(delta[:3]), delta[3:]) * pose
    assert np.allclose(new.matrix, expected.matrix, atol=1e-15)
    assert np.allclose(retract_pose(pose, np.zeros(6)).matrix, pose.matrix)


@pytest.mark.parametrize("camera", [default_camera(), RADIAL], ids=lambda c: c.model)
def test_refinement_converges_to_the_truth(camera):
    px, X, pose, _ = scene(60, 4, camera, noise_px=0.0, outlier_fraction=0.0)
    start = retract_pose(pose, np.array([0.02, -0.01, 0.015, 0.1, -0.05, 0.2]))
    res = refine_absolute_pose(start, px, X, camera)
    assert res.initial_cost > 100.0 and res.cost < 1e-16
    assert rotation_angle_deg(res.pose.rotation, pose.rotation) < 1e-8
    assert np.linalg.norm(res.pose.translation - pose.translation) < 1e-8
    # with noise: the cost falls to about N * sigma^2 (0.5 * 2 coordinates each)
    px, X, pose, _ = scene(200, 5, camera, noise_px=1.0, outlier_fraction=0.0)
    res = refine_absolute_pose(retract_pose(pose, np.full(6, 0.01)), px, X, camera)
    assert 0.7 * 200 < res.cost < 1.3 * 200
    with pytest.raises(ValueError, match="loss"):
        refine_absolute_pose(pose, px, X, camera, loss="l3")


# ----------------------------------------------------------------------------- estimator and RANSAC


def test_estimator_protocol():
    px, X, pose, _ = scene(50, 6, default_camera(), noise_px=0.0, outlier_fraction=0.0)
    est = AbsolutePoseEstimator(px, X, default_camera())
    assert est.sample_size == 3 and est.num_data == 50
    models, sample = est.estimate(np.array([[0, 1, 2], [3, 4, 5]]))
    assert models.shape[1:] == (3, 4) and len(models) == len(sample) and set(sample) <= {0, 1}
    r2 = est.residuals_sq(models)
    assert r2.shape == (len(models), 50)
    assert r2.min(axis=1).max() < 1e-12  # every model fits its own sample
    assert np.nanmin(np.where(np.isinf(r2), np.nan, r2).max(axis=1)) < 1e-12  # one fits all
    assert est.residuals_sq(models, np.array([0, 7])).shape == (len(models), 2)
    # a point behind the camera is an outlier, whatever its pixel
    flipped = pose.matrix.copy()
    flipped[:, 3] = -flipped[:, 3] - 2 * flipped[:, :3] @ X.mean(axis=0)
    assert np.isinf(est.residuals_sq(np.stack([pose.matrix, flipped]))[1]).mean() > 0.9
    refined = est.refine(models[0], np.ones(50, bool))
    assert refined.shape == (3, 4)
    assert np.abs(refined - pose.matrix).max() < 1e-8
    res = ransac(est, RansacOptions(max_error=1.0), np.random.default_rng(0))
    assert res.success and res.num_inliers == 50


@pytest.mark.parametrize("seed", range(5))
def test_ransac_with_half_outliers_and_one_pixel_noise(seed):
    px, X, pose, out = scene(300, 100 + seed, default_camera())
    res = estimate_absolute_pose(px, X, default_camera(), rng=np.random.default_rng(seed))
    assert res.success and res.reason == ""
    rot = rotation_angle_deg(res.cam_from_world.rotation, pose.rotation)
    pos = np.linalg.norm(res.cam_from_world.center - pose.center)
    # measured (5 seeds): 0.019 to 0.031 degrees, 0.002 to 0.004 units (points 4 to 12 away)
    assert 1e-3 < rot < 0.1
    assert 2e-4 < pos < 0.02
    assert res.inlier_mask[~out].mean() > 0.97 and res.inlier_mask[out].sum() <= 2
    assert res.num_inliers == res.inlier_mask.sum()
    assert 1.2 < res.rms_px < 1.6  # 1 px per coordinate: sqrt(2) radially, cut at 3 px
    assert res.trials < 2000


@pytest.mark.parametrize("camera", [RADIAL, OPENCV], ids=lambda c: c.model)
def test_distorted_camera(camera):
    px, X, pose, out = scene(300, 7, camera, noise_px=1.0, outlier_fraction=0.5)
    res = estimate_absolute_pose(px, X, camera, rng=np.random.default_rng(1))
    assert res.success
    assert 1e-3 < rotation_angle_deg(res.cam_from_world.rotation, pose.rotation) < 0.1
    assert 2e-4 < np.linalg.norm(res.cam_from_world.center - pose.center) < 0.02
    assert res.inlier_mask[~out].mean() > 0.97 and 1.2 < res.rms_px < 1.6
    # without noise the pose is exact: the residuals are through the distortion
    px, X, pose, _ = scene(100, 8, camera, noise_px=0.0, outlier_fraction=0.3)
    res = estimate_absolute_pose(px, X, camera, rng=np.random.default_rng(1))
    assert res.success and res.rms_px < 1e-8
    assert rotation_angle_deg(res.cam_from_world.rotation, pose.rotation) < 1e-8
    # ... and ignoring the distortion does not fit (the radial error reaches pixels)
    wrong = estimate_absolute_pose(px, X, camera.undistorted(), AbsolutePoseOptions(max_error_px=0.5),
                                   rng=np.random.default_rng(1))
    assert not wrong.success or wrong.rms_px > 0.1


def test_same_seed_same_result():
    px, X, _, _ = scene(200, 9, default_camera())
    a = estimate_absolute_pose(px, X, default_camera(), rng=np.random.default_rng(3))
    b = estimate_absolute_pose(px, X, default_camera(), rng=np.random.default_rng(3))
    assert np.array_equal(a.cam_from_world.matrix, b.cam_from_world.matrix)
    assert np.array_equal(a.inlier_mask, b.inlier_mask) and a.trials == b.trials


# ----------------------------------------------------------------------------- failures


def test_too_few_correspondences():
    px, X, _, _ = scene(30, 10, default_camera(), outlier_fraction=0.0)
    for n in (0, 3, 11):
        res = estimate_absolute_pose(px[:n], X[:n], default_camera())
        assert not res.success and res.reason.startswith("too few correspondences")
        assert res.cam_from_world is None and res.inlier_mask.shape == (n,) and not res.inlier_mask.any()
    # 3 points would do for P3P, but their poses are ambiguous: at least 4 are needed
    res = estimate_absolute_pose(px[:3], X[:3], default_camera(), AbsolutePoseOptions(min_inliers=4))
    assert not res.success and "need 4" in res.reason
    assert estimate_absolute_pose(px[:12], X[:12], default_camera()).success


def test_all_outliers_fail_cleanly():
    px, X, _, _ = scene(200, 11, default_camera(), outlier_fraction=0.0)
    rng = np.random.default_rng(0)
    res = estimate_absolute_pose(px[rng.permutation(200)], X, default_camera(), rng=rng)
    assert not res.success and res.reason.startswith("no consensus")
    assert res.num_inliers < 12 and res.num_inliers == res.inlier_mask.sum()


def test_collinear_points_are_degenerate():
    camera = default_camera()
    pose = Rigid3.from_axis_angle([0.1, 0.2, -0.1], [0.2, -0.1, 6.0])
    rng = np.random.default_rng(0)
    s = rng.uniform(-2.0, 2.0, 50)
    line = np.stack([s, 0.3 * s, 0.5 * s], axis=1) + rng.normal(0, 1e-6, (50, 3))
    px = camera.img_from_cam(pose.apply(line))
    res = estimate_absolute_pose(px, line, camera, rng=rng)
    assert not res.success and res.reason.startswith("degenerate")
    assert res.cam_from_world is not None and res.num_inliers == 50  # consensus, but no rotation about the line
    exact = np.stack([s, 0.3 * s, 0.5 * s], axis=1)
    res = estimate_absolute_pose(camera.img_from_cam(pose.apply(exact)), exact, camera,
                                 AbsolutePoseOptions(max_trials=200), rng=rng)
    assert not res.success and res.reason.startswith("no consensus")  # no sample gives a pose


def test_options_and_arguments_are_checked():
    for kw, name in [({"max_error_px": 0.0}, "max_error_px"), ({"confidence": 1.0}, "confidence"),
                     ({"min_inliers": 3}, "min_inliers"), ({"max_trials": 0}, "max_trials"),
                     ({"refine_rounds": 0}, "refine_rounds"), ({"min_spread": 1.0}, "min_spread")]:
        with pytest.raises(ValueError, match=name):
            AbsolutePoseOptions(**kw)
    px, X, _, _ = scene(20, 12, default_camera())
    with pytest.raises(ValueError, match="mismatched"):
        estimate_absolute_pose(px, X[:10], default_camera())
    with pytest.raises(ValueError, match="points"):
        estimate_absolute_pose(px, X[:, :2], default_camera())
    with pytest.raises(ValueError, match="camera"):
        estimate_absolute_pose(px, X, "PINHOLE")
    with pytest.raises(ValueError, match="options"):
        estimate_absolute_pose(px, X, default_camera(), RansacOptions())
