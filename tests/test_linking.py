"""Hierarchical linking (sfm.orientation.linking) and whole sequences (sfm.orientation.sequence)."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np
import pytest

from sfm.geometry.rigid import Rigid3, rotation_angle_deg, so3_exp
from sfm.geometry.two_view import TwoViewOptions
from sfm.orientation import (
    AdjustOptions,
    Block,
    Keypoints,
    LinkOptions,
    PairCorrespondences,
    SequenceMatches,
    SequenceOptions,
    TripletOptions,
    link_blocks,
    link_two,
    orient_sequence,
    orient_triplets,
    sequence_from_scene,
    triplet_inputs,
)
from sfm.orientation.block import adjust_block, select_observations
from sfm.orientation.linking import LINK_ROBUST_TOLERANCE, weighted_similarity
from sfm.orientation.tracks import node_keys, shared_points
from sfm.synthetic import SceneOptions, make_scene

TRIPLET = TripletOptions(two_view=TwoViewOptions(max_error_px=3.0), max_reproj_px=4.0)
OPTIONS = SequenceOptions(triplet=TRIPLET)


def sequence_scene(seed: int, n_cameras: int, n_points: int, outliers: float = 0.03):
    return make_scene(SceneOptions(n_cameras=n_cameras, n_points=n_points, layout="sequence", noise_px=1.0,
                                   outlier_fraction=outliers), seed)


def aligned_errors(block: Block, scene) -> tuple[np.ndarray, np.ndarray, float]:
    """Rotation errors (deg) and centre errors (true units) of a block after a similarity alignment.

    The rotation is the chordal mean of ``R_true^T R_model`` over the images, scale and
    translation the least-squares fit of the centres given it (robust to a nearly straight path).
    """
    true = [scene.cams_from_world[v] for v in block.images]
    M = sum(t.rotation.T @ p.rotation for t, p in zip(true, block.poses))
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt  # true_world_from_model_world
    cm = block.centers() @ R.T
    ct = np.array([t.center for t in true])
    a, b = cm - cm.mean(axis=0), ct - ct.mean(axis=0)
    s = float(np.sum(a * b) / np.sum(a * a))
    centre = np.linalg.norm(s * a - b, axis=1)
    rot = np.array([rotation_angle_deg(p.rotation @ R.T, t.rotation) for p, t in zip(block.poses, true)])
    return rot, centre, s


def point_ids(scene, block: Block) -> np.ndarray:
    """(N,) true point of each observation of a block (keypoint k of image v = k-th point visible in v)."""
    out = np.empty(block.n_observations, np.int64)
    for v in block.images:
        sel = block.obs_image == v
        out[sel] = np.flatnonzero(scene.visible[:, v])[block.obs_keypoint[sel]]
    return out


# --------------------------------------------------------------------------- whole sequences


@pytest.fixture(scope="module")
def ten():
    scene = sequence_scene(2, 10, 1000)
    return scene, orient_sequence(sequence_from_scene(scene), OPTIONS)


def test_ten_images_link_into_one_block_close_to_the_truth(ten):
    scene, result = ten
    assert len(result.blocks) == 1
    block = result.blocks[0]
    assert block.images.tolist() == list(range(10))
    assert result.report["unoriented_images"] == [] and result.report["boundaries"] == []
    rot, centre, _ = aligned_errors(block, scene)
    assert 1e-4 < rot.max() < 0.2
    assert 1e-4 < centre.max() < 0.01  # baseline 1
    # datum: camera 0 at the identity, unit baseline 0-1
    assert np.allclose(block.poses[0].rotation, np.eye(3)) and np.allclose(block.poses[0].translation, 0.0)
    assert abs(np.linalg.norm(block.poses[1].center) - 1.0) < 1e-12
    assert 0.85 < block.sigma0 < 1.1
    # hierarchy: 8 triplets -> 4 quadruples -> 2 sextuples (0..5, 4..9) -> 1
    levels = [link["level"] for link in result.report["links"]]
    assert levels == [1, 1, 1, 1, 2, 2, 3] and all(link["success"] for link in result.report["links"])
    assert [link["images_a"] for link in result.report["links"] if link["level"] == 3] == [[0, 1, 2, 3, 4, 5]]
    assert json.loads(json.dumps(result.report)) == result.report
    assert json.loads(json.dumps(block.report))["kind"] == "linked"


def test_linked_points_are_true_tracks(ten):
    scene, result = ten
    block = result.blocks[0]
    ids = point_ids(scene, block)
    first = np.full(block.n_points, -1)
    first[block.obs_point[::-1]] = ids[::-1]
    pure = np.bincount(block.obs_point, weights=(ids == first[block.obs_point]), minlength=block.n_points)
    assert (pure == block.track_lengths()).mean() > 0.995
    # common points were merged into long tracks; a true point is split only where an outlier
    # removed its observations from the common images of a link
    assert 4.0 < block.track_lengths().mean() < 10.0
    _, counts = np.unique(first, return_counts=True)
    assert (counts == 1).mean() > 0.9 and counts.max() <= 3
    # 3-D points within the noise after the alignment of the cameras
    _, _, s = aligned_errors(block, scene)
    true = scene.cams_from_world
    first_cam = true[0]
    X_true = first_cam.apply(scene.points3D[first])  # true points in camera 0's frame
    X_model = block.points * np.linalg.norm(true[1].center - true[0].center)
    err = np.linalg.norm(X_model - X_true, axis=1) / np.linalg.norm(X_true, axis=1)
    assert 1e-5 < np.median(err) < 0.01


def test_a_broken_triplet_splits_the_sequence_into_two_blocks_and_says_why():
    scene = sequence_scene(2, 8, 800)
    matches = sequence_from_scene(scene)
    k = 3
    pair = matches.pair(k, k + 2)
    rng = np.random.default_rng(0)
    random_kp = rng.permutation(len(matches.keypoints[k + 2]))[: len(pair)]
    broken = PairCorrespondences(k, k + 2, pair.k_i, random_kp, pair.x_i, matches.keypoints[k + 2].xy[random_kp])
    result = orient_sequence(SequenceMatches(matches.cameras, matches.keypoints, {**matches.pairs, (k, k + 2): broken}),
                             OPTIONS)
    models = result.report["models"]
    assert [m["success"] for m in models] == [i != k for i in range(6)]
    assert models[k]["reason"].startswith("too few common points") or models[k]["reason"].startswith(f"pair ({k}, {k + 2})")
    assert [b.images.tolist() for b in result.blocks] == [[0, 1, 2, 3, 4], [4, 5, 6, 7]]
    assert result.report["boundaries"] == [{"images_a": [0, 1, 2, 3, 4], "images_b": [4, 5, 6, 7],
                                            "reason": "1 common image(s), need 2"}]
    for block in result.blocks:
        rot, centre, _ = aligned_errors(block, scene)
        assert rot.max() < 0.2 and centre.max() < 0.01


def test_a_failed_link_leaves_separate_models_and_says_why():
    scene = sequence_scene(2, 8, 800)
    matches = sequence_from_scene(scene)
    # images 3 and 4 get each keypoint twice; the pairs of images up to 2 use the first copy, the
    # pairs among 3, 4, 5, 6 the second: the triplets (2, 3, 4) and (3, 4, 5) then share two
    # images but no point, so their link fails while both are oriented
    keypoints = list(matches.keypoints)
    size = {v: len(keypoints[v]) for v in (3, 4)}
    for v in (3, 4):
        keypoints[v] = Keypoints(np.vstack([keypoints[v].xy, keypoints[v].xy]))
    pairs = {}
    for (i, j), pair in matches.pairs.items():
        k_i, k_j = pair.k_i, pair.k_j
        if i in (3, 4):
            k_i = k_i + size[i]
            if j in (3, 4):
                k_j = k_j + size[j]
        pairs[(i, j)] = PairCorrespondences(i, j, k_i, k_j, pair.x_i, pair.x_j)
    result = orient_sequence(SequenceMatches(matches.cameras, tuple(keypoints), pairs), OPTIONS)
    assert all(m["success"] for m in result.report["models"])
    failed = [link for link in result.report["links"] if not link["success"]]
    assert [(f["images_a"], f["images_b"]) for f in failed] == [([2, 3, 4], [3, 4, 5])]
    assert failed[0]["reason"] == "too few common points: 0, need 10"
    # the sequence goes on as two models, each linked as far as it can be
    assert [b.images.tolist() for b in result.blocks] == [[0, 1, 2, 3, 4], [3, 4, 5, 6, 7]]
    assert result.report["boundaries"] == [{"images_a": [0, 1, 2, 3, 4], "images_b": [3, 4, 5, 6, 7],
                                            "reason": "link failed: too few common points: 0, need 10"}]
    assert result.report["unoriented_images"] == []
    for block in result.blocks:
        rot, centre, _ = aligned_errors(block, scene)
        assert rot.max() < 0.2 and centre.max() < 0.01
    assert json.loads(json.dumps(result.report)) == result.report


def test_a_two_image_sequence_gives_the_pair_model():
    scene = sequence_scene(4, 2, 400)
    result = orient_sequence(sequence_from_scene(scene, offsets=(1,)), OPTIONS)
    assert result.linking is None and len(result.blocks) == 1
    block = result.blocks[0]
    assert block.images.tolist() == [0, 1] and block.report["kind"] == "pair"
    true = scene.relative_pose(0, 1)
    assert 1e-4 < rotation_angle_deg(block.poses[1].rotation, true.rotation) < 0.2
    direction = block.poses[1].translation
    assert abs(np.linalg.norm(direction) - 1.0) < 1e-12
    cos = direction @ true.translation / np.linalg.norm(true.translation)
    assert 0.9995 < cos <= 1.0
    assert (block.track_lengths() == 2).all() and block.n_points > 200


def test_sequence_is_identical_for_any_executor():
    scene = sequence_scene(6, 7, 600)
    matches = sequence_from_scene(scene)
    serial = orient_sequence(matches, OPTIONS)
    with ThreadPoolExecutor(2) as pool:
        threaded = orient_sequence(matches, OPTIONS, pool)
    assert len(serial.blocks) == len(threaded.blocks) == 1
    a, b = serial.blocks[0], threaded.blocks[0]
    assert np.array_equal(a.images, b.images) and np.array_equal(a.points, b.points)
    assert all(np.array_equal(p.matrix, q.matrix) for p, q in zip(a.poses, b.poses))
    for name in ("obs_point", "obs_image", "obs_keypoint", "obs_pixel"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert a.sigma0 == b.sigma0
    assert [link["images_a"] for link in serial.report["links"]] == [link["images_a"] for link in threaded.report["links"]]


# --------------------------------------------------------------------------- one link


@pytest.fixture(scope="module")
def triplets():
    scene = sequence_scene(3, 5, 700)
    models = orient_triplets(triplet_inputs(sequence_from_scene(scene)), TRIPLET)
    assert all(m.success for m in models)
    return scene, [m.block for m in models]


def test_link_two_merges_common_points_and_reports(triplets):
    scene, (A, B, _) = triplets
    options = LinkOptions(adjust=AdjustOptions(compute_covariance=True))
    result = link_two(A, B, options)
    assert result.success, result.reason
    block, rep = result.block, result.report
    assert block.images.tolist() == [0, 1, 2, 3] and rep["common_images"] == [1, 2]
    merged = rep["merge"]["merged_points"]
    assert merged >= rep["similarity"]["consistent_points"] - 1 and merged > 100
    assert A.n_points <= block.n_points + rep["bundle"]["points_removed"] <= A.n_points + B.n_points - merged
    assert rep["camera_similarity"]["rotation_deviation_deg"] < 0.2 and rep["camera_similarity"]["center_error"] < 0.02
    assert abs(rep["similarity"]["scale_change"]) < 0.03
    # covariances of the last bundle adjustment, in its datum: image 0 fixed
    cov = block.covariance
    assert cov.poses.shape == (4, 6, 6) and cov.points.shape == (block.n_points, 3, 3)
    assert np.all(cov.poses[0] == 0.0) and np.all(np.diagonal(cov.poses[3], axis1=0, axis2=1) > 0)
    rot, centre, _ = aligned_errors(block, scene)
    assert rot.max() < 0.2 and centre.max() < 0.01


def test_link_without_common_points_fails_with_the_reason(triplets):
    _, (A, B, C) = triplets
    in_common = np.isin(A.obs_image, [1, 2])
    relabelled = replace(A, obs_keypoint=np.where(in_common, A.obs_keypoint + 1_000_000, A.obs_keypoint))
    result = link_two(relabelled, B)
    assert not result.success and result.block is None
    assert result.reason == "too few common points: 0, need 10"
    linking = link_blocks([relabelled, B, C])
    # the failed boundary is not tried again; B links with C instead
    assert [b.images.tolist() for b in linking.blocks] == [[0, 1, 2], [1, 2, 3, 4]]
    assert linking.boundaries[0]["reason"] == "link failed: too few common points: 0, need 10"
    assert [(link["level"], link["success"]) for link in linking.links] == [(1, False), (2, True)]


def test_link_with_an_inconsistent_camera_fails_with_the_reason(triplets):
    _, (A, B, _) = triplets
    k = int(np.searchsorted(B.images, 2))
    turned = Rigid3(so3_exp(np.radians([0.0, 5.0, 0.0])) @ B.poses[k].rotation, B.poses[k].translation)
    bad = replace(B, poses=B.poses[:k] + (turned,) + B.poses[k + 1:])
    result = link_two(A, bad)
    assert not result.success
    assert result.reason.startswith("inconsistent similarity from the common cameras: rotations deviate by 2.5")
    assert 2.4 < result.report["camera_similarity"]["rotation_deviation_deg"] < 2.6


def test_weighted_similarity_recovers_a_known_transform():
    rng = np.random.default_rng(5)
    for _ in range(5):
        src = rng.normal(size=(30, 3))
        R = so3_exp(rng.normal(size=3))
        s, t = rng.uniform(0.2, 5.0), rng.normal(size=3)
        dst = s * src @ R.T + t
        w = rng.uniform(0.1, 1.0, 30)
        sim = weighted_similarity(src, dst, w)
        assert abs(sim.scale / s - 1.0) < 1e-12 and np.allclose(sim.rotation, R, atol=1e-12)
        assert np.allclose(sim.translation, t, atol=1e-10)
        # a point with no weight has no influence
        dst_bad = dst.copy()
        dst_bad[0] += 10.0
        w[0] = 0.0
        assert abs(weighted_similarity(src, dst_bad, w).scale / s - 1.0) < 1e-12


def test_linking_validates_its_arguments(triplets):
    _, (A, B, _) = triplets
    with pytest.raises(ValueError, match="B: must start after A"):
        link_two(B, A)
    with pytest.raises(ValueError, match="does not start after"):
        link_blocks([B, A])
    with pytest.raises(ValueError, match="max_sigma0_ratio"):
        LinkOptions(max_sigma0_ratio=0.0)


def test_shared_points_are_one_to_one():
    keys_a = node_keys(np.array([1, 1, 2, 2, 2]), np.array([5, 6, 7, 8, 9]))
    point_a = np.array([0, 1, 0, 2, 3])
    # B point 10 shares (1, 5) and (2, 7) with A point 0; B point 11 shares (1, 6) with A point 1
    # and (2, 8) with A point 2: ambiguous, dropped; B point 12 shares nothing
    keys_b = node_keys(np.array([1, 2, 1, 2, 3]), np.array([5, 7, 6, 8, 1]))
    point_b = np.array([10, 10, 11, 11, 12])
    pa, pb, ambiguous = shared_points(keys_a, point_a, keys_b, point_b)
    assert pa.tolist() == [0] and pb.tolist() == [10]
    assert ambiguous == 3  # A points 1, 2 and B point 11


def test_link_fails_when_sigma0_rises_and_adjustment_fails_without_exceptions(triplets):
    _, (A, B, _) = triplets
    result = link_two(A, B, LinkOptions(max_sigma0_ratio=0.5))
    assert not result.success and result.reason.startswith("sigma0 rose from")
    assert result.report["bundle"]["sigma0"] > 0.5 * max(A.sigma0, B.sigma0)
    # two points cannot carry three images: the adjustment reports why
    tiny, _ = select_observations(A, A.obs_point < 2)
    adjusted = adjust_block(tiny)
    assert not adjusted.success and adjusted.block is None
    assert adjusted.reason.startswith("bundle adjustment: ")


def test_loose_robust_rounds_of_the_links_give_the_same_block_with_fewer_solves(ten):
    """The links' robust rounds stop at LINK_ROBUST_TOLERANCE; with the solver's tolerance in
    every round the linked block is as close to the truth (a few observations are decided
    differently, which moves the centres by a part of their error)."""
    scene, result = ten
    assert LinkOptions().adjust.robust_function_tolerance == LINK_ROBUST_TOLERANCE
    strict = link_blocks([m.block for m in result.models if m.success], LinkOptions(adjust=AdjustOptions()))
    assert len(strict.blocks) == 1
    loose_block, strict_block = result.blocks[0], strict.blocks[0]
    assert loose_block.images.tolist() == strict_block.images.tolist() == list(range(10))
    solves = [sum(link["bundle"]["iterations"] for link in links) for links in (result.report["links"], strict.links)]
    assert 0 < solves[0] < 0.7 * solves[1]
    _, centre_strict, _ = aligned_errors(strict_block, scene)
    _, centre_loose, _ = aligned_errors(loose_block, scene)
    shift = np.linalg.norm(loose_block.centers() - strict_block.centers(), axis=1)  # the same datum
    assert shift.max() < 0.5 * centre_strict.max()
    assert 1e-4 < centre_loose.max() < min(0.01, 1.25 * centre_strict.max())
    assert np.median(centre_loose) < 1.25 * np.median(centre_strict)
    assert loose_block.sigma0 == pytest.approx(strict_block.sigma0, rel=0.02)
    with pytest.raises(ValueError, match="robust_function_tolerance"):
        AdjustOptions(robust_function_tolerance=0.0)
