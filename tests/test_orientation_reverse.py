"""Pairs matched the other way round (sfm.orientation.inputs.from_pair_matches(reverse=...)), the
chained triplets they serve (sfm.orientation.triplets) and the choice of those pairs
(sfm.reconstruct.reverse_pairs), on synthetic scenes."""

from __future__ import annotations

import numpy as np
import pytest

from matching.pairs import PairMatches
from sfm.geometry.rigid import Rigid3, rotation_angle_deg
from sfm.geometry.two_view import TwoViewOptions, TwoViewResult, estimate_two_view
from sfm.orientation import TripletOptions, from_pair_matches, orient_triplet, triplet_inputs
from sfm.reconstruct import chain_points, reverse_pairs
from sfm.synthetic import SceneOptions, make_scene

#: LSM positions of image 2 deviate this much (px) from the true projections.
LSM_SIGMA = 0.1


def scene_of_three(seed: int = 4):
    return make_scene(SceneOptions(n_cameras=3, n_points=600, layout="sequence", noise_px=0.0, outlier_fraction=0.0),
                      seed)


def detections(scene, rng: np.random.Generator) -> list[np.ndarray]:
    """The points each image "detects" as Förstner points: the points visible in image 0 alternate
    between image 0 and image 1 (no corner found in both), image 2 detects all it sees."""
    n = len(scene.visible)
    owner = rng.permutation(n) % 2
    return [np.flatnonzero(scene.visible[:, 0] & (owner == 0)), np.flatnonzero(scene.visible[:, 1] & (owner == 1)),
            np.flatnonzero(scene.visible[:, 2])]


def pair_matches(scene, first: int, second: int, detected: np.ndarray, rng: np.random.Generator) -> PairMatches:
    """PairMatches as match_pair gives them with image ``first`` as image 1: its detected points
    (level 0, index = point id) at their projections, image ``second`` at LSM positions."""
    ids = detected[scene.visible[detected, second]]
    x1 = scene.observations[ids, first]
    x2 = scene.observations[ids, second] + rng.normal(0.0, LSM_SIGMA, (len(ids), 2))
    tv = estimate_two_view(x1, x2, scene.camera, scene.camera, TwoViewOptions(max_error_px=0.5), rng)
    inl = tv.inlier_mask
    n = int(inl.sum())
    cov = np.broadcast_to(np.eye(2) * LSM_SIGMA**2, (n, 2, 2)).copy()
    return PairMatches(x1[inl], x2[inl], cov, np.full(n, 0.9), np.full(n, LSM_SIGMA), ids[inl], ids[inl],
                       np.zeros(n, np.intp), tv, {"matches": n})


@pytest.fixture(scope="module")
def chained_case():
    rng = np.random.default_rng(11)
    scene = scene_of_three()
    found = detections(scene, rng)
    matches = {(0, 1): pair_matches(scene, 0, 1, found[0], rng), (1, 2): pair_matches(scene, 1, 2, found[1], rng),
               (0, 2): PairMatches.failed({}, "wide baseline")}
    reverse = {(0, 1): pair_matches(scene, 1, 0, found[1], rng)}
    return scene, matches, reverse


def test_reverse_matches_join_the_pair_with_the_keypoints_of_both_roles(chained_case):
    scene, matches, reverse = chained_case
    plain = from_pair_matches(matches, [scene.camera] * 3)
    both = from_pair_matches(matches, [scene.camera] * 3, reverse=reverse)
    forward, back = matches[(0, 1)], reverse[(0, 1)]
    p01 = both.pair(0, 1)
    assert len(plain.pair(0, 1)) == len(forward)
    assert len(p01) == len(forward) + len(back)  # no point is matched both ways here
    # the forward correspondences first, as they were; then the reverse ones, swapped
    np.testing.assert_array_equal(p01.x_i[:len(forward)], forward.x1)
    np.testing.assert_array_equal(p01.x_i[len(forward):], back.x2)
    np.testing.assert_array_equal(p01.x_j[len(forward):], back.x1)
    assert p01.two_view is forward.two_view
    # image 1's Förstner points of the reverse pair are the keypoints of the pair (1, 2) it is image 1 of
    k_rev = dict(zip(back.index1.tolist(), p01.k_j[len(forward):].tolist()))
    k_12 = dict(zip(matches[(1, 2)].index1.tolist(), both.pair(1, 2).k_i.tolist()))
    shared = sorted(set(k_rev) & set(k_12))
    assert len(shared) >= 0.8 * len(k_rev) and all(k_rev[p] == k_12[p] for p in shared)
    assert np.array_equal(both.keypoints[1].xy[k_12[shared[0]]], scene.observations[shared[0], 1])
    # without the reverse pair image 1 has no keypoint in both pairs
    assert not set(plain.pair(0, 1).k_j.tolist()) & set(plain.pair(1, 2).k_i.tolist())


def test_a_point_matched_both_ways_is_kept_once():
    rng = np.random.default_rng(2)
    scene = scene_of_three(6)
    everything = np.flatnonzero(scene.visible[:, 0] & scene.visible[:, 1])
    forward = pair_matches(scene, 0, 1, everything[::2], rng)
    back = pair_matches(scene, 1, 0, everything[::2][: len(everything) // 4], rng)
    seq = from_pair_matches({(0, 1): forward}, [scene.camera] * 3, tolerance_px=0.5, reverse={(0, 1): back})
    # the reverse template centres are the projections, the forward LSM positions lie within 0.5 px of
    # most of them: those points are the forward correspondences already
    pair = seq.pair(0, 1)
    added = len(pair) - len(forward)
    assert 0 <= added <= 0.05 * len(back)
    # what is added shares no keypoint with the forward correspondences nor with itself
    n = len(forward)
    for k in (pair.k_i, pair.k_j):
        assert not set(k[n:].tolist()) & set(k[:n].tolist()) and len(np.unique(k[n:])) == added
    # a reverse pair of other points than the forward one's adds them all
    other = pair_matches(scene, 1, 0, everything[1::2], rng)
    more = from_pair_matches({(0, 1): forward}, [scene.camera] * 3, reverse={(0, 1): other}).pair(0, 1)
    assert len(other) >= 100 and n + 0.97 * len(other) <= len(more) <= n + len(other)  # (a few lie within 0.5 px)


def test_a_reverse_pair_alone_gets_the_inverse_orientation(chained_case):
    scene, matches, reverse = chained_case
    seq = from_pair_matches({(1, 2): matches[(1, 2)]}, [scene.camera] * 3, reverse=reverse)
    pair, back = seq.pair(0, 1), reverse[(0, 1)]
    assert len(pair) == len(back)
    np.testing.assert_array_equal(pair.x_i, back.x2)
    truth = scene.cams_from_world[1] * scene.cams_from_world[0].inverse()
    pose = pair.two_view.cam2_from_cam1
    assert 1e-6 < rotation_angle_deg(pose.rotation, truth.rotation) < 0.05
    direction = truth.translation / np.linalg.norm(truth.translation)
    assert 0.9999 < float(pose.translation @ direction) < 1.0 + 1e-12
    np.testing.assert_allclose(pair.two_view.E, back.two_view.E.T)


def test_the_chained_triplet_finds_its_common_points_through_the_reverse_pair(chained_case):
    scene, matches, reverse = chained_case
    options = TripletOptions(max_reproj_px=1.0)
    plain = orient_triplet(triplet_inputs(from_pair_matches(matches, [scene.camera] * 3))[0], options)
    assert not plain.success and "too few common points: 0" in plain.report["failed_via_bc"]
    model = orient_triplet(triplet_inputs(from_pair_matches(matches, [scene.camera] * 3, reverse=reverse))[0], options)
    assert model.success, model.reason
    assert model.report["camera_c_from"] == "pair (1, 2) chained to (0, 1)"
    assert 100 <= model.report["tracks"]["direct"] <= len(reverse[(0, 1)])
    first = scene.cams_from_world[0].inverse()
    truth = [scene.cams_from_world[v] * first for v in range(3)]
    unit = np.linalg.norm(truth[1].center)
    for k in (1, 2):
        assert 1e-6 < rotation_angle_deg(model.block.poses[k].rotation, truth[k].rotation) < 0.05
        err = np.linalg.norm(model.block.poses[k].center - truth[k].center / unit)
        assert 1e-7 < err < 0.01


def _oriented(n: int, x1: np.ndarray | None = None, x2: np.ndarray | None = None) -> PairMatches:
    """An oriented PairMatches of ``n`` matches (at random pixels unless given)."""
    pose = Rigid3(np.eye(3), np.array([1.0, 0.0, 0.0]))
    tv = TwoViewResult(True, "essential", cam2_from_cam1=pose, essential_pose=pose, inlier_mask=np.ones(n, bool))
    rng = np.random.default_rng(n)
    x1 = rng.uniform(0, 600, (n, 2)) if x1 is None else x1
    x2 = rng.uniform(0, 600, (n, 2)) if x2 is None else x2
    return PairMatches(x1, x2, np.broadcast_to(np.eye(2), (n, 2, 2)).copy(), np.ones(n), np.ones(n),
                       np.arange(n), np.arange(n), np.zeros(n, np.intp), tv, {})


def test_the_common_points_of_a_chain_by_snapping():
    rng = np.random.default_rng(0)
    b = rng.uniform(0, 600, (100, 2))  # points of image b
    ab = _oriented(100, x2=b + rng.normal(0, 0.3, (100, 2)))  # (a, b): LSM positions near them
    bc = _oriented(60, x1=b[40:])  # (b, c): Förstner points of b, 60 of the 100
    assert 55 <= chain_points(ab, bc, 1.5) <= 60
    assert 0 <= chain_points(ab, bc, 0.05) <= 5
    far = _oriented(60, x1=b[40:] + 1000.0)  # other points of b
    assert chain_points(ab, far, 1.5) == 0 and chain_points(ab, PairMatches.failed({}, "x"), 1.5) == 0


def test_the_pairs_to_match_the_other_way_round():
    failed = PairMatches.failed({}, "no orientation")
    matches = {(0, 1): _oriented(80), (1, 2): _oriented(60), (0, 2): failed,  # chained: (0, 1) reversed
               (2, 3): _oriented(70), (1, 3): _oriented(49),  # weak (1, 3): (1, 2) reversed
               (3, 4): _oriented(4), (2, 4): failed,  # (2, 3) reversed; (3, 4) too few to seed
               (4, 5): _oriented(90), (3, 5): _oriented(300),  # (3, 4) has too few matches to seed
               (5, 6): failed, (4, 6): failed}  # (4, 5) reversed? no: (5, 6) has no matches
    assert reverse_pairs(matches, 7, 50) == [(0, 1), (1, 2), (2, 3)]
    assert reverse_pairs(matches, 7, 1) == [(0, 1), (2, 3)]
    assert reverse_pairs(matches, 7, 301) == [(0, 1), (1, 2), (2, 3)]
    assert reverse_pairs({(0, 1): _oriented(80), (1, 2): _oriented(80)}, 3, 50) == [(0, 1)]  # (0, 2) not matched
    # a chain that finds enough common points by snapping needs no reverse pair: 25 >= 2 x 10 where
    # (0, 2) failed, not 2 x 20 where it is weak
    b = np.random.default_rng(1).uniform(0, 600, (25, 2))
    chain = {(0, 1): _oriented(80, x2=np.vstack([b, np.full((55, 2), -50.0)])), (1, 2): _oriented(25, x1=b)}
    assert reverse_pairs({**chain, (0, 2): failed}, 3, 50) == []
    assert reverse_pairs({**chain, (0, 2): _oriented(30)}, 3, 50) == [(0, 1)]
    assert reverse_pairs({**chain, (0, 2): _oriented(30)}, 3, 50, margin=1.0) == []
    assert reverse_pairs({**chain, (0, 2): failed}, 3, 50, TripletOptions(chain_min_points=13)) == [(0, 1)]


def test_reverse_below_is_validated():
    from sfm.reconstruct import ReconstructOptions

    assert ReconstructOptions(reverse_below=0).reverse_below == 0
    with pytest.raises(ValueError, match="reverse_below"):
        ReconstructOptions(reverse_below=-1)
    with pytest.raises(ValueError, match="reverse_margin"):
        ReconstructOptions(reverse_margin=-0.5)
