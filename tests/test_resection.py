"""Adding a left-out image to an oriented block by resection (sfm.orientation.resection)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from matching.correlation import local_affine
from sfm.estimators.absolute_pose import AbsolutePoseOptions
from sfm.geometry.rigid import rotation_angle_deg
from sfm.geometry.two_view import TwoViewOptions
from sfm.orientation import (
    PairCorrespondences,
    SequenceMatches,
    SequenceOptions,
    TripletOptions,
    adjust_block,
    densify_block,
    orient_sequence,
    sequence_from_scene,
)
from sfm.orientation.block import make_block, normalize_gauge
from matching.pairs import PairMatches
from sfm.orientation.resection import ResectionOptions, image_links, resect_image, with_pair_matches
from sfm.orientation.tracks import node_keys
from sfm.synthetic import SceneOptions, make_scene

OPTIONS = SequenceOptions(triplet=TripletOptions(two_view=TwoViewOptions(max_error_px=3.0), max_reproj_px=4.0))


@pytest.fixture(scope="module")
def sequence():
    # as tests/test_densify.py: 6 images along a path, 0.5 px noise, 2 % outliers, many two-view points
    scene = make_scene(SceneOptions(n_cameras=6, n_points=900, layout="sequence", noise_px=0.5,
                                    outlier_fraction=0.02, baseline=3.0), 3)
    return scene, sequence_from_scene(scene)


def block_without(scene, matches, v: int, adjusted: bool = False):
    """The scene's images but ``v`` with their true poses (in the block datum) and the points of
    all their pairs; with ``adjusted`` the robust bundle adjustment's (noisy) poses instead."""
    images = [k for k in range(scene.n_views) if k != v]
    empty = make_block(images, [scene.camera] * len(images), [scene.cams_from_world[k] for k in images],
                       np.zeros((0, 3)), [], [], [], np.zeros((0, 2)))
    block, _ = densify_block(normalize_gauge(empty)[0], matches)
    if adjusted:
        result = adjust_block(block)
        assert result.success
        block = result.block
    return block


def relative_errors(scene, block, v: int) -> tuple[float, float]:
    """Rotation (degrees) and centre error of image ``v`` relative to the first two other images of
    the block (centre in units of their baseline), against the truth: free of the datum."""
    a, b = [int(i) for i in block.images if i != v][:2]

    def relative(pose_of):
        pa, pb, pv = pose_of(a), pose_of(b), pose_of(v)
        v_from_a = pv * pa.inverse()
        return v_from_a.rotation, v_from_a.center / np.linalg.norm(pb.center - pa.center)

    R_est, c_est = relative(block.pose)
    R_true, c_true = relative(lambda i: scene.cams_from_world[i])
    return float(rotation_angle_deg(R_est, R_true)), float(np.linalg.norm(c_est - c_true))


def truth_ids(scene, block) -> np.ndarray:
    """(N,) the true point of each observation (keypoint k of image i is the k-th point visible in i)."""
    truth = np.full(block.n_observations, -1)
    for i in range(scene.n_views):
        sel = block.obs_image == i
        truth[sel] = np.flatnonzero(scene.visible[:, i])[block.obs_keypoint[sel]]
    return truth


def check_invariants(block) -> None:
    assert np.all(np.diff(block.images) > 0)
    assert len(np.unique(node_keys(block.obs_image, block.obs_keypoint))) == block.n_observations
    assert block.track_lengths().min() >= 2


@pytest.mark.parametrize("v", [3, 0, 5])
def test_resects_the_left_out_image(sequence, v):
    scene, matches = sequence
    block = block_without(scene, matches, v)
    out, report = resect_image(block, v, matches)
    assert out is not None and report["success"] and report["reason"] == ""
    assert out.images.tolist() == list(range(6))
    check_invariants(out)
    rot, centre = relative_errors(scene, out, v)
    # measured: 0.026 to 0.094 degrees, 0.0002 to 0.005 baselines (0.5 px noise)
    assert 1e-4 < rot < 0.3
    assert 1e-5 < centre < 0.03
    # the 2D-3D correspondences are v's points the block has; nearly all are inliers
    assert report["correspondences"] > 100 and report["ambiguous"] == 0
    assert 0.9 < report["inlier_ratio"] <= 1.0 and report["inliers"] == report["observations_added"]
    assert 0.5 < report["rms_px"] < 2.0  # against points triangulated from noisy pixels
    # new points: those seen by v and a single block image (two-view tracks through v)
    assert report["points_added"] > 50 and report["new_points"]["kept"] == report["points_added"]
    assert out.n_points > block.n_points + 50
    assert report["observations_after"] > 0.95 * (report["observations_added"] + report["points_added"])
    assert 0.3 < report["rms_after_px"] < 0.8 and 0.4 < out.sigma0 < 0.6
    assert report["datum_changed"] == (v == 0)
    # every point v observes is one true point
    truth = truth_ids(scene, out)
    mine = np.flatnonzero(out.obs_image == v)
    pure = [len(np.unique(truth[out.obs_point == p])) == 1 for p in out.obs_point[mine]]
    assert np.mean(pure) > 0.99
    # the input block is untouched
    assert v not in block.images


def test_resects_into_a_block_with_adjusted_poses(sequence):
    scene, matches = sequence
    block = block_without(scene, matches, 2, adjusted=True)
    out, report = resect_image(block, 2, matches)
    assert report["success"] and out is not None
    check_invariants(out)
    rot, centre = relative_errors(scene, out, 2)
    assert 1e-4 < rot < 0.3 and 1e-5 < centre < 0.03


def test_resects_the_image_the_triplets_left_out():
    """orient_sequence without the last image's pairs leaves it out; resection adds it."""
    scene = make_scene(SceneOptions(n_cameras=7, n_points=900, layout="sequence", noise_px=0.5,
                                    outlier_fraction=0.02, baseline=3.0), 3)
    matches = sequence_from_scene(scene)
    v = 6
    without = SequenceMatches(matches.cameras, matches.keypoints,
                              {k: p for k, p in matches.pairs.items() if v not in k})
    result = orient_sequence(without, OPTIONS)
    assert [b.images.tolist() for b in result.blocks] == [[0, 1, 2, 3, 4, 5]]
    assert result.report["unoriented_images"] == [v]
    block, _ = densify_block(result.blocks[0], matches)
    out, report = resect_image(block, v, matches)
    assert report["success"] and out.images.tolist() == list(range(7))
    check_invariants(out)
    rot, centre = relative_errors(scene, out, v)
    # measured 0.044 degrees, 0.016 baselines (the block's own error included: the end of the path)
    assert 1e-4 < rot < 0.3 and 1e-4 < centre < 0.05
    assert report["pairs"] == {"4": report["pairs"]["4"], "5": report["pairs"]["5"]}


def _with_keypoints_of_v(matches, v, remap):
    """The matches with ``v``'s keypoint ids in its pairs replaced by ``remap(pair, k_v)``."""
    pairs = {}
    for (i, j), pair in matches.pairs.items():
        if v == j:
            k = remap(pair, pair.k_j)
            pair = PairCorrespondences(i, j, pair.k_i, k, pair.x_i, matches.keypoints[v].xy[k])
        elif v == i:
            k = remap(pair, pair.k_i)
            pair = PairCorrespondences(i, j, k, pair.k_j, matches.keypoints[v].xy[k], pair.x_j)
        pairs[(i, j)] = pair
    return SequenceMatches(matches.cameras, matches.keypoints, pairs)


def test_wrong_correspondences_fail_cleanly(sequence):
    scene, matches = sequence
    v = 3
    block = block_without(scene, matches, v)
    n_kp = len(matches.keypoints[v])
    perm = np.random.default_rng(0).permutation(n_kp)  # every keypoint of v stands for another
    wrong = _with_keypoints_of_v(matches, v, lambda pair, k: perm[k])
    out, report = resect_image(block, v, wrong)
    assert out is None and not report["success"]
    assert report["reason"].startswith(("absolute pose: no consensus", "too few inliers", "inlier ratio"))
    assert report["correspondences"] > 100 and report["inliers"] < 20


def test_ambiguous_links_are_dropped(sequence):
    scene, matches = sequence
    v = 3

    def shifted(pair, k):  # in the pair (2, 3) the first 20 keypoints of v are cycled
        if pair.images != (2, 3):
            return k
        k = k.copy()
        k[:20] = np.roll(k[:20], 1)
        return k

    block = block_without(scene, matches, v)
    out, report = resect_image(block, v, _with_keypoints_of_v(matches, v, shifted))
    assert report["success"] and report["ambiguous"] >= 10
    rot, centre = relative_errors(scene, out, v)
    assert rot < 0.3 and centre < 0.03


def test_pixels_are_carried_from_the_block_observations(sequence):
    scene, matches = sequence
    v = 3
    block = block_without(scene, matches, v)
    links = image_links(block, v, matches)
    d = np.array([0.3, -0.2])
    moved = image_links(replace(block, obs_pixel=block.obs_pixel + d), v, matches)
    seen = links.point >= 0
    assert seen.sum() > 100 and np.array_equal(links.point, moved.point)
    assert np.allclose(moved.x_u[seen], links.x_u[seen] + d)
    assert np.allclose(moved.x_v[~seen], links.x_v[~seen])  # keypoints the block does not observe
    # v's pixel moves by the pair's local affine map of the shift (here the pair (2, 3))
    pair = matches.pair(2, 3)
    A = local_affine(pair.x_i, pair.x_j, 8)
    rows = np.flatnonzero(links.u == 2)
    assert np.array_equal(links.k_u[rows], pair.k_i) and seen[rows].sum() > 100
    rows = rows[seen[rows]]
    assert np.allclose(moved.x_v[rows] - links.x_v[rows], A[seen[links.u == 2]] @ d, atol=1e-12)


def test_missing_or_too_few_correspondences(sequence):
    scene, matches = sequence
    v = 5
    block = block_without(scene, matches, v)
    alone = SequenceMatches(matches.cameras, matches.keypoints, {k: p for k, p in matches.pairs.items() if v not in k})
    out, report = resect_image(block, v, alone)
    assert out is None and report["reason"].startswith("no correspondences")
    few = {k: (p if v not in k else PairCorrespondences(p.i, p.j, p.k_i[:8], p.k_j[:8], p.x_i[:8], p.x_j[:8]))
           for k, p in matches.pairs.items()}
    out, report = resect_image(block, v, SequenceMatches(matches.cameras, matches.keypoints, few))
    assert out is None and report["reason"].startswith("too few 2D-3D correspondences")
    strict = ResectionOptions(min_inliers=10_000)
    out, report = resect_image(block, v, matches, options=strict)
    assert out is None and report["reason"].startswith("too few 2D-3D correspondences")


def test_same_seed_same_block(sequence):
    scene, matches = sequence
    block = block_without(scene, matches, 4)
    a, ra = resect_image(block, 4, matches)
    b, rb = resect_image(block, 4, matches)
    assert np.array_equal(a.points, b.points) and all(np.array_equal(p.matrix, q.matrix)
                                                      for p, q in zip(a.poses, b.poses))
    assert ra["trials"] == rb["trials"]


def test_arguments_and_options_are_checked(sequence):
    scene, matches = sequence
    block = block_without(scene, matches, 3)
    with pytest.raises(ValueError, match="v: image 2 is already"):
        resect_image(block, 2, matches)
    with pytest.raises(ValueError, match="v:"):
        resect_image(block, 6, matches)
    with pytest.raises(ValueError, match="cameras"):
        resect_image(block, 3, matches, cameras=matches.cameras[:3])
    with pytest.raises(ValueError, match="matches"):
        resect_image(block, 3, {})
    for kw, name in [({"min_inliers": 3}, "min_inliers"), ({"min_inlier_ratio": 1.5}, "min_inlier_ratio"),
                     ({"max_reproj_px": 0.0}, "max_reproj_px"), ({"rounds": 0}, "rounds"),
                     ({"pose": TwoViewOptions()}, "pose"), ({"affine_neighbours": 2}, "affine_neighbours")]:
        with pytest.raises(ValueError, match=name):
            ResectionOptions(**kw)
    # the pose's own threshold is used
    out, report = resect_image(block, 3, matches, options=ResectionOptions(pose=AbsolutePoseOptions(max_error_px=0.05)))
    assert out is None and report["inliers"] < 20


def pair_matches(scene, u: int, v: int, rng) -> PairMatches:
    """What match_pair gives for ``u`` (image 1) and ``v``: u's pixels as they are, v's with
    0.05 px of LSM noise and a covariance of that size."""
    ids = np.flatnonzero(scene.visible[:, u] & scene.visible[:, v])
    x1, x2 = scene.observations[ids, u], scene.observations[ids, v] + rng.normal(0, 0.05, (len(ids), 2))
    n = len(ids)
    cov = np.tile(0.05**2 * np.eye(2), (n, 1, 1))
    return PairMatches(x1, x2, cov, np.ones(n), np.full(n, 0.05), np.arange(n), np.arange(n), np.zeros(n, np.intp),
                       None, {})


def test_pairs_matched_for_the_resection_join_with_the_block_keypoints(sequence):
    """The image's pairs with non-neighbours, the block image as image 1 (as sfm.orientation.grow
    matches them), keyed to the keypoints the block uses; the sequence had no pair of the image."""
    scene, matches = sequence
    v = 3
    alone = SequenceMatches(matches.cameras, matches.keypoints, {k: p for k, p in matches.pairs.items() if v not in k})
    block = block_without(scene, alone, v)
    rng = np.random.default_rng(0)
    extra = [(u, pair_matches(scene, u, v, rng)) for u in (0, 1, 5)]  # image 1 before and after v
    joined = with_pair_matches(alone, v, extra)
    assert set(joined.pairs) - set(alone.pairs) == {(0, 3), (1, 3), (3, 5)}
    # the block images' points keep their keypoint ids; v's fall on its keypoints within 0.5 px
    for u, pm in extra:
        pair = joined.pair(min(u, v), max(u, v))
        k_u, k_v = (pair.k_i, pair.k_j) if u < v else (pair.k_j, pair.k_i)
        ids = np.flatnonzero(scene.visible[:, u] & scene.visible[:, v])
        assert np.array_equal(k_u, np.searchsorted(np.flatnonzero(scene.visible[:, u]), ids))
        assert np.array_equal(k_v, np.searchsorted(np.flatnonzero(scene.visible[:, v]), ids))
        assert np.allclose(pair.x_j if u < v else pair.x_i, pm.x2) and pair.cov_j is not None
    assert [len(k) for k in joined.keypoints] == [len(k) for k in alone.keypoints]
    out, report = resect_image(block, v, joined)
    assert report["success"] and report["pairs"] == {str(u): len(pm) for u, pm in extra}
    assert report["points_added"] > 0
    rot, centre = relative_errors(scene, out, v)
    assert 1e-4 < rot < 0.3 and 1e-5 < centre < 0.03
    # a pair the sequence has already: its correspondences stay, new ones join
    again = with_pair_matches(joined, v, [(1, pair_matches(scene, 1, v, rng))])
    assert len(again.pair(1, 3)) == len(joined.pair(1, 3))
    # far from every keypoint: new keypoints
    moved = pair_matches(scene, 0, v, rng)
    moved = PairMatches(moved.x1, moved.x2 + 3.0, moved.cov2, moved.ccc, moved.sigma, moved.index1, moved.index2,
                        moved.level, None, {})
    grown = with_pair_matches(alone, v, [(0, moved)])
    assert len(grown.keypoints[v]) == len(alone.keypoints[v]) + len(moved)
    with pytest.raises(ValueError, match="pairs"):
        with_pair_matches(alone, v, [(v, moved)])
    with pytest.raises(ValueError, match="PairMatches"):
        with_pair_matches(alone, v, [(0, alone.pair(0, 1))])
