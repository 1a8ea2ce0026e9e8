"""Tests of matching.pairs: pair matching down the pyramid on synthetic views of known geometry."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import pytest

import matching.pairs as pairs_module
from matching.foerstner import Points
from matching.image_io import load_image
from matching.pairs import FeatureOptions, ImageFeatures, PairMatches, PairOptions, PairSeed, match_pair, prepare_image
from matching.pyramid import level_to_level
from matching.synthetic_images import apply_transform, make_pair, make_texture, pixel_grid, similarity_transform
from sfm.geometry.camera import Camera
from sfm.geometry.essential import essential_from_pose, symmetric_epipolar_distance
from sfm.geometry.rigid import Rigid3, rotation_angle_deg, angle_between_deg

SIZE = 320
CAMERA = Camera.pinhole(400.0, 400.0, 159.5, 159.5, SIZE, SIZE)
NOISE = 2.0  # grey levels of 255
#: Start on level 1 of the 320 x 320 images (about 130 points) so that level 0 is matched guided.
OPTIONS = PairOptions(start_min_points=100)


@pytest.fixture(scope="module")
def texture():
    return make_texture((-60.0, -60.0, SIZE + 60.0, SIZE + 60.0), 3)


# --------------------------------------------------------------------------- a plane: homography


@pytest.fixture(scope="module")
def plane_pair(texture):
    """Image 2 = image 1 through a homography (rotation 25 deg, scale 1.05, mild perspective)."""
    H = similarity_transform((160.0, 160.0), 25.0, 1.05, (3.3, -2.1))
    H[2, :2] = [1e-4, -5e-5]
    pair = make_pair(texture, (SIZE, SIZE), H, 4, noise_sigma=NOISE)
    return prepare_image(pair.image1), prepare_image(pair.image2), H


@pytest.fixture(scope="module")
def plane_matches(plane_pair):
    f1, f2, _ = plane_pair
    return match_pair(f1, f2, CAMERA, CAMERA, OPTIONS, np.random.default_rng(0))


def test_plane_matches_follow_the_homography(plane_pair, plane_matches):
    _, _, H = plane_pair
    m = plane_matches
    assert 200 <= len(m) <= 1000
    err = m.x2 - apply_transform(H, m.x1)
    dist = np.linalg.norm(err, axis=1)
    assert np.median(dist) < 0.03
    assert np.quantile(dist, 0.95) < 0.06
    # the LSM covariances carried to level 0 describe the errors: mean e^T C^-1 e near 2 (chi-square, 2 dof);
    # a covariance left in the units of a coarser level would be off by a factor of 4 per level
    nse = np.einsum("ni,nij,nj->n", err, np.linalg.inv(m.cov2), err)
    assert 1.3 < nse.mean() < 3.5
    np.testing.assert_allclose(m.sigma, np.sqrt(np.linalg.eigvalsh(m.cov2)[:, 1]), rtol=1e-9)
    assert (m.ccc >= OPTIONS.lsm_level0.ccc_min).all() and (m.sigma <= OPTIONS.lsm_level0.max_sigma).all()


def test_level0_template_grows_on_large_images(plane_pair):
    f1, _, _ = plane_pair
    h, w = f1.shape
    base = PairOptions()
    assert base.lsm_level0.patch_size < base.lsm_level0_large.patch_size
    assert pairs_module._level_lsm(base, 0, f1) is base.lsm_level0  # SIZE x SIZE is below 1 Mpixel
    large = PairOptions(large_image_pixels=h * w - 1)
    assert pairs_module._level_lsm(large, 0, f1) is large.lsm_level0_large
    assert pairs_module._level_lsm(large, 1, f1) is large.lsm
    m = match_pair(f1, plane_pair[1], CAMERA, CAMERA, dataclasses.replace(OPTIONS, large_image_pixels=h * w - 1),
                   np.random.default_rng(0))
    assert len(m) > 100 and (m.sigma <= base.lsm_level0_large.max_sigma).all()
    with pytest.raises(ValueError, match="large_image_pixels"):
        PairOptions(large_image_pixels=0)


def test_plane_report_goes_down_the_pyramid(plane_matches):
    report = plane_matches.report
    levels = [d["level"] for d in report["levels"]]
    # the start level all against all, then again guided by that orientation, then level 0 guided
    assert report["start_level"] == 1 and levels == [1, 1, 0]
    assert [d["guided"] for d in report["levels"]] == [False, True, True]
    assert report["levels"][1]["again"] and report["levels"][1]["inliers"] > report["levels"][0]["inliers"]
    guided = report["levels"][2]
    assert guided["band_px"] >= OPTIONS.band_px and min(guided["window_px"]) >= OPTIONS.window_px
    assert report["last_level"] == 0 and report["matches"] == len(plane_matches)
    assert plane_matches.two_view.decision == "planar"  # GRIC sees the plane
    json.dumps(report)  # JSON-ready


def test_indices_point_at_the_foerstner_points(plane_pair, plane_matches):
    f1, f2, _ = plane_pair
    m = plane_matches
    for lv in np.unique(m.level):
        sel = m.level == lv
        np.testing.assert_allclose(level_to_level(f1.points[lv].xy[m.index1[sel]], lv, 0), m.x1[sel], atol=1e-9)
        # the LSM position in image 2 stays near the Förstner point it started from (-1: found by the search)
        sel &= m.index2 >= 0
        near = np.linalg.norm(level_to_level(f2.points[lv].xy[m.index2[sel]], lv, 0) - m.x2[sel], axis=1)
        assert np.median(near) < 0.5
    assert (m.index2 >= -1).all() and (m.index2 >= 0).mean() > 0.5
    points2 = m.index2[m.index2 >= 0]
    assert len(np.unique(m.index1)) == len(m) and len(np.unique(points2)) == len(points2)


def test_tracking_from_a_coarser_level(plane_pair):
    """With ``finest_level=1`` the level-1 matches are tracked to level 0 by LSM."""
    f1, f2, H = plane_pair
    m = match_pair(f1, f2, CAMERA, CAMERA, PairOptions(start_min_points=30, finest_level=1), np.random.default_rng(0))
    assert m.report["final"]["tracked"] and m.report["last_level"] == 1
    # level 1 had few matches: the level-2 matches were carried to it as well
    assert 80 <= len(m) <= 400 and (m.level == 1).sum() >= 80 and set(np.unique(m.level)) <= {1, 2}
    dist = np.linalg.norm(m.x2 - apply_transform(H, m.x1), axis=1)
    assert np.median(dist) < 0.03 and np.quantile(dist, 0.95) < 0.1
    for lv in (1, 2):
        sel = m.level == lv
        np.testing.assert_allclose(level_to_level(f1.points[lv].xy[m.index1[sel]], lv, 0), m.x1[sel], atol=1e-9)


def test_a_failed_start_level_hands_over_to_the_next_finer(plane_pair):
    """Image 2's level-2 points replaced by random ones: level 2 gives no orientation, level 1 does."""
    f1, f2, H = plane_pair
    rng = np.random.default_rng(7)
    top = f2.points[2]
    h, w = f2.pyramid[2].shape
    n = len(top)
    junk = Points(rng.uniform(8, [w - 8, h - 8], (n, 2)), 2, top.cov, rng.uniform(-np.pi, np.pi, n), top.w, top.q)
    f2_junk = ImageFeatures(f2.pyramid, (*f2.points[:2], junk))
    m = match_pair(f1, f2_junk, CAMERA, CAMERA, PairOptions(start_min_points=20), np.random.default_rng(0))
    first = m.report["levels"][0]
    assert first["level"] == 2 and not first["guided"] and first.get("inliers", 0) < PairOptions().min_matches
    assert m.report["start_level"] == 1 and [d["level"] for d in m.report["levels"][1:]] == [1, 1, 0]
    assert len(m) >= 200
    assert np.median(np.linalg.norm(m.x2 - apply_transform(H, m.x1), axis=1)) < 0.03
    with_one_attempt = match_pair(f1, f2_junk, CAMERA, CAMERA, PairOptions(start_min_points=20, start_attempts=1))
    assert len(with_one_attempt) == 0 and "start level 2" in with_one_attempt.report["reason"]


def test_pooled_seed_matches_are_carried_to_the_finest_level():
    rng = np.random.default_rng(9)
    seeds = []
    for lv, n in ((2, 3), (1, 4)):
        x1, x2 = rng.uniform(0, 50, (2, n, 2))
        cov = np.broadcast_to(np.eye(2) * 0.01, (n, 2, 2)).copy()
        A = np.broadcast_to(np.eye(2), (n, 2, 2))
        seeds.append(pairs_module._LevelMatches(lv, np.arange(n), np.arange(n), x1, x2, A, cov, np.full(n, 0.9),
                                                np.full(n, 0.1)))
    pooled = pairs_module._pooled(seeds, 1)
    assert pooled.level == 1 and len(pooled) == 7
    np.testing.assert_allclose(pooled.x1[:3], level_to_level(seeds[0].x1, 2, 1))
    np.testing.assert_allclose(pooled.x2[3:], seeds[1].x2)
    np.testing.assert_allclose(pooled.cov[:3], 0.04 * np.eye(2)[None].repeat(3, 0))
    np.testing.assert_allclose(pooled.sigma, [0.2] * 3 + [0.1] * 4)
    assert pooled.i1.tolist() == [0, 1, 2, 0, 1, 2, 3] and pooled.src.tolist() == [2, 2, 2, 1, 1, 1, 1]


# --------------------------------------------------------------------------- a fold of two planes: known E


def _plane_homography(pose: Rigid3, normal: np.ndarray, distance: float) -> np.ndarray:
    """Pixels of image 1 -> image 2 for the plane ``normal . X = distance`` of camera 1's frame."""
    K = CAMERA.K
    return K @ (pose.rotation + np.outer(pose.translation, normal) / distance) @ np.linalg.inv(K)


@pytest.fixture(scope="module")
def fold_pair(texture):
    """Two planes meeting in a fold that projects to the column x = 159.5 of image 1, seen by a camera
    moved sideways and turned a little: image 2 is piecewise a homography of image 1."""
    pose = Rigid3.from_axis_angle(np.radians([1.0, -3.0, 2.0]), [-0.6, 0.05, 0.1])
    h_left = _plane_homography(pose, np.array([0.0, 0.0, 1.0]), 5.0)  # z = 5
    h_right = _plane_homography(pose, np.array([-0.8, 0.0, 1.0]), 5.0)  # z = 5 + 0.8 X, receding
    rng = np.random.default_rng(5)
    grid = pixel_grid((SIZE, SIZE))
    image1 = texture.sample(grid).reshape(SIZE, SIZE)
    left = apply_transform(np.linalg.inv(h_left), grid)
    right = apply_transform(np.linalg.inv(h_right), grid)
    source = np.where((left[:, 0] < CAMERA.principal_point[0])[:, None], left, right)
    image2 = texture.sample(source).reshape(SIZE, SIZE)
    sigma = NOISE / 255.0
    image1 = image1 + rng.normal(0.0, sigma, image1.shape)
    image2 = image2 + rng.normal(0.0, sigma, image2.shape)
    return prepare_image(image1), prepare_image(image2), pose


def test_search_along_the_epipolar_lines_gives_precise_matches(fold_pair):
    """With ``search_below(_finest)`` above any level's count every guided level also searches along the
    epipolar lines for the image-1 points without a partner: more matches, as precise."""
    f1, f2, pose = fold_pair
    plain = match_pair(f1, f2, CAMERA, CAMERA, OPTIONS, np.random.default_rng(1))
    always = dataclasses.replace(OPTIONS, search_below=10**6, search_below_finest=10**6)
    m = match_pair(f1, f2, CAMERA, CAMERA, always, np.random.default_rng(1))
    searched = m.index2 == -1
    assert searched.sum() >= 30 and len(m) > len(plain)
    assert all("search" in d for d in m.report["levels"] if d["guided"])
    level0 = m.report["levels"][-1]["search"]
    assert 0 < level0["lsm_ok"] <= level0["correlated"] <= level0["searched"]
    n1, n2 = CAMERA.cam_from_img(m.x1), CAMERA.cam_from_img(m.x2)
    d = symmetric_epipolar_distance(essential_from_pose(pose), n1, n2, CAMERA.focal, CAMERA.focal)
    assert np.median(d[searched]) < 0.02 and np.quantile(d[searched], 0.95) < 0.06
    # no point of image 2 is matched twice
    gap = np.linalg.norm(m.x2[:, None] - m.x2[None], axis=2) + np.eye(len(m)) * 1e9
    assert gap.min() >= OPTIONS.unique_px
    assert len(np.unique(m.level * 10**6 + m.index1)) == len(m)
    # level 0 was short of matches: the level-1 matches were carried to it too, keeping their points
    carried = m.level == 1
    assert carried.sum() >= 20 and "carried" in m.report["levels"][-1]
    np.testing.assert_allclose(level_to_level(f1.points[1].xy[m.index1[carried]], 1, 0), m.x1[carried], atol=1e-9)


def test_line_search_budget_shortens_only_the_longest_chords():
    """``_line_positions`` under ``max_positions``: the chords beyond a common half length are cut to
    it, the others keep every position, and the total is the largest that fits."""
    rng = np.random.default_rng(7)
    n = 300
    predicted = rng.uniform(0, 1000, (n, 2))
    angle = rng.uniform(0, np.pi, n)
    normal = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    lines = np.column_stack([normal, -np.einsum("nk,nk->n", normal, predicted) + rng.uniform(-3, 3, n)])
    radius = np.where(np.arange(n) < 20, rng.uniform(500, 2000, n), rng.uniform(5, 40, n))  # 20 wide windows
    owner, pos, cap = pairs_module._line_positions(predicted, lines, radius, 1.0)
    assert cap is None
    full = np.bincount(owner, minlength=n)
    budget = len(owner) // 3
    owner_b, pos_b, cap_b = pairs_module._line_positions(predicted, lines, radius, 1.0, budget)
    counts = np.bincount(owner_b, minlength=n)
    assert cap_b is not None and float(cap_b).is_integer()
    assert budget - 2 * n < len(owner_b) <= budget  # one more step each way on every capped chord would not fit
    capped = full > 2 * cap_b + 1
    assert 1 <= capped.sum() <= 20  # only (some of) the wide windows are cut ...
    np.testing.assert_array_equal(counts[capped], 2 * cap_b + 1)  # ... all to the same length
    np.testing.assert_array_equal(counts[~capped], full[~capped])  # the others keep every position
    # the kept positions of a capped chord are the central ones of the full chord, on its line
    k = int(np.flatnonzero(capped)[0])
    d_line = np.abs(pos_b[owner_b == k] @ lines[k, :2] + lines[k, 2])
    assert d_line.max() < 1e-9
    foot = predicted[k] - (predicted[k] @ lines[k, :2] + lines[k, 2]) * lines[k, :2]
    assert np.abs(np.linalg.norm(pos_b[owner_b == k] - foot, axis=1)).max() <= cap_b + 1e-9
    # a budget above the total changes nothing
    owner_c, pos_c, cap_c = pairs_module._line_positions(predicted, lines, radius, 1.0, len(owner))
    assert cap_c is None
    np.testing.assert_array_equal(owner_c, owner)
    np.testing.assert_allclose(pos_c, pos)


def test_search_budget_is_recorded_and_keeps_the_matches_precise(fold_pair):
    """A line search over its ``search_max_positions`` is shortened and says so in the report; the
    matches it still finds are as precise."""
    f1, f2, pose = fold_pair
    always = dataclasses.replace(OPTIONS, search_below=10**6, search_below_finest=10**6)
    full = match_pair(f1, f2, CAMERA, CAMERA, always, np.random.default_rng(1))
    wanted = full.report["levels"][-1]["search"]["positions"]
    assert "chords_capped_px" not in full.report["levels"][-1]["search"]
    small = dataclasses.replace(always, search_max_positions=wanted // 4)
    m = match_pair(f1, f2, CAMERA, CAMERA, small, np.random.default_rng(1))
    search = m.report["levels"][-1]["search"]
    assert wanted // 4 - 2 * search["searched"] < search["positions"] <= wanted // 4
    assert search["chords_capped_px"] >= 0
    assert 0.5 * len(full) <= len(m) <= len(full)
    n1, n2 = CAMERA.cam_from_img(m.x1), CAMERA.cam_from_img(m.x2)
    d = symmetric_epipolar_distance(essential_from_pose(pose), n1, n2, CAMERA.focal, CAMERA.focal)
    assert np.median(d) < 0.02 and np.quantile(d, 0.95) < 0.06


def test_fold_matches_satisfy_the_true_epipolar_geometry(fold_pair):
    f1, f2, pose = fold_pair
    m = match_pair(f1, f2, CAMERA, CAMERA, OPTIONS, np.random.default_rng(1))
    assert 200 <= len(m) <= 1000
    on_left = m.x1[:, 0] < CAMERA.principal_point[0]
    assert on_left.sum() >= 80 and (~on_left).sum() >= 80  # both planes contribute
    n1, n2 = CAMERA.cam_from_img(m.x1), CAMERA.cam_from_img(m.x2)
    d = symmetric_epipolar_distance(essential_from_pose(pose), n1, n2, CAMERA.focal, CAMERA.focal)
    assert np.median(d) < 0.02 and np.quantile(d, 0.95) < 0.05
    tv = m.two_view
    assert tv.decision == "essential"
    assert rotation_angle_deg(tv.cam2_from_cam1.rotation, pose.rotation) < 0.1
    assert angle_between_deg(tv.cam2_from_cam1.translation, pose.translation) < 1.0


# --------------------------------------------------------------------------- a seeded start


def test_the_pair_matched_the_other_way_round_from_a_seed(fold_pair):
    """Seeded by the matches and pose of (1, 2), the pair (2, 1) skips the all-against-all start,
    matches the Förstner points of image 2, and its pose is the inverse of the true one."""
    f1, f2, pose = fold_pair
    forward = match_pair(f1, f2, CAMERA, CAMERA, OPTIONS, np.random.default_rng(1))
    seed = PairSeed.reversed(forward)
    back = match_pair(f2, f1, CAMERA, CAMERA, OPTIONS, np.random.default_rng(1), seed=seed)
    assert back.report["seeded"] and "reason" not in back.report
    levels = back.report["levels"]
    assert levels[0]["seeded"] and levels[0]["seed_matches"] == len(forward)
    assert not any(d.get("correlated") is not None and not d["guided"] for d in levels)  # no all-against-all
    assert levels[1]["guided"] and levels[1]["again"] and levels[1]["level"] == back.report["start_level"] == 1
    assert 0.5 * len(forward) <= len(back) <= 2 * len(forward)
    # image 1 of the reverse pair is image 2: its template centres are Förstner points of f2
    on_level = [level_to_level(f2.points[lv].xy[back.index1[back.level == lv]], lv, 0) for lv in (0, 1)]
    np.testing.assert_allclose(np.vstack(on_level), np.vstack([back.x1[back.level == lv] for lv in (0, 1)]),
                               atol=1e-9)
    truth = pose.inverse()
    n1, n2 = CAMERA.cam_from_img(back.x1), CAMERA.cam_from_img(back.x2)
    d = symmetric_epipolar_distance(essential_from_pose(truth), n1, n2, CAMERA.focal, CAMERA.focal)
    assert 0.001 < np.median(d) < 0.02 and np.quantile(d, 0.95) < 0.06
    tv = back.two_view
    assert rotation_angle_deg(tv.cam2_from_cam1.rotation, truth.rotation) < 0.1
    assert angle_between_deg(tv.cam2_from_cam1.translation, truth.translation) < 1.0
    # on level 0 directly (seed_level=0): one guided level
    low = match_pair(f2, f1, CAMERA, CAMERA, dataclasses.replace(OPTIONS, seed_level=0), np.random.default_rng(1),
                     seed=seed)
    assert low.report["start_level"] == 0 and [d["level"] for d in low.report["levels"]] == [0, 0]
    assert 0.5 * len(forward) <= len(low) <= 2 * len(forward)


def test_a_wrong_seed_fails_the_pair_with_a_reason(fold_pair):
    """A seed whose pose is far from the truth guides the matching to the wrong places: no orientation."""
    f1, f2, pose = fold_pair
    forward = match_pair(f1, f2, CAMERA, CAMERA, OPTIONS, np.random.default_rng(1))
    wrong = Rigid3.from_axis_angle(np.radians([0.0, 0.0, 40.0]), [0.0, 1.0, 0.0]) * pose
    shifted = forward.x2 + np.array([60.0, -45.0])  # and matches that do not fit the images
    seed = PairSeed(forward.x1, shifted, wrong)
    m = match_pair(f1, f2, CAMERA, CAMERA, OPTIONS, np.random.default_rng(1), seed=seed)
    assert len(m) == 0 and "the seed level 1 matched again" in m.report["reason"]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"x1": np.zeros((4, 2)), "x2": np.zeros((4, 2))}, "x1, x2"),
     ({"x1": np.zeros((6, 3))}, "x1"), ({"x2": np.full((6, 2), np.nan)}, "x2"),
     ({"cam2_from_cam1": Rigid3.identity()}, "cam2_from_cam1"), ({"cam2_from_cam1": np.eye(4)}, "cam2_from_cam1")],
)
def test_pair_seeds_are_validated(kwargs, field):
    args = {"x1": np.zeros((6, 2)), "x2": np.ones((6, 2)), "cam2_from_cam1": Rigid3(np.eye(3), np.array([1.0, 0, 0]))}
    with pytest.raises(ValueError, match=field):
        PairSeed(**{**args, **kwargs})


def test_a_failed_pair_gives_no_seed(plane_pair):
    blank = prepare_image(np.full((SIZE, SIZE), 0.4))
    failed = match_pair(blank, blank, CAMERA, CAMERA, OPTIONS)
    with pytest.raises(ValueError, match="matches"):
        PairSeed.reversed(failed)
    with pytest.raises(ValueError, match="seed"):
        match_pair(*plane_pair[:2], CAMERA, CAMERA, OPTIONS, seed=(np.zeros((6, 2)), np.zeros((6, 2))))


# --------------------------------------------------------------------------- failures, determinism, options


def test_blank_pair_gives_no_matches_and_a_logged_reason(caplog):
    blank = np.full((SIZE, SIZE), 0.4)
    f = prepare_image(blank)
    assert all(len(p) == 0 for p in f.points)
    with caplog.at_level(logging.INFO, logger="sfm"):
        m = match_pair(f, f, CAMERA, CAMERA, OPTIONS, np.random.default_rng(0))
    assert isinstance(m, PairMatches) and len(m) == 0 and not m.success
    assert m.x1.shape == (0, 2) and m.cov2.shape == (0, 2, 2) and m.index1.shape == (0,)
    assert "Förstner points" in m.report["reason"]
    assert any("no matches" in r.getMessage() and "Förstner points" in r.getMessage() for r in caplog.records)


def test_unrelated_images_give_no_matches(texture):
    """Both start levels fail, then their seed matches together; the reason has all three."""
    other = make_texture((-60.0, -60.0, SIZE + 60.0, SIZE + 60.0), 11)
    grid = pixel_grid((SIZE, SIZE))
    f1 = prepare_image(texture.sample(grid).reshape(SIZE, SIZE))
    f2 = prepare_image(other.sample(grid).reshape(SIZE, SIZE))
    m = match_pair(f1, f2, CAMERA, CAMERA, OPTIONS, np.random.default_rng(0))
    assert len(m) == 0 and "orientation" in m.report["reason"] and "start_level" not in m.report
    levels = m.report["levels"]
    seeds = [d for d in levels if not d["guided"] and "pooled" not in d]
    assert [d["level"] for d in seeds] == [1, 0] and all(d["lsm_ok"] > 0 for d in seeds)
    pooled = [d for d in levels if "pooled" in d]
    assert len(pooled) == 1 and pooled[0]["pooled"] == [1, 0] and pooled[0]["level"] == 0
    assert pooled[0]["lsm_ok"] == sum(d["lsm_ok"] for d in seeds)
    reason = m.report["reason"]
    assert "start level 1" in reason and "start level 0" in reason and "start levels [1, 0] together" in reason


def test_same_seed_same_result(plane_pair, plane_matches):
    f1, f2, _ = plane_pair
    again = match_pair(f1, f2, CAMERA, CAMERA, OPTIONS, np.random.default_rng(0))
    for name in ("x1", "x2", "cov2", "ccc", "sigma", "index1", "index2", "level"):
        np.testing.assert_array_equal(getattr(again, name), getattr(plane_matches, name))
    f1b = prepare_image(f1.pyramid[0])
    for a, b in zip(f1b.points, f1.points):
        np.testing.assert_array_equal(a.xy, b.xy)


def test_descriptors_are_cached(plane_pair):
    f1, _, _ = plane_pair
    d, v = f1.descriptors(0, 15)
    assert f1.descriptors(0, 15)[0] is d
    a, _ = f1.descriptors(0, 15, "axis")
    assert f1.descriptors(0, 15, "axis")[0] is a and not np.allclose(a, d)
    with pytest.raises(ValueError, match="frame"):
        f1.descriptors(0, 15, "tilted")
    assert d.shape == (len(f1.points[0]), 225) and v.dtype == bool
    np.testing.assert_allclose(np.linalg.norm(d[v], axis=1), 1.0, rtol=1e-12)
    with pytest.raises(ValueError, match="level"):
        f1.descriptors(len(f1.pyramid), 15)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"band_px": 0.0}, "band_px"), ({"patch_size": 14}, "patch_size"), ({"min_ccc": 1.5}, "min_ccc"),
     ({"start_min_points": 2}, "start_min_points"), ({"finest_level": -1}, "finest_level"),
     ({"window_neighbors": -1}, "window_neighbors"), ({"guide_max_points": 0}, "guide_max_points"),
     ({"lsm": "fast"}, "lsm"), ({"two_view": None}, "two_view"), ({"half_turn": 1}, "half_turn"),
     ({"frames": "both_ways"}, "frames"), ({"window_model": "flow"}, "window_model"),
     ({"window_per_point": "yes"}, "window_per_point"), ({"start_lsm": None}, "start_lsm"),
     ({"start_min_matches": 4}, "start_min_matches"), ({"rematch_start": 0}, "rematch_start"),
     ({"search_below": -1}, "search_below"), ({"search_below_finest": 0.5}, "search_below_finest"),
     ({"search_step": 0.0}, "search_step"), ({"search_max_positions": 0}, "search_max_positions"),
     ({"search_min_ccc": 2.0}, "search_min_ccc"), ({"unique_px": -1.0}, "unique_px"),
     ({"seed_level": -1}, "seed_level"), ({"seed_level": 1.5}, "seed_level")],
)
def test_pair_options_are_validated(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PairOptions(**kwargs)


def test_arguments_are_validated(plane_pair):
    f1, f2, _ = plane_pair
    with pytest.raises(ValueError, match="top_size"):
        FeatureOptions(top_size=-1.0)
    with pytest.raises(ValueError, match="camera2"):
        match_pair(f1, f2, CAMERA, CAMERA.scaled(0.5), OPTIONS)
    with pytest.raises(ValueError, match="features1"):
        match_pair(f1.pyramid, f2, CAMERA, CAMERA, OPTIONS)
    with pytest.raises(ValueError, match="points"):
        ImageFeatures(f1.pyramid, f1.points[:-1])
    with pytest.raises(ValueError, match="gray"):
        prepare_image(np.zeros((4, 4, 3)))


# --------------------------------------------------------------------------- a real wide-baseline pair

MIDDLEBURY = Path("/work/shared/datasets/middlebury_templeSparseRing")


@pytest.mark.skipif(not MIDDLEBURY.is_dir(), reason="the shared Middlebury data set is not here")
def test_a_wide_baseline_pair_of_the_temple_ring():
    """templeSR0004 | templeSR0005: 23 degrees apart, 640 x 480 (the pair gave 15 LSM matches on
    the start level and no orientation before the search along the epipolar lines)."""
    from sfm.geometry.camera import read_cameras_txt
    from sfm.geometry.rigid import Rigid3 as R3

    camera = next(iter(read_cameras_txt(MIDDLEBURY / "cameras.txt").values()))
    poses = {}
    for line in (MIDDLEBURY / "gt" / "images.txt").read_text().splitlines():
        parts = line.split()
        if len(parts) == 10 and parts[9] in ("templeSR0004.png", "templeSR0005.png"):
            q = np.array(parts[1:5], float)
            poses[parts[9]] = R3.from_quaternion(q, np.array(parts[5:8], float))
    truth = poses["templeSR0005.png"] * poses["templeSR0004.png"].inverse()
    f1, f2 = (prepare_image(load_image(MIDDLEBURY / "images" / n)) for n in ("templeSR0004.png", "templeSR0005.png"))
    m = match_pair(f1, f2, camera, camera, PairOptions(), np.random.default_rng(0))
    assert 30 <= len(m) <= 200 and (m.index2 == -1).sum() >= 10
    n1, n2 = camera.cam_from_img(m.x1), camera.cam_from_img(m.x2)
    d = symmetric_epipolar_distance(essential_from_pose(truth), n1, n2, camera.focal, camera.focal)
    assert 0.05 < np.median(d) < 0.5 and (d > 2.0).mean() < 0.05
    assert (m.sigma <= PairOptions().lsm_level0.max_sigma).all() and (m.ccc >= 0.8).all()
