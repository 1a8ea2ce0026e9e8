"""Relative pose refinement, homographies, GRIC and the two-view decision on synthetic pairs."""

import math

import numpy as np
import pytest

from sfm.estimators.gric import gric
from sfm.estimators.homography import homography_dlt, homography_sampson_sq
from sfm.estimators.relative_pose import refine_relative_pose, retract, sampson_residuals_and_jacobian
from sfm.geometry.camera import Camera
from sfm.geometry.essential import essential_from_pose, sampson_error
from sfm.geometry.rigid import angle_between_deg, rotation_angle_deg
from sfm.geometry.two_view import TwoViewOptions, estimate_two_view
from sfm.synthetic import make_pair


def _normalized(pair):
    return pair.camera.cam_from_img(pair.x1), pair.camera.cam_from_img(pair.x2)


def test_sampson_jacobian_equals_central_differences():
    for seed in range(5):
        pair = make_pair("general", 60, noise_px=1.0, rng=seed)
        x1, x2 = _normalized(pair)
        pose = retract(pair.cam2_from_cam1.__class__(pair.cam2_from_cam1.rotation,
                                                     pair.cam2_from_cam1.translation), np.zeros(5))
        f1, f2 = np.array([1000.0, 980.0]), np.array([950.0, 1010.0])
        r, J = sampson_residuals_and_jacobian(pose, x1, x2, f1, f2)
        h = 1e-6
        Jn = np.stack([(sampson_residuals_and_jacobian(retract(pose, h * e), x1, x2, f1, f2)[0]
                        - sampson_residuals_and_jacobian(retract(pose, -h * e), x1, x2, f1, f2)[0]) / (2 * h)
                       for e in np.eye(5)], axis=1)
        np.testing.assert_allclose(J, Jn, rtol=1e-6, atol=1e-6 * np.abs(J).max())


def test_sampson_error_in_pixels_matches_noise():
    """Noise of sigma px in both images gives a Sampson error of std sigma (first order)."""
    pair = make_pair("general", 4000, noise_px=0.7, rng=11)
    x1, x2 = _normalized(pair)
    r = sampson_error(essential_from_pose(pair.cam2_from_cam1), x1, x2, 1000.0, 1000.0)
    assert 0.63 < r.std() < 0.77


def test_cost_and_gradient_vanish_at_ground_truth():
    pair = make_pair("general", 200, noise_px=0.0, rng=3)
    x1, x2 = _normalized(pair)
    r, J = sampson_residuals_and_jacobian(pair.cam2_from_cam1, x1, x2, 1000.0, 1000.0)
    assert np.abs(r).max() < 1e-9 and np.abs(J.T @ r).max() < 1e-9 * np.abs(J).sum(axis=0).max()
    start = retract(pair.cam2_from_cam1, np.array([0.01, -0.02, 0.01, 0.03, -0.02]))
    res = refine_relative_pose(start, x1, x2, 1000.0, 1000.0)
    assert res.cost < 1e-16 < res.initial_cost
    assert rotation_angle_deg(res.pose.rotation, pair.cam2_from_cam1.rotation) < 1e-7
    assert angle_between_deg(res.pose.translation, pair.cam2_from_cam1.translation) < 1e-6


def test_homography_dlt_and_sampson_error():
    pair = make_pair("planar", 300, noise_px=0.0, rng=4)
    H = homography_dlt(pair.x1, pair.x2)
    assert np.sqrt(homography_sampson_sq(H, pair.x1, pair.x2)).max() < 1e-8
    # the 4-D Sampson error of noise sigma in both images is chi-square with 2 dof: mean 2 sigma^2
    noisy = make_pair("planar", 5000, noise_px=0.5, rng=4)
    e2 = homography_sampson_sq(homography_dlt(noisy.x1_true, noisy.x2_true), noisy.x1, noisy.x2)
    assert 0.9 * 2 * 0.25 < e2.mean() < 1.1 * 2 * 0.25


def test_gric_terms_by_hand():
    e2 = np.array([0.0, 1.0, 4.0, 100.0])
    t = gric(e2, 1.0, d=3, k=5)  # caps at 2 * (4 - 3) = 2
    assert t.data == pytest.approx(0 + 1 + 2 + 2)
    assert t.score == pytest.approx(5 + math.log(4) * 3 * 4 + math.log(16) * 5)
    assert gric(e2, 2.0, d=2, k=8).data == pytest.approx(0 + 0.25 + 1 + 4)
    with pytest.raises(ValueError, match="sigma"):
        gric(e2, 0.0, 3, 5)


def test_ransac_finds_the_true_pose_with_half_outliers():
    rot, trans = [], []
    for seed in range(20):
        pair = make_pair("general", 400, noise_px=1.0, outlier_fraction=0.5, rng=seed)
        res = estimate_two_view(pair.x1, pair.x2, pair.camera, pair.camera, TwoViewOptions(max_error_px=3.0),
                                np.random.default_rng(seed))
        assert res.success and res.decision == "essential"
        found = res.inlier_mask
        assert (found & pair.inlier).sum() >= 0.95 * pair.inlier.sum()
        # a random outlier lies within 3 px of its epipolar line with a chance of about 6 / 700
        assert (found & ~pair.inlier).sum() <= 0.05 * (~pair.inlier).sum()
        rot.append(rotation_angle_deg(res.cam2_from_cam1.rotation, pair.cam2_from_cam1.rotation))
        trans.append(angle_between_deg(res.cam2_from_cam1.translation, pair.cam2_from_cam1.translation))
    # the errors follow the 1 px noise: small, but not zero
    assert 0.005 < np.median(rot) < 0.2 and max(rot) < 0.5
    assert 0.02 < np.median(trans) < 1.0 and max(trans) < 3.0


def test_noise_free_pair_is_exact():
    pair = make_pair("general", 100, noise_px=0.0, rng=8)
    res = estimate_two_view(pair.x1, pair.x2, pair.camera, pair.camera, rng=np.random.default_rng(0))
    assert rotation_angle_deg(res.cam2_from_cam1.rotation, pair.cam2_from_cam1.rotation) < 1e-7
    assert angle_between_deg(res.cam2_from_cam1.translation, pair.cam2_from_cam1.translation) < 1e-6
    assert res.inlier_mask.all() and res.sampson_rms_px < 1e-8
    # with outliers every true inlier is found; an outlier that happens to lie within 1 px of
    # its epipolar line cannot be told apart and may be kept
    pair = make_pair("general", 100, noise_px=0.0, outlier_fraction=0.3, rng=8)
    res = estimate_two_view(pair.x1, pair.x2, pair.camera, pair.camera, rng=np.random.default_rng(0))
    assert (res.inlier_mask & pair.inlier).sum() == pair.inlier.sum()
    assert (res.inlier_mask & ~pair.inlier).sum() <= 2


@pytest.mark.parametrize("kind, expected", [("planar", "planar"), ("rotation", "rotation"), ("general", "essential")])
def test_gric_decision_rate_over_200_scenes(kind, expected):
    decisions = []
    for seed in range(200):
        pair = make_pair(kind, 300, noise_px=1.0, outlier_fraction=0.2, rng=1000 + seed)
        res = estimate_two_view(pair.x1, pair.x2, pair.camera, pair.camera, TwoViewOptions(max_error_px=3.0),
                                np.random.default_rng(seed))
        decisions.append(res.decision)
        assert res.success and set(res.gric) >= {"essential", "homography"}
        if res.decision != "essential":
            assert res.cam2_from_cam1 is None and res.essential_pose is not None
    decisions = np.array(decisions)
    assert (decisions == expected).mean() >= 0.98
    if kind != "general":  # a homography decision is never silently oriented
        assert (decisions != "essential").mean() >= 0.98


def test_rotation_only_pair_reports_its_rotation():
    pair = make_pair("rotation", 200, noise_px=0.5, rng=21)
    res = estimate_two_view(pair.x1, pair.x2, pair.camera, pair.camera, TwoViewOptions(max_error_px=2.0))
    assert res.decision == "rotation"
    assert 1e-4 < rotation_angle_deg(res.rotation, pair.cam2_from_cam1.rotation) < 0.1


def test_same_seed_same_result():
    pair = make_pair("general", 300, noise_px=1.0, outlier_fraction=0.4, rng=5)
    a = estimate_two_view(pair.x1, pair.x2, pair.camera, pair.camera, rng=np.random.default_rng(7))
    b = estimate_two_view(pair.x1, pair.x2, pair.camera, pair.camera, rng=np.random.default_rng(7))
    assert np.array_equal(a.E, b.E) and np.array_equal(a.inlier_mask, b.inlier_mask)


def test_too_few_inliers_is_a_failure_not_an_error():
    rng = np.random.default_rng(0)
    cam = Camera.pinhole(800, 800, 319.5, 239.5, 640, 480)
    res = estimate_two_view(rng.uniform(0, 640, (40, 2)), rng.uniform(0, 480, (40, 2)), cam, cam,
                            TwoViewOptions(max_trials=200), rng)
    assert not res.success and res.decision == "failed" and res.message


def test_bad_input():
    cam = Camera.pinhole(800, 800, 319.5, 239.5, 640, 480)
    good = np.random.default_rng(0).uniform(0, 400, (10, 2))
    with pytest.raises(ValueError, match="x1: at least 5"):
        estimate_two_view(good[:4], good[:4], cam, cam)
    bad = good.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="x2: 1 row"):
        estimate_two_view(good, bad, cam, cam)
    bad[3, 1] = np.inf
    with pytest.raises(ValueError, match="x1: 1 row"):
        estimate_two_view(bad, good, cam, cam)
    with pytest.raises(ValueError, match="mismatched lengths"):
        estimate_two_view(good, good[:8], cam, cam)
    with pytest.raises(ValueError, match="x1: expected shape"):
        estimate_two_view(np.zeros((10, 3)), good, cam, cam)
    with pytest.raises(ValueError, match="focal length must be > 0"):
        Camera.pinhole(-800, 800, 319.5, 239.5, 640, 480)
    with pytest.raises(ValueError, match="camera2"):
        estimate_two_view(good, good, cam, np.eye(3))
    with pytest.raises(ValueError, match="max_error_px"):
        TwoViewOptions(max_error_px=-1)
