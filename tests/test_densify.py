"""All points of an oriented block (sfm.orientation.densify) on synthetic sequences."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sfm.geometry.rigid import Rigid3
from sfm.geometry.two_view import TwoViewOptions
from sfm.orientation import (
    DensifyOptions,
    Keypoints,
    PairCorrespondences,
    SequenceMatches,
    SequenceOptions,
    TripletOptions,
    densify_block,
    orient_sequence,
    sequence_from_scene,
)
from sfm.orientation.block import make_block
from sfm.orientation.densify import local_affine, max_ray_angle_deg, triangulate_tracks
from sfm.synthetic import SceneOptions, make_scene

OPTIONS = SequenceOptions(triplet=TripletOptions(two_view=TwoViewOptions(max_error_px=3.0), max_reproj_px=4.0))


def in_gauge(scene, block, X: np.ndarray) -> np.ndarray:
    """World points ``X`` in the block's datum (camera of its first image, unit = first baseline)."""
    first = scene.cams_from_world[int(block.images[0])]
    unit = np.linalg.norm(scene.cams_from_world[int(block.images[1])].center - first.center)
    return first.apply(X) / unit


@pytest.fixture(scope="module")
def oriented():
    # a baseline of 3 units: 40 % of the points are seen in two images only
    scene = make_scene(SceneOptions(n_cameras=6, n_points=900, layout="sequence", noise_px=0.5,
                                    outlier_fraction=0.02, baseline=3.0), 3)
    matches = sequence_from_scene(scene)
    result = orient_sequence(matches, OPTIONS)
    assert len(result.blocks) == 1
    return scene, matches, result.blocks[0]


def test_every_point_of_two_or_more_images_is_kept_and_true(oriented):
    scene, matches, block = oriented
    dense, report = densify_block(block, matches)
    # the triplets keep three-view points only; every point seen in two images is there now
    seen = scene.visible.sum(axis=1)
    assert block.n_points < (seen >= 3).sum()
    assert dense.n_points > 0.95 * (seen >= 2).sum() > 1.5 * block.n_points
    assert dense.n_points <= (seen >= 2).sum() + 10
    assert report["points"] == dense.n_points and int(report["points_by_track_length"]["2"]) > 100
    # the poses are the block's
    assert all(np.array_equal(p.matrix, q.matrix) for p, q in zip(dense.poses, block.poses))
    # every track is one true point: keypoint k of image v is the k-th point visible in v
    truth = np.full(dense.n_observations, -1)
    for v in range(scene.n_views):
        sel = dense.obs_image == v
        truth[sel] = np.flatnonzero(scene.visible[:, v])[dense.obs_keypoint[sel]]
    pure = np.array([len(np.unique(truth[dense.obs_point == p])) == 1 for p in range(dense.n_points)])
    assert pure.mean() > 0.995
    # ... and close to it (the block's unit is its first baseline, 1 scene unit here)
    first = np.array([truth[dense.obs_point == p][0] for p in range(dense.n_points)])
    err = np.linalg.norm(dense.points - in_gauge(scene, dense, scene.points3D[first]), axis=1)
    depth = np.linalg.norm(dense.points, axis=1)
    assert 1e-5 < np.median(err / depth)[()] < 0.01
    # outliers (2 %) do not survive: no kept observation far from its true projection
    obs_outlier = scene.outlier[truth, dense.obs_image]
    assert obs_outlier.sum() < 0.1 * scene.outlier[scene.visible].sum()


def test_densified_points_pass_the_checks(oriented):
    scene, matches, block = oriented
    options = DensifyOptions(max_reproj_px=2.0, min_angle_deg=20.0)
    dense, report = densify_block(block, matches, options)
    R = np.stack([p.rotation for p in dense.poses])[dense.obs_view]
    t = np.stack([p.translation for p in dense.poses])[dense.obs_view]
    xc = np.einsum("nij,nj->ni", R, dense.points[dense.obs_point]) + t
    assert (xc[:, 2] > 0).all()
    proj = scene.camera.img_from_cam(xc)
    assert np.linalg.norm(proj - dense.obs_pixel, axis=1).max() <= 2.0 + 1e-9
    centers = dense.centers()[dense.obs_view]
    angle = max_ray_angle_deg(dense.obs_point, dense.points, centers, dense.n_points)
    assert angle.min() >= 20.0
    assert report["rejected_points"]["angle"] > 0 and report["removed_observations"]["reprojection"] > 0
    # a disabled densification keeps the block as it is
    same, rep = densify_block(block, matches, DensifyOptions(enabled=False))
    assert same is block and rep["enabled"] is False


def test_densify_is_deterministic(oriented):
    _, matches, block = oriented
    a, _ = densify_block(block, matches)
    b, _ = densify_block(block, matches)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.obs_keypoint, b.obs_keypoint)


# --------------------------------------------------------------------------- one physical point per track


def planar_triplet(seed: int, offset_px: float):
    """Three views of a plane, matched as the pair matcher does: image 1 of the pair 1-2 measures its own point.

    In the pair 0-1, image 1 holds the conjugate of image 0's point (least-squares matching); in
    the pair 1-2 image 1 is the template, the Förstner point ``offset_px`` away from it, and image
    2 holds that point's conjugate. Keypoint pixels are the first observation merged into them:
    image 1's the Förstner point, image 2's the pair 0-2's.
    """
    rng = np.random.default_rng(seed)
    scene = make_scene(SceneOptions(n_cameras=3, n_points=300, kind="planar", layout="sequence", noise_px=0.0,
                                    min_visible=3), seed)
    u = scene.observations_true  # (P, 3, 2), every point seen in all three
    H12, _ = cv2.findHomography(u[:, 1], u[:, 2], 0)
    angle = rng.uniform(0, 2 * np.pi, len(u))
    forstner1 = u[:, 1] + offset_px * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    conj2 = cv2.perspectiveTransform(forstner1[None], H12)[0]
    ids = np.arange(len(u))
    cov = np.tile(0.01 * np.eye(2), (len(u), 1, 1))
    keypoints = (Keypoints(u[:, 0]), Keypoints(forstner1), Keypoints(u[:, 2]))
    pairs = {(0, 1): PairCorrespondences(0, 1, ids, ids, u[:, 0], u[:, 1], cov),
             (0, 2): PairCorrespondences(0, 2, ids, ids, u[:, 0], u[:, 2], cov),
             (1, 2): PairCorrespondences(1, 2, ids, ids, forstner1, conj2, cov)}
    matches = SequenceMatches((scene.camera,) * 3, keypoints, pairs)
    # a block with the true poses (its own points are not used)
    poses = tuple(scene.cams_from_world)
    block = make_block([0, 1, 2], (scene.camera,) * 3, poses, scene.points3D[:1], [0, 0], [0, 1], [0, 0],
                       u[0, :2])
    return scene, matches, block


def reprojection_errors(block) -> np.ndarray:
    R = np.stack([p.rotation for p in block.poses])[block.obs_view]
    t = np.stack([p.translation for p in block.poses])[block.obs_view]
    xc = np.einsum("nij,nj->ni", R, block.points[block.obs_point]) + t
    return np.linalg.norm(block.cameras[0].img_from_cam(xc) - block.obs_pixel, axis=1)


def test_transfer_makes_every_track_one_physical_point():
    scene, matches, block = planar_triplet(4, 0.3)
    dense, report = densify_block(block, matches)
    plain, _ = densify_block(block, matches, DensifyOptions(transfer=False))
    assert dense.n_points == plain.n_points == len(scene.points3D)
    # transferred: image 1 at the conjugate of image 0's point, not at its Förstner point
    u = scene.observations_true
    for v in range(3):
        sel = dense.obs_image == v
        assert np.abs(dense.obs_pixel[sel] - u[dense.obs_keypoint[sel], v]).max() < 2e-3
    assert 0.25 < report["transfer_shift_px"]["q90"] < 0.35
    # consistent tracks reproject exactly; the keypoints' own pixels are 0.3 px apart
    assert reprojection_errors(dense).max() < 2e-3
    assert 0.05 < np.median(reprojection_errors(plain)) < 0.3
    # the covariances travel along the track: the reference has none, a transferred one grows
    ref = dense.obs_image == 0
    assert np.isnan(dense.obs_cov[ref]).all()
    assert np.all(dense.obs_cov[~ref, 0, 0] >= 0.01 - 1e-12)


def test_ambiguous_tracks_keep_the_consistent_keypoint():
    scene, matches, block = planar_triplet(5, 0.0)
    u = scene.observations_true
    n = len(u)
    # image 2 gets a second keypoint per point, 6 px off, matched from image 1 only: each track
    # has two keypoints in image 2
    kp2 = Keypoints(np.vstack([u[:, 2], u[:, 2] + 6.0]))
    ids = np.arange(n)
    p12 = matches.pair(1, 2)
    pairs = dict(matches.pairs)
    pairs[(1, 2)] = PairCorrespondences(1, 2, ids, ids + n, p12.x_i, u[:, 2] + 6.0, p12.cov_j)
    bad = SequenceMatches(matches.cameras, (matches.keypoints[0], matches.keypoints[1], kp2), pairs)
    dense, report = densify_block(block, bad)
    assert report["ambiguous_tracks"] == n and report["ambiguous_resolved"] == n
    assert dense.n_points == n
    assert (dense.obs_keypoint[dense.obs_image == 2] < n).all()
    assert reprojection_errors(dense).max() < 1e-3


# --------------------------------------------------------------------------- pieces


def test_triangulate_tracks_of_any_length():
    rng = np.random.default_rng(2)
    poses = [Rigid3.from_axis_angle(rng.normal(0, 0.05, 3), np.array([-k, 0.1 * k, 0.0])) for k in range(5)]
    X = rng.uniform([-3, -2, 6], [3, 2, 12], (50, 3))
    lengths = rng.integers(2, 6, 50)
    track = np.repeat(np.arange(50), lengths)
    view = np.concatenate([rng.choice(5, n, replace=False) for n in lengths])
    R = np.stack([poses[v].rotation for v in view])
    t = np.stack([poses[v].translation for v in view])
    xc = np.einsum("nij,nj->ni", R, X[track]) + t
    xn = xc[:, :2] / xc[:, 2:] + rng.normal(0, 1e-4, (len(track), 2))
    points, ok = triangulate_tracks(track, xn, R, t, 51)  # one track without observations
    assert ok[:50].all() and not ok[50] and np.isnan(points[50]).all()
    err = np.linalg.norm(points[:50] - X, axis=1)
    assert 1e-7 < np.median(err) < 0.02


def test_local_affine_recovers_a_linear_map():
    rng = np.random.default_rng(3)
    x1 = rng.uniform(0, 500, (200, 2))
    A = np.array([[1.1, 0.05], [-0.02, 0.9]])
    x2 = x1 @ A.T + np.array([3.0, -4.0])
    est = local_affine(x1, x2, 8)
    assert np.abs(est - A).max() < 1e-9
    assert np.allclose(local_affine(x1[:2], x2[:2], 8), np.eye(2))


def test_densify_options_are_validated():
    for kwargs, field in (({"max_reproj_px": 0.0}, "max_reproj_px"), ({"min_angle_deg": -1.0}, "min_angle_deg"),
                          ({"rounds": 0}, "rounds"), ({"affine_neighbours": 2}, "affine_neighbours"),
                          ({"enabled": 1}, "enabled"), ({"transfer": "yes"}, "transfer")):
        with pytest.raises(ValueError, match=field):
            DensifyOptions(**kwargs)
