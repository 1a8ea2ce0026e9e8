"""Statistical tests of sfm.bundle: sigma_0, calibrated covariances, outlier removal (seeded synthetic scenes)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sfm.bundle import BundleOptions, BundleProblem, bundle_adjust, perturb_problem, problem_from_scene
from sfm.geometry.rigid import so3_log
from sfm.synthetic import SceneOptions, make_scene

CALIBRATION_RUNS = 200


def truth_problem(seed: int, n_cameras: int, n_points: int, **kw) -> BundleProblem:
    scene = make_scene(SceneOptions(n_cameras=n_cameras, n_points=n_points, layout="sequence", noise_px=0.0, **kw), seed)
    return problem_from_scene(scene, noise_free=True)


def random_covariances(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 2, 2) anisotropic covariances, standard deviations 0.2 to 2 px, random orientation."""
    sd = rng.uniform(0.2, 2.0, (n, 2))
    angle = rng.uniform(0, np.pi, n)
    c, s = np.cos(angle), np.sin(angle)
    Rm = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return Rm @ (sd[:, :, None] ** 2 * np.eye(2)) @ np.swapaxes(Rm, 1, 2)


def noisy(
    truth: BundleProblem,
    rng: np.random.Generator,
    sigma: float = 1.0,
    covariances: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> BundleProblem:
    """``truth`` observed with Gaussian noise of std ``sigma`` px or of the given covariances.

    The observations are weighted by ``weights`` (covariances), by default the covariances of the noise.
    """
    n = truth.n_observations
    if covariances is None:
        noise = rng.normal(0.0, sigma, (n, 2))
    else:
        noise = np.einsum("nij,nj->ni", np.linalg.cholesky(covariances), rng.normal(size=(n, 2)))
    return BundleProblem(truth.cameras, truth.image_camera, truth.poses, truth.points, truth.image_index,
                         truth.point_index, truth.pixels + noise, covariances if weights is None else weights)


def pose_errors(result, truth: BundleProblem) -> np.ndarray:
    """(V, 6) ``(dw, dt)`` with ``R_est = exp(dw) R_true``, ``t_est = t_true + dt``."""
    est = result.problem
    dw = so3_log(est.rotations() @ np.swapaxes(truth.rotations(), 1, 2))
    return np.hstack([dw, est.translations() - truth.translations()])


def outlier_problem(seed: int, noise_px: float):
    """A sequence with 20 % outlying observations: scene, problem, outlier mask (per observation) and
    a perturbed start (images 0 and 1 kept)."""
    scene = make_scene(SceneOptions(n_cameras=8, n_points=400, layout="sequence", noise_px=noise_px, outlier_fraction=0.2),
                       seed)
    problem = problem_from_scene(scene)
    is_out = scene.outlier[problem.point_index, problem.image_index]
    start = perturb_problem(problem, np.random.default_rng(seed), rotation_deg=0.2, center_sigma=0.02, point_sigma=0.02,
                            keep_images=[0, 1])
    return scene, problem, is_out, start


def normalized_pose_errors(scene, problem: BundleProblem, reference, *results, free=None) -> list[np.ndarray]:
    """The pose errors of ``results`` against the scene's truth, over the standard deviations of
    ``reference``'s pose covariances, for its free poses (or those of ``free``)."""
    truth = problem.with_state(poses=scene.cams_from_world, points=scene.points3D)
    std = np.sqrt(np.diagonal(reference.covariance.poses, axis1=1, axis2=2))
    free = ~reference.pose_fixed if free is None else free
    return [pose_errors(r, truth)[free] / std[free] for r in results]


@pytest.mark.parametrize("sigma", [0.3, 1.0, 3.0])
@pytest.mark.parametrize("seed", range(3))
def test_sigma0_matches_the_injected_noise(sigma, seed):
    truth = truth_problem(seed, 10, 500)
    rng = np.random.default_rng(100 + seed)
    start = perturb_problem(noisy(truth, rng, sigma), rng, rotation_deg=0.1, center_sigma=0.01, point_sigma=0.01)
    result = bundle_adjust(start)
    assert result.success
    assert result.redundancy > 3000
    assert result.sigma0 == pytest.approx(sigma, rel=0.10)
    # sum |r|^2 = sigma^2 * redundancy for least-squares residuals
    assert result.rms_px == pytest.approx(sigma * np.sqrt(result.redundancy / start.n_observations), rel=0.10)


@pytest.mark.parametrize("seed", range(3))
def test_sigma0_is_one_with_the_true_observation_covariances(seed):
    truth = truth_problem(seed, 10, 500)
    rng = np.random.default_rng(200 + seed)
    cov = random_covariances(rng, truth.n_observations)
    for scale in (0.25, 1.0, 4.0):  # covariances known up to a factor: sigma0 estimates its square root
        result = bundle_adjust(noisy(truth, rng, covariances=cov * scale, weights=cov))
        assert result.success
        assert result.sigma0 == pytest.approx(np.sqrt(scale), rel=0.10)


def test_predicted_covariances_are_calibrated():
    """Over 200 seeded noise draws, the spread of the estimates matches the predicted covariances."""
    truth = truth_problem(11, 5, 100)
    cov = random_covariances(np.random.default_rng(11), truth.n_observations)
    options = BundleOptions(compute_covariance=True, covariance_a_posteriori=False)
    pose_err, point_err, pose_cov, point_cov, sigma0 = [], [], [], [], []
    for run in range(CALIBRATION_RUNS):
        result = bundle_adjust(noisy(truth, np.random.default_rng(1000 + run), covariances=cov), options)
        assert result.success
        pose_err.append(pose_errors(result, truth))
        point_err.append(result.problem.points - truth.points)
        pose_cov.append(result.covariance.poses)
        point_cov.append(result.covariance.points)
        sigma0.append(result.sigma0)
    free = ~result.pose_fixed
    assert free.sum() == 6 * 5 - 7
    e_pose = np.array(pose_err)[:, free]  # (runs, 23)
    pred_var = np.diagonal(np.mean(pose_cov, axis=0), axis1=1, axis2=2)[free]
    emp_var = np.mean(e_pose**2, axis=0)  # about the truth: the estimator is (nearly) unbiased
    ratio = emp_var / pred_var
    assert np.all(np.abs(np.sqrt(ratio) - 1) < 0.20), np.sqrt(ratio)
    assert np.mean(ratio) == pytest.approx(1.0, abs=0.15)
    e_point = np.array(point_err).reshape(CALIBRATION_RUNS, -1)
    pred_point = np.diagonal(np.mean(point_cov, axis=0), axis1=1, axis2=2).reshape(-1)
    point_ratio = np.mean(e_point**2, axis=0) / pred_point
    assert np.all(np.abs(np.sqrt(point_ratio) - 1) < 0.25), np.sqrt(point_ratio).min()
    assert np.mean(point_ratio) == pytest.approx(1.0, abs=0.15)
    # full point covariances (correlations included): mean squared Mahalanobis distance is 3
    inv = np.linalg.inv(np.mean(point_cov, axis=0))
    d2 = np.einsum("rpi,pij,rpj->rp", np.array(point_err), inv, np.array(point_err))
    assert np.mean(d2) / 3 == pytest.approx(1.0, abs=0.15)
    assert np.mean(sigma0) == pytest.approx(1.0, abs=0.02)


@pytest.mark.parametrize("seed", range(3))
def test_outliers_are_removed_and_the_poses_reach_the_outlier_free_accuracy(seed):
    scene, problem, is_out, start = outlier_problem(seed, 0.5)
    assert is_out.mean() == pytest.approx(0.2, abs=1e-3)
    options = BundleOptions(loss="cauchy", loss_scale=1.0, outlier_threshold=4.0, compute_covariance=True)
    result = bundle_adjust(start, options)
    assert result.success and result.rounds >= 2
    removed = ~result.inlier
    assert result.num_outliers == removed.sum()
    assert (removed & is_out).sum() >= 0.98 * is_out.sum()
    assert (removed & ~is_out).sum() <= 0.01 * (~is_out).sum()
    assert result.sigma0 == pytest.approx(0.5, rel=0.10)
    # the same problem without its outliers (and without points left with fewer than 2 observations)
    clean = start.subset(~is_out)
    n_obs = np.bincount(clean.point_index, minlength=clean.n_points)
    clean = clean.subset(n_obs[clean.point_index] >= 2)
    n_obs = np.bincount(clean.point_index, minlength=clean.n_points)
    oracle = bundle_adjust(clean, BundleOptions(fixed_points=tuple(np.flatnonzero(n_obs < 2)), compute_covariance=True))
    robust_err, oracle_err = normalized_pose_errors(scene, problem, oracle, result, oracle, free=~result.pose_fixed)
    # the errors are those expected of the outlier-free problem (normalized RMS about 1) ...
    assert 0.5 < np.sqrt(np.mean(robust_err**2)) < 1.5
    assert np.abs(robust_err).max() < 4.5
    # ... and close to its solution (the few outliers left within the threshold, and the few
    # inliers beyond it, move the poses by a fraction of their standard deviation)
    assert np.abs(robust_err - oracle_err).max() < 0.75
    assert np.sqrt(np.mean(robust_err**2)) < 1.25 * np.sqrt(np.mean(oracle_err**2))


def test_outlier_test_keeps_every_observation_of_a_clean_problem():
    truth = truth_problem(5, 6, 200)
    for problem in (truth, noisy(truth, np.random.default_rng(5), 0.5)):
        result = bundle_adjust(problem, BundleOptions(loss="huber", outlier_threshold=5.0))
        assert result.success
        assert result.num_outliers == 0 and result.inlier.all()
        assert result.point_valid.all() and result.image_valid.all()


@pytest.mark.parametrize("seed", range(2))
def test_outliers_in_noise_free_data_are_removed_and_the_poses_come_back_exactly(seed):
    scene, problem, is_out, start = outlier_problem(seed, 0.0)
    result = bundle_adjust(start, BundleOptions(loss="cauchy", loss_scale=1.0, outlier_threshold=4.0, function_tolerance=1e-14))
    assert (~result.inlier & is_out).sum() == is_out.sum()
    # inliers are lost with their point when its other observations are outliers (2-view points)
    assert (~result.inlier & ~is_out).sum() < 0.10 * (~is_out).sum()
    truth = problem.with_state(poses=scene.cams_from_world, points=scene.points3D)
    err = pose_errors(result, truth)
    assert np.abs(err[:, :3]).max() < 1e-9  # radians
    assert np.abs(err[:, 3:]).max() < 1e-8
    assert result.sigma0 < 1e-8


@pytest.mark.parametrize("seed", range(3))
def test_loose_robust_rounds_remove_the_same_outliers_and_reach_the_same_estimate(seed):
    """``robust_function_tolerance`` loosens only the rounds that decide the outliers: the last
    round of least squares on the kept observations gives the same estimate with fewer solves."""
    scene, problem, is_out, start = outlier_problem(seed, 0.5)
    options = BundleOptions(loss="cauchy", loss_scale=1.0, outlier_threshold=4.0, compute_covariance=True)
    strict = bundle_adjust(start, options)
    loose = bundle_adjust(start, replace(options, robust_function_tolerance=1e-4))
    assert strict.success and loose.success
    assert 0 < loose.iterations < strict.iterations
    assert (strict.inlier != loose.inlier).sum() <= 2
    assert (~loose.inlier & is_out).sum() >= 0.98 * is_out.sum()
    assert (~loose.inlier & ~is_out).sum() <= 0.01 * (~is_out).sum()
    assert loose.sigma0 == pytest.approx(strict.sigma0, rel=0.01) and loose.sigma0 == pytest.approx(0.5, rel=0.1)
    strict_err, loose_err = normalized_pose_errors(scene, problem, strict, strict, loose)
    assert 0.5 < np.sqrt(np.mean(loose_err**2)) < 1.5
    assert np.abs(loose_err - strict_err).max() < 0.1  # a tenth of a standard deviation


def test_an_outlier_point_running_off_to_infinity_is_removed():
    """Two outlying observations of a two-view point: the point runs off towards infinity, where
    its linearization "explains" any residual; it is judged by its residual and dropped, and the
    estimate is not pulled (seed 2 of the scene above, whose point 97 is such a point)."""
    scene, problem, _, start = outlier_problem(2, 0.5)
    obs = np.flatnonzero(problem.point_index == 97)
    assert len(obs) == 2 and scene.outlier[97, problem.image_index[obs]].all()
    for tolerance in (None, 1e-4):
        result = bundle_adjust(start, BundleOptions(loss="cauchy", loss_scale=1.0, outlier_threshold=4.0,
                                                    robust_function_tolerance=tolerance))
        # the observation that does not fit is removed, the point is left with one and not used
        assert result.inlier[obs].sum() <= 1 and not result.point_valid[97]
        assert result.sigma0 == pytest.approx(0.5, rel=0.1)
        kept = result.inlier & result.point_valid[problem.point_index]
        residual = np.linalg.norm(result.problem.reprojection_residuals()[kept], axis=1)
        assert 0.1 < np.sqrt(np.mean(residual**2)) < 1.0


def test_robust_function_tolerance_is_validated():
    with pytest.raises(ValueError, match="robust_function_tolerance"):
        BundleOptions(robust_function_tolerance=-1e-4)
    with pytest.raises(ValueError, match="robust_function_tolerance"):
        BundleOptions(robust_function_tolerance=float("nan"))
    assert BundleOptions().robust_function_tolerance is None
