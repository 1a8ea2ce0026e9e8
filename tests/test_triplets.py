"""Triplet orientation (sfm.orientation.triplets) and its inputs on synthetic sequences."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor

from dataclasses import replace

import numpy as np
import pytest

from matching.pairs import PairMatches
from sfm.geometry.essential import essential_from_pose
from sfm.geometry.rigid import Rigid3, rotation_angle_deg, so3_log
from sfm.geometry.two_view import TwoViewOptions, estimate_two_view
from sfm.orientation import (
    AdjustOptions,
    Keypoints,
    PairCorrespondences,
    SequenceMatches,
    TripletInput,
    TripletOptions,
    from_pair_matches,
    orient_triplet,
    orient_triplets,
    sequence_from_scene,
    triplet_inputs,
)
from sfm.orientation.tracks import one_to_one, triplet_tracks
from sfm.orientation.triplets import three_ray_check
from sfm.synthetic import SceneOptions, make_scene

#: 1 px noise: the RANSAC threshold at 3 sigma.
OPTIONS = TripletOptions(two_view=TwoViewOptions(max_error_px=3.0), max_reproj_px=4.0)


def sequence_scene(seed: int, n_cameras: int = 6, n_points: int = 900, outliers: float = 0.03, noise: float = 1.0,
                   **kw):
    return make_scene(SceneOptions(n_cameras=n_cameras, n_points=n_points, layout="sequence", noise_px=noise,
                                   outlier_fraction=outliers, **kw), seed)


def truth_in_gauge(scene, images) -> list[Rigid3]:
    """The true poses of ``images`` with world = camera of the first, unit = first baseline."""
    first = scene.cams_from_world[images[0]].inverse()
    rel = [scene.cams_from_world[v] * first for v in images]
    unit = np.linalg.norm(rel[1].center)
    return [Rigid3(p.rotation, p.translation / unit) for p in rel]


def keypoint_points(scene, image: int) -> np.ndarray:
    """Point index of every keypoint of ``image`` (the rule of sequence_from_scene)."""
    return np.flatnonzero(scene.visible[:, image])


def replace_pair(matches: SequenceMatches, pair: PairCorrespondences, keypoints: dict | None = None) -> SequenceMatches:
    kps = list(matches.keypoints)
    for v, kp in (keypoints or {}).items():
        kps[v] = kp
    return SequenceMatches(matches.cameras, tuple(kps), {**matches.pairs, pair.images: pair})


# --------------------------------------------------------------------------- accuracy


@pytest.fixture(scope="module")
def oriented():
    """Triplets of three seeded sequences, with covariances: (scene, triplet input, model)."""
    options = TripletOptions(two_view=OPTIONS.two_view, max_reproj_px=4.0, adjust=AdjustOptions(compute_covariance=True))
    out = []
    for seed in range(3):
        scene = sequence_scene(seed, n_points=1200)
        for t in triplet_inputs(sequence_from_scene(scene))[::3]:
            out.append((scene, t, orient_triplet(t, options)))
    return out


def test_triplet_poses_match_truth_within_the_noise(oriented):
    chi2 = []
    for scene, t, model in oriented:
        assert model.success, model.reason
        block = model.block
        truth = truth_in_gauge(scene, t.images)
        assert block.images.tolist() == list(t.images)
        assert np.allclose(block.poses[0].matrix, np.hstack([np.eye(3), np.zeros((3, 1))]))
        assert abs(np.linalg.norm(block.poses[1].center) - 1.0) < 1e-12
        for k in (1, 2):
            rot = rotation_angle_deg(block.poses[k].rotation, truth[k].rotation)
            centre = np.linalg.norm(block.poses[k].center - truth[k].center)
            assert 1e-4 < rot < 0.25
            assert 1e-5 < centre < 0.03
            dw = so3_log(block.poses[k].rotation @ truth[k].rotation.T)
            cov = block.covariance.poses[k, :3, :3]
            chi2.append(dw @ np.linalg.solve(cov, dw))
        assert 0.85 < block.sigma0 < 1.1
        assert block.n_points > 300
        assert block.report["kind"] == "triplet"
    # rotation errors consistent with the a posteriori covariances (chi-square, 3 dof each)
    assert 0.3 < np.mean(chi2) / 3.0 < 3.0


def test_relative_scale_matches_the_true_baseline_ratio(oriented):
    for scene, t, model in oriented:
        truth = truth_in_gauge(scene, t.images)
        true_ratio = np.linalg.norm(truth[2].center)
        stats = model.report["baseline_ratio"]
        assert abs(model.baseline_ratio / true_ratio - 1.0) < 0.04
        assert stats["estimate"] == model.baseline_ratio
        # the standard error from the points' scatter (the pairs' pose errors come on top)
        assert 1e-4 < stats["relative_std"] < 0.01
        assert abs(stats["median"] / true_ratio - 1.0) < 0.04
        # the angular noise of a ray: 1 px at a focal length of 1000 px, per coordinate
        assert 5e-4 < stats["ray_noise_rad"] < 4e-3
        assert stats["inliers"] >= OPTIONS.min_common_points and stats["inliers"] <= stats["usable"]
        # the bundle adjustment brings the ratio closer
        assert abs(model.report["baseline_ratio_adjusted"] / true_ratio - 1.0) < 0.01


def test_report_records_every_decision(oriented):
    _, _, model = oriented[0]
    rep = model.report
    for name in ("pair_ab", "pair_ac"):
        assert rep[name]["two_view"]["decision"] == "essential"
        gric = rep[name]["two_view"]["gric"]
        assert gric["essential"] < gric["homography"]
    assert rep["tracks"]["direct"] > 0 and rep["tracks"]["tracks"] >= rep["tracks"]["direct"]
    check = rep["three_ray_check"]
    assert check["accepted"] + sum(check["rejected"].values()) == check["checked"]
    bundle = rep["bundle"]
    assert bundle["iterations"] > 0 and bundle["outliers_removed"] >= 0 and 0.85 < bundle["sigma0"] < 1.1
    assert "world = camera frame of image" in bundle["datum"]
    for key in ("seconds", "seconds_two_view", "seconds_scale", "seconds_three_ray_check"):
        assert rep[key] >= 0.0
    assert json.loads(json.dumps(rep)) == rep


# --------------------------------------------------------------------------- checks


def shift_along_epipolar_lines(scene, a: int, c: int, ids: np.ndarray, rng: np.random.Generator,
                               steps_px: tuple[float, float] = (15.0, 40.0), xy: np.ndarray | None = None) -> np.ndarray:
    """Observations of points ``ids`` in ``c`` moved ``steps_px`` along their true epipolar lines of ``a``.

    ``xy (len(ids), V, 2)`` are the observations to use instead of the scene's.
    """
    K = scene.camera.K
    F = np.linalg.inv(K).T @ essential_from_pose(scene.relative_pose(a, c)) @ np.linalg.inv(K)
    obs = scene.observations[ids] if xy is None else xy
    lines = np.hstack([obs[:, a], np.ones((len(ids), 1))]) @ F.T
    direction = np.stack([lines[:, 1], -lines[:, 0]], axis=1)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    step = rng.uniform(*steps_px, len(ids)) * rng.choice([-1.0, 1.0], len(ids))
    return obs[:, c] + step[:, None] * direction


def test_three_ray_check_rejects_matches_that_pass_both_epipolar_tests():
    rng = np.random.default_rng(4)
    for seed in range(3):
        scene = sequence_scene(10 + seed, n_cameras=3, outliers=0.0)
        ids = np.flatnonzero(scene.visible.all(axis=1))
        wrong = rng.choice(len(ids), 30, replace=False)
        xy = scene.observations[ids].copy()
        xy[wrong, 2] = shift_along_epipolar_lines(scene, 0, 2, ids[wrong], rng)
        xn = np.stack([scene.camera.cam_from_img(xy[:, v]) for v in range(3)], axis=1)
        poses = truth_in_gauge(scene, (0, 1, 2))
        _, accepted, rejected = three_ray_check(xn, poses, [scene.camera] * 3, 4.0, 1.0)
        assert not accepted[wrong].any()
        good = np.ones(len(ids), bool)
        good[wrong] = False
        assert accepted[good].mean() > 0.97
        assert rejected["reprojection"] >= 30 and rejected["not_valid"] + rejected["angle"] < 10


def test_triplet_removes_injected_wrong_matches():
    rng = np.random.default_rng(7)
    scene = sequence_scene(21, n_cameras=3, outliers=0.0)
    matches = sequence_from_scene(scene)
    ids = np.flatnonzero(scene.visible.all(axis=1))
    wrong = rng.choice(ids, 40, replace=False)
    kp_c = np.searchsorted(keypoint_points(scene, 2), wrong)
    xy_c = np.array(matches.keypoints[2].xy)
    xy_c[kp_c] = shift_along_epipolar_lines(scene, 0, 2, wrong, rng)
    ac, bc = matches.pair(0, 2), matches.pair(1, 2)
    matches = replace_pair(matches, PairCorrespondences(0, 2, ac.k_i, ac.k_j, ac.x_i, xy_c[ac.k_j]), {2: Keypoints(xy_c)})
    matches = replace_pair(matches, PairCorrespondences(1, 2, bc.k_i, bc.k_j, bc.x_i, xy_c[bc.k_j]))
    clean = orient_triplet(triplet_inputs(sequence_from_scene(scene))[0], OPTIONS)
    model = orient_triplet(triplet_inputs(matches)[0], OPTIONS)
    assert model.success, model.reason
    # the wrong matches lie on their epipolar lines of a-c: the pair keeps them ...
    assert model.report["pair_ac"]["inliers"] >= len(ac) - 5
    # ... and the three rays reject them
    rejected = model.report["three_ray_check"]["rejected"]["reprojection"]
    extra = rejected - clean.report["three_ray_check"]["rejected"]["reprojection"]
    assert 36 <= extra <= 44
    block = model.block
    assert not np.isin(kp_c, block.obs_keypoint[block.obs_image == 2]).any()
    assert abs(model.baseline_ratio / clean.baseline_ratio - 1.0) < 0.005


@pytest.mark.parametrize("kind", ["planar", "rotation"])
def test_planar_or_rotation_only_triplet_fails_with_the_gric_decision(kind):
    scene = make_scene(SceneOptions(n_cameras=3, n_points=600, kind=kind, layout="sequence", noise_px=1.0,
                                    outlier_fraction=0.03), 3)
    model = orient_triplet(triplet_inputs(sequence_from_scene(scene))[0], OPTIONS)
    assert not model.success and model.block is None
    assert model.reason.startswith(f"pair (0, 1): {kind}")
    assert "GRIC" in model.reason
    gric = model.report["pair_ab"]["two_view"]["gric"]
    assert model.report["pair_ab"]["two_view"]["decision"] == kind
    assert gric["homography"] < gric["essential"]
    assert model.report["success"] is False and model.report["reason"] == model.reason


def test_too_few_common_points_fail_with_a_reason():
    scene = sequence_scene(5, n_cameras=3, outliers=0.0)
    matches = sequence_from_scene(scene)
    ab, ac = matches.pair(0, 1), matches.pair(0, 2)
    # the pairs a-b and a-c share only 12 keypoints of a; no pair b-c
    rest = np.intersect1d(ab.k_i, ac.k_i)[12:]
    keep_ab = ~np.isin(ab.k_i, rest[1::2])
    keep_ac = ~np.isin(ac.k_i, rest[::2])
    t = triplet_inputs(matches)[0]
    t = TripletInput(t.images, t.cameras, t.keypoints,
                     PairCorrespondences(0, 1, ab.k_i[keep_ab], ab.k_j[keep_ab], ab.x_i[keep_ab], ab.x_j[keep_ab]),
                     PairCorrespondences(0, 2, ac.k_i[keep_ac], ac.k_j[keep_ac], ac.x_i[keep_ac], ac.x_j[keep_ac]))
    model = orient_triplet(t, OPTIONS)
    assert not model.success
    assert model.reason.startswith("too few common points: 12 with a usable scale ratio")
    assert model.report["tracks"]["direct"] == 12


def test_missing_pair_fails_with_a_reason():
    scene = sequence_scene(6, n_cameras=3, outliers=0.0, n_points=300)
    t = triplet_inputs(sequence_from_scene(scene, offsets=(1,)))[0]
    model = orient_triplet(t, replace(OPTIONS, chain_fallback=False))
    assert not model.success and model.reason == "pair (0, 2): no correspondences given"
    no_bc = TripletInput(t.images, t.cameras, t.keypoints, t.pair_ab, None, None)
    model = orient_triplet(no_bc, OPTIONS)
    assert not model.success and model.reason == "pair (0, 2): no correspondences given"


@pytest.mark.parametrize("seed", [6, 7, 8])
def test_camera_c_from_the_chained_pair_when_a_c_is_missing(seed):
    """Without the pair (a, c) the triplet is rooted at b (pairs b-a, b-c), as accurate as from a-c."""
    scene = sequence_scene(seed, n_cameras=3, outliers=0.03, n_points=600)
    full = triplet_inputs(sequence_from_scene(scene))[0]
    chained = TripletInput(full.images, full.cameras, full.keypoints, full.pair_ab, None, full.pair_bc)
    truth = truth_in_gauge(scene, full.images)
    errors = {}
    for name, t in (("ac", full), ("bc", chained)):
        model = orient_triplet(t, OPTIONS)
        assert model.success, model.reason
        assert model.report["camera_c_from"] == ("pair (0, 2)" if name == "ac" else "pair (1, 2) chained to (0, 1)")
        poses = model.block.poses
        errors[name] = max(np.linalg.norm(p.center - q.center) for p, q in zip(poses, truth))
        assert abs(model.baseline_ratio / np.linalg.norm(truth[2].center) - 1.0) < 0.05
        assert model.block.n_points > 200
    assert 1e-5 < errors["bc"] < 0.05  # units of the first baseline; 1 px noise
    assert errors["bc"] < 3.0 * errors["ac"] + 0.01


# --------------------------------------------------------------------------- executors


def test_orient_triplets_is_identical_for_any_executor():
    scene = sequence_scene(8, n_cameras=6, n_points=600)
    inputs = triplet_inputs(sequence_from_scene(scene))
    serial = orient_triplets(inputs, OPTIONS)
    with ThreadPoolExecutor(2) as pool:
        threaded = orient_triplets(inputs, OPTIONS, pool)
    with ThreadPoolExecutor(3) as pool:
        reversed_order = orient_triplets(inputs[::-1], OPTIONS, pool)[::-1]
    assert all(m.success for m in serial)
    for a, b, c in zip(serial, threaded, reversed_order):
        for other in (b, c):
            assert other.images == a.images and other.baseline_ratio == a.baseline_ratio
            assert np.array_equal(other.block.points, a.block.points)
            assert all(np.array_equal(p.matrix, q.matrix) for p, q in zip(other.block.poses, a.block.poses))
            assert np.array_equal(other.block.obs_keypoint, a.block.obs_keypoint)
            assert other.block.sigma0 == a.block.sigma0
    # another base seed draws other RANSAC samples: the same solution, not the same bits
    other_seed = orient_triplets(inputs[:1], TripletOptions(two_view=OPTIONS.two_view, max_reproj_px=4.0, seed=1))[0]
    assert other_seed.report["pair_ab"]["two_view"]["trials"] != serial[0].report["pair_ab"]["two_view"]["trials"] \
        or not np.array_equal(other_seed.block.points, serial[0].block.points)
    assert rotation_angle_deg(other_seed.block.poses[2].rotation, serial[0].block.poses[2].rotation) < 0.01


# --------------------------------------------------------------------------- inputs


def pair_matches_of(scene, i: int, j: int, rng: np.random.Generator, lsm_sigma: float) -> PairMatches:
    """PairMatches as match_pair gives them: image 1 at Förstner points (level 0, index = point id),
    image 2 at LSM positions (the observation plus a deviation of ``lsm_sigma`` px), inliers only."""
    ids = np.flatnonzero(scene.visible[:, i] & scene.visible[:, j])
    x1 = scene.observations[ids, i]
    x2 = scene.observations[ids, j] + rng.normal(0.0, lsm_sigma, (len(ids), 2))
    tv = estimate_two_view(x1, x2, scene.camera, scene.camera, TwoViewOptions(max_error_px=0.5), rng)
    inl = tv.inlier_mask
    n = int(inl.sum())
    cov = np.broadcast_to(np.eye(2) * 0.1**2, (n, 2, 2)).copy()
    return PairMatches(x1[inl], x2[inl], cov, np.full(n, 0.9), np.full(n, 0.1), ids[inl], ids[inl], np.zeros(n, np.intp),
                       tv, {"matches": n})


def test_from_pair_matches_merges_keypoints_by_position():
    rng = np.random.default_rng(3)
    scene = sequence_scene(9, n_cameras=3, n_points=500, noise=0.1, outliers=0.0)
    matches = {(i, j): pair_matches_of(scene, i, j, rng, 0.02) for i, j in ((0, 1), (0, 2), (1, 2))}
    seq = from_pair_matches(matches, [scene.camera] * 3, tolerance_px=0.5)
    # image 1 is image 2 of (0, 1) and image 1 of (1, 2): the same points are the same keypoints
    p01, p12 = seq.pair(0, 1), seq.pair(1, 2)
    point_of_01 = dict(zip(matches[(0, 1)].index2.tolist(), p01.k_j.tolist()))
    point_of_12 = dict(zip(matches[(1, 2)].index1.tolist(), p12.k_i.tolist()))
    both = sorted(set(point_of_01) & set(point_of_12))
    assert len(both) > 200
    assert all(point_of_01[p] == point_of_12[p] for p in both)
    assert len(seq.keypoints[1]) == len(set(point_of_01) | set(point_of_12))
    # a keypoint of image 1 role keeps its Förstner position, and has no covariance of its own
    k = point_of_12[both[0]]
    assert np.array_equal(seq.keypoints[1].xy[k], scene.observations[both[0], 1])
    assert np.isnan(seq.keypoints[1].cov[k]).all()
    assert np.allclose(seq.keypoints[2].cov[~np.isnan(seq.keypoints[2].cov).any(axis=(1, 2))], 0.01 * np.eye(2))
    # a tolerance below the LSM deviations keeps them apart
    apart = from_pair_matches(matches, [scene.camera] * 3, tolerance_px=1e-4)
    assert len(apart.keypoints[1]) > len(seq.keypoints[1]) + 200
    # the triplet is oriented with the pairs' own orientations and the LSM covariances as weights
    model = orient_triplet(triplet_inputs(seq)[0], TripletOptions(max_reproj_px=1.0))
    assert model.success, model.reason
    assert model.report["pair_ab"]["given"] and model.block.obs_cov is not None
    assert 0.7 < model.block.sigma0 < 1.4
    truth = truth_in_gauge(scene, (0, 1, 2))
    assert 1e-5 < rotation_angle_deg(model.block.poses[2].rotation, truth[2].rotation) < 0.05


def test_invalid_inputs_raise_value_errors():
    k = np.arange(3)
    x = np.zeros((3, 2))
    with pytest.raises(ValueError, match="j: must be greater than i"):
        PairCorrespondences(2, 2, k, k, x, x)
    with pytest.raises(ValueError, match="mismatched lengths"):
        PairCorrespondences(0, 1, k, k[:2], x, x)
    with pytest.raises(ValueError, match="k_j: indices must be >= 0"):
        PairCorrespondences(0, 1, k, -k - 1, x, x)
    with pytest.raises(ValueError, match="cov_j: expected shape"):
        PairCorrespondences(0, 1, k, k, x, x, cov_j=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="not symmetric positive definite"):
        Keypoints(x, cov=np.zeros((3, 2, 2)))
    scene = sequence_scene(1, n_cameras=3, n_points=100, outliers=0.0)
    seq = sequence_from_scene(scene)
    with pytest.raises(ValueError, match="refers to keypoint"):
        SequenceMatches(seq.cameras, seq.keypoints,
                        {(0, 1): PairCorrespondences(0, 1, [0], [10_000], [[0.0, 0.0]], [[0.0, 0.0]])})
    with pytest.raises(ValueError, match="differs from the pair's images"):
        SequenceMatches(seq.cameras, seq.keypoints, {(0, 2): seq.pair(0, 1)})
    t = triplet_inputs(seq)[0]
    with pytest.raises(ValueError, match="three increasing indices"):
        TripletInput((0, 2, 1), t.cameras, t.keypoints, None, None)
    with pytest.raises(ValueError, match="pair_ac: expected the PairCorrespondences of images"):
        TripletInput(t.images, t.cameras, t.keypoints, t.pair_ab, t.pair_ab)
    with pytest.raises(ValueError, match="max_reproj_px"):
        TripletOptions(max_reproj_px=0.0)


# --------------------------------------------------------------------------- tracks


def test_triplet_tracks_are_confirmed_completed_and_contradicted_by_the_third_pair():
    # a -> b and a -> c: a0 in both (confirmed), a1 in both (contradicted: b-c maps b11 to c99),
    # a2 only in a-b (completed by b-c), a3 only in a-c (completed), a4 only in a-b with a
    # completion reusing c20 of a0's track (dropped), a5 only in a-b (no completion: two views)
    ab = np.array([[0, 10], [1, 11], [2, 12], [4, 14], [5, 15]])
    ac = np.array([[0, 20], [1, 21], [3, 23]])
    bc = np.array([[10, 20], [11, 99], [12, 22], [13, 23], [14, 24]])
    bc_reuse = np.vstack([bc[:4], [[14, 20]]])
    tracks = triplet_tracks(ab, ac, bc)
    assert tracks.keypoints.tolist() == [[0, 10, 20], [2, 12, 22], [3, 13, 23], [4, 14, 24]]
    assert tracks.direct.tolist() == [True, False, False, False]
    assert tracks.counts["conflicts"] == 1 and tracks.counts["confirmed_by_bc"] == 1 and tracks.counts["via_bc"] == 3
    assert tracks.counts["two_view"] == 1
    reuse = triplet_tracks(ab, ac, bc_reuse)
    assert reuse.keypoints.tolist() == [[0, 10, 20], [2, 12, 22], [3, 13, 23]]
    assert reuse.counts["ambiguous"] == 1 and reuse.counts["two_view"] == 1
    without = triplet_tracks(ab, ac, None)
    assert without.keypoints.tolist() == [[0, 10, 20], [1, 11, 21]] and without.direct.all()
    assert without.counts["two_view"] == 4


def test_one_to_one_drops_keypoints_matched_twice():
    k_i = np.array([0, 1, 1, 2, 3])
    k_j = np.array([5, 6, 7, 8, 8])
    assert one_to_one(k_i, k_j).tolist() == [True, False, False, False, False]


# --------------------------------------------------------------------------- forward motion


def forward_scene(seed: int, n_cameras: int = 4):
    """Driving-like forward motion: points 15 to 80 baselines ahead, most seen under less than 1 deg."""
    return make_scene(SceneOptions(n_cameras=n_cameras, n_points=400, layout="sequence", motion="forward",
                                   noise_px=0.2, outlier_fraction=0.02, depth=(15.0, 80.0)), seed)


def test_forward_motion_triplets_get_their_scale_from_small_angles():
    for seed in range(2):
        scene = forward_scene(seed)
        for t in triplet_inputs(sequence_from_scene(scene)):
            model = orient_triplet(t)
            assert model.success, model.reason
            stats = model.report["baseline_ratio"]
            # the common points are seen under a third of a degree in the pair a-b ...
            assert 0.2 < stats["angle_ab_median_deg"] < 0.6
            assert stats["inliers"] > 200
            truth = truth_in_gauge(scene, t.images)
            true_ratio = np.linalg.norm(truth[2].center)
            # ... and still give the scale to a few tenths of a percent
            assert 1e-6 < abs(model.baseline_ratio / true_ratio - 1.0) < 0.006
            for k in (1, 2):
                assert 1e-5 < np.linalg.norm(model.block.poses[k].center - truth[k].center) < 0.01
            # a gate of 1 deg in both pairs (the former rule) leaves too few points for the scale
            gated = orient_triplet(t, TripletOptions(scale_min_angle_deg=1.0))
            assert not gated.success and gated.reason.startswith("too few common points")


def test_scale_estimate_rejects_wrong_ratios_and_weights_by_precision():
    from sfm.orientation.triplets import estimate_scale

    rng = np.random.default_rng(11)
    scene = forward_scene(5, n_cameras=3)
    ids = np.flatnonzero(scene.visible.all(axis=1))
    truth = truth_in_gauge(scene, (0, 1, 2))
    true_ratio = np.linalg.norm(truth[2].center)
    xy = scene.observations_true[ids].copy()
    xy += rng.normal(0.0, 0.1, xy.shape)
    # a quarter of the points moved 3 to 10 px along their epipolar lines in c: wrong distances, no epipolar error
    wrong = rng.choice(len(ids), len(ids) // 4, replace=False)
    xy[wrong, 2] = shift_along_epipolar_lines(scene, 0, 2, ids[wrong], rng, (3.0, 10.0), xy[wrong])
    xn = [scene.camera.cam_from_img(xy[:, v]) for v in range(3)]
    b_from_a = Rigid3(truth[1].rotation, truth[1].translation)
    c_dir = Rigid3(truth[2].rotation, truth[2].translation / np.linalg.norm(truth[2].translation))
    est = estimate_scale(xn[0], xn[1], xn[2], b_from_a, c_dir, min_angle_deg=0.1)
    assert abs(est.ratio / true_ratio - 1.0) < 0.002
    good = np.ones(len(ids), bool)
    good[wrong] = False
    assert est.inlier[good & est.usable].mean() > 0.95
    assert est.inlier[~good & est.usable].mean() < 0.3
    # the unweighted median of all ratios is pulled by the wrong ones, the estimate is not
    assert abs(est.report["estimate"] / true_ratio - 1.0) < abs(est.report["median"] / true_ratio - 1.0)
    # its standard error follows the 0.1 px noise (focal length 1000 px)
    assert 1e-5 < est.report["relative_std"] < 2e-3
    assert 5e-5 < est.report["ray_noise_rad"] < 5e-4
