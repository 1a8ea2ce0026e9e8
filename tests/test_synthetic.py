"""Tests of the synthetic scene generator :mod:`sfm.synthetic`."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3, rotation_angle_deg, skew
from sfm.synthetic import (
    KINDS,
    LAYOUTS,
    MINIMAL_KINDS,
    NEAR_PLANAR_FRACTION,
    SMALL_BASELINE_FRACTION,
    SceneOptions,
    default_camera,
    make_pair,
    make_scene,
    random_minimal_problem,
)

CASES = [(kind, layout, motion) for kind, layout in itertools.product(KINDS, LAYOUTS) for motion in ("sideways", "forward")]


def scene_for(kind: str, layout: str, motion: str = "sideways", seed: int = 0, **kw):
    options = SceneOptions(n_cameras=kw.pop("n_cameras", 5), n_points=kw.pop("n_points", 150), kind=kind, layout=layout, motion=motion, **kw)
    return make_scene(options, seed)


def centers_of(scene) -> np.ndarray:
    return np.array([c.center for c in scene.cams_from_world])


def plane_residual(points: np.ndarray) -> float:
    """Largest distance of ``points (N, 3)`` to their least-squares plane."""
    centred = points - points.mean(axis=0)
    normal = np.linalg.svd(centred)[2][-1]
    return float(np.abs(centred @ normal).max())


def homography_transfer_error(x1n: np.ndarray, x2n: np.ndarray) -> float:
    """Largest transfer error of the homography fitted (DLT) to all correspondences."""
    h1 = np.hstack([x1n, np.ones((len(x1n), 1))])
    rows = []
    for p, (u, v) in zip(h1, x2n):
        rows.append(np.concatenate([np.zeros(3), -p, v * p]))
        rows.append(np.concatenate([p, np.zeros(3), -u * p]))
    H = np.linalg.svd(np.array(rows))[2][-1].reshape(3, 3)
    mapped = h1 @ H.T
    return float(np.abs(mapped[:, :2] / mapped[:, 2:] - x2n).max())


def epipolar_residuals(x1n: np.ndarray, x2n: np.ndarray, pose: Rigid3) -> np.ndarray:
    """``x2^T [t]x R x1`` for unit ``t``."""
    E = skew(pose.translation / np.linalg.norm(pose.translation)) @ pose.rotation
    h1 = np.hstack([x1n, np.ones((len(x1n), 1))])
    h2 = np.hstack([x2n, np.ones((len(x2n), 1))])
    return np.einsum("ni,ij,nj->n", h2, E, h1)


# --------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("kind,layout,motion", CASES)
def test_same_seed_same_scene_bit_for_bit(kind, layout, motion):
    a = scene_for(kind, layout, motion, seed=7, outlier_fraction=0.2)
    b = scene_for(kind, layout, motion, seed=np.random.default_rng(7), outlier_fraction=0.2)
    for name in ("points3D", "visible", "observations", "observations_true", "outlier"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=name.startswith("obs")), name
    for ca, cb in zip(a.cams_from_world, b.cams_from_world):
        assert np.array_equal(ca.rotation, cb.rotation) and np.array_equal(ca.translation, cb.translation)
    c = scene_for(kind, layout, motion, seed=8, outlier_fraction=0.2)
    assert np.abs(a.points3D - c.points3D).max() > 1e-3


def test_minimal_problem_deterministic():
    for kind in MINIMAL_KINDS:
        a, b = random_minimal_problem(3, 5, kind), random_minimal_problem(3, 5, kind)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
        assert np.array_equal(a[2].rotation, b[2].rotation) and np.array_equal(a[2].translation, b[2].translation)


# --------------------------------------------------------------------------- projections, visibility


@pytest.mark.parametrize("kind,layout,motion", CASES)
def test_observations_true_are_projections(kind, layout, motion):
    scene = scene_for(kind, layout, motion, seed=1)
    cam = scene.camera
    assert scene.points3D.shape == (150, 3) and scene.visible.shape == (150, 5)
    for v, pose in enumerate(scene.cams_from_world):
        x_cam = pose.apply(scene.points3D)
        uv = cam.img_from_cam(x_cam)
        inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= cam.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= cam.height - 0.5)
        expected = (x_cam[:, 2] > 0) & inside
        np.testing.assert_array_equal(scene.visible[:, v], expected)
        np.testing.assert_allclose(scene.observations_true[expected, v], uv[expected], rtol=0, atol=1e-9)
        assert np.isnan(scene.observations_true[~expected, v]).all()
        assert np.isnan(scene.observations[~expected, v]).all()
        assert np.isfinite(scene.observations[expected, v]).all()


@pytest.mark.parametrize("kind,layout,motion", CASES)
def test_every_point_in_min_visible_views(kind, layout, motion):
    scene = scene_for(kind, layout, motion, seed=2, min_visible=2)
    assert scene.visible.sum(axis=1).min() >= 2
    scene3 = scene_for(kind, layout, motion, seed=2, min_visible=3)
    assert scene3.visible.sum(axis=1).min() >= 3


def test_two_view_scene_sees_every_point_twice_in_range():
    scene = make_scene(SceneOptions(n_points=300, depth=(5.0, 9.0)), 4)
    assert scene.visible.all()
    pair = scene.pair(0, 1)
    assert len(pair.x1) == 300
    # the depth in the camera each point was drawn from is in the range
    depths = np.stack([c.apply(scene.points3D)[:, 2] for c in scene.cams_from_world], axis=1)
    in_range = (depths >= 5.0 - 1e-9) & (depths <= 9.0 + 1e-9)
    assert in_range.any(axis=1).all()
    # distances to both centres: depth times the ray length (at most 1.2 at the image corners) +- the baseline 1
    distances = np.linalg.norm(scene.points3D[:, None, :] - centers_of(scene)[None], axis=2)
    assert distances.min() > 5.0 - 1.0 and distances.max() < 1.2 * 9.0 + 1.0
    assert distances.min() < 5.5 and distances.max() > 8.5


def test_points_spread_over_the_image():
    scene = make_scene(SceneOptions(n_points=400, noise_px=0.0), 5)
    for v in range(2):
        uv = scene.observations_true[:, v]
        assert np.ptp(uv[:, 0]) > 0.5 * scene.camera.width
        assert np.ptp(uv[:, 1]) > 0.5 * scene.camera.height


# --------------------------------------------------------------------------- noise and outliers


@pytest.mark.parametrize("noise_px", [0.3, 1.0, 2.5])
def test_noise_std_matches(noise_px):
    scene = make_scene(SceneOptions(n_cameras=4, n_points=2000, noise_px=noise_px, outlier_fraction=0.1), 11)
    good = scene.visible & ~scene.outlier
    residual = (scene.observations - scene.observations_true)[good]
    assert residual.size > 8000
    std = residual.std(axis=0)
    assert np.all(np.abs(std / noise_px - 1.0) < 0.1)
    assert np.all(np.abs(residual.mean(axis=0)) < 0.1 * noise_px)


def test_zero_noise_is_exact():
    scene = make_scene(SceneOptions(n_points=100, noise_px=0.0), 3)
    np.testing.assert_array_equal(scene.observations, scene.observations_true)


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.6])
def test_outlier_fraction(fraction):
    scene = make_scene(SceneOptions(n_cameras=3, n_points=1000, noise_px=0.5, outlier_fraction=fraction), 12)
    n_visible = scene.visible.sum()
    measured = scene.outlier.sum() / n_visible
    assert abs(measured - fraction) < 0.02
    assert not (scene.outlier & ~scene.visible).any()
    bad = scene.observations[scene.outlier]
    cam = scene.camera
    assert (bad >= -0.5).all() and (bad[:, 0] <= cam.width - 0.5).all() and (bad[:, 1] <= cam.height - 0.5).all()
    # outliers are spread over the image, not near their true projection
    assert np.median(np.linalg.norm(bad - scene.observations_true[scene.outlier], axis=1)) > 100.0
    good = scene.visible & ~scene.outlier
    assert np.abs(scene.observations[good] - scene.observations_true[good]).max() < 6 * 0.5
    pair = scene.pair(0, 1)
    expected = ~(scene.outlier[pair.point_ids, 0] | scene.outlier[pair.point_ids, 1])
    np.testing.assert_array_equal(pair.inlier, expected)
    assert abs((1 - pair.inlier.mean()) - (1 - (1 - fraction) ** 2)) < 0.06


# --------------------------------------------------------------------------- scene kinds and layouts


@pytest.mark.parametrize("layout", LAYOUTS)
def test_planar_scene_is_planar(layout):
    for seed in range(5):
        planar = scene_for("planar", layout, seed=seed, n_points=300)
        assert plane_residual(planar.points3D) < 1e-9
        general = scene_for("general", layout, seed=seed, n_points=300)
        assert plane_residual(general.points3D) > 0.5


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("motion", ["sideways", "forward"])
def test_rotation_scene_shares_centre(layout, motion):
    scene = scene_for("rotation", layout, motion, seed=3)
    c = centers_of(scene)
    assert np.abs(c - c[0]).max() < 1e-9
    angles = [rotation_angle_deg(scene.relative_pose(0, k).rotation, np.eye(3)) for k in range(1, scene.n_views)]
    assert min(angles) > 0.1


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("baseline", [0.5, 2.0])
def test_consecutive_cameras_are_baseline_apart(layout, baseline):
    scene = scene_for("general", layout, seed=4, baseline=baseline)
    steps = np.linalg.norm(np.diff(centers_of(scene), axis=0), axis=1)
    np.testing.assert_allclose(steps, baseline, rtol=1e-12)


def test_ring_cameras_look_at_the_centre():
    for seed in range(3):
        scene = scene_for("general", "ring", seed=seed, n_cameras=12)
        c = centers_of(scene)
        axes = np.array([pose.rotation[2] for pose in scene.cams_from_world])
        # the point closest to all optical axes, by least squares; all axes go through it
        P = np.eye(3) - axes[:, :, None] * axes[:, None, :]
        centre = np.linalg.solve(P.sum(0), np.einsum("vij,vj->i", P, c))
        np.testing.assert_allclose(np.einsum("vij,vj->vi", P, centre - c), 0.0, atol=1e-9)
        radius = np.linalg.norm(c - centre, axis=1)
        np.testing.assert_allclose(radius, np.mean(SceneOptions().depth), rtol=1e-12)
        assert plane_residual(c) < 1e-9  # a circle: centres coplanar, with the centre
        assert plane_residual(np.vstack([c, centre])) < 1e-9


def test_ring_closes_with_many_cameras():
    scene = scene_for("general", "ring", n_cameras=40, baseline=3.0, n_points=100, seed=0)
    c = centers_of(scene)
    steps = np.linalg.norm(np.diff(c, axis=0), axis=1)
    np.testing.assert_allclose(steps, 2 * 8.0 * np.sin(np.pi / 40), rtol=1e-12)


@pytest.mark.parametrize("motion,axis", [("sideways", 0), ("forward", 2)])
def test_sequence_motion_direction(motion, axis):
    scene = scene_for("general", "sequence", motion, seed=6, n_cameras=10)
    c = centers_of(scene)
    for k in range(scene.n_views - 1):
        step = c[k + 1] - c[k]
        cam_axis = scene.cams_from_world[k].rotation[axis]  # camera axis in world coordinates
        cosine = step @ cam_axis / np.linalg.norm(step)
        assert cosine > np.cos(np.radians(5.0))
    # smooth: consecutive relative rotations are small
    for k in range(scene.n_views - 1):
        assert rotation_angle_deg(scene.relative_pose(k, k + 1).rotation, np.eye(3)) < 5.0


def test_random_layout_cameras_look_at_the_scene():
    scene = make_scene(SceneOptions(n_cameras=6, n_points=300, max_rotation_deg=0.0), 9)
    c = centers_of(scene)
    axes = np.array([pose.rotation[2] for pose in scene.cams_from_world])
    P = np.eye(3) - axes[:, :, None] * axes[:, None, :]
    target = np.linalg.solve(P.sum(0), np.einsum("vij,vj->i", P, c))
    np.testing.assert_allclose(np.einsum("vij,vj->vi", P, target - c), 0.0, atol=1e-9)
    # the world frame is generic, not the first camera's
    assert rotation_angle_deg(scene.cams_from_world[0].rotation, np.eye(3)) > 1.0


# --------------------------------------------------------------------------- relative poses and pairs


@pytest.mark.parametrize("kind,layout,motion", CASES)
def test_relative_pose_maps_camera_frames(kind, layout, motion):
    scene = scene_for(kind, layout, motion, seed=5)
    for i, j in [(0, 1), (1, 0), (0, 4), (3, 2)]:
        rel = scene.relative_pose(i, j)
        X = scene.points3D
        x_i = scene.cams_from_world[i].apply(X)
        x_j = scene.cams_from_world[j].apply(X)
        np.testing.assert_allclose(x_i @ rel.rotation.T + rel.translation, x_j, rtol=0, atol=1e-9)
        pair = scene.pair(i, j)
        np.testing.assert_array_equal(pair.cam2_from_cam1.rotation, rel.rotation)
        np.testing.assert_array_equal(pair.x1, scene.observations[pair.point_ids, i])
        np.testing.assert_array_equal(pair.x2_true, scene.observations_true[pair.point_ids, j])
        np.testing.assert_array_equal(pair.points3D, X[pair.point_ids])
        assert (scene.visible[pair.point_ids, i] & scene.visible[pair.point_ids, j]).all()
        assert len(pair.point_ids) == (scene.visible[:, i] & scene.visible[:, j]).sum()


@pytest.mark.parametrize("kind", ["general", "planar"])
@pytest.mark.parametrize("layout", LAYOUTS)
def test_epipolar_constraint_noise_free(kind, layout):
    scene = scene_for(kind, layout, seed=8)
    for i, j in [(0, 1), (1, 3)]:
        pair = scene.pair(i, j)
        assert len(pair.x1) > 20
        x1n, x2n = scene.camera.cam_from_img(pair.x1_true), scene.camera.cam_from_img(pair.x2_true)
        assert np.abs(epipolar_residuals(x1n, x2n, pair.cam2_from_cam1)).max() < 1e-10
        # with noise the constraint is broken, by about noise / focal
        noisy = epipolar_residuals(scene.camera.cam_from_img(pair.x1), scene.camera.cam_from_img(pair.x2), pair.cam2_from_cam1)
        assert 1e-5 < np.median(np.abs(noisy)) < 1e-2


def test_pair_index_validation():
    scene = make_scene(SceneOptions(n_cameras=3, n_points=50), 0)
    with pytest.raises(ValueError, match="j"):
        scene.pair(1, 1)
    with pytest.raises(ValueError, match="i"):
        scene.pair(3, 0)
    with pytest.raises(ValueError, match="j"):
        scene.relative_pose(0, -1)


# --------------------------------------------------------------------------- make_pair


@pytest.mark.parametrize("seed", range(10))
def test_make_pair_kinds(seed):
    general = make_pair("general", n_points=120, noise_px=0.0, rng=seed)
    assert general.x1.shape == (120, 2) and general.inlier.all()
    pose = general.cam2_from_cam1
    np.testing.assert_allclose(np.linalg.norm(pose.translation), 1.0, rtol=1e-12)
    assert 0.0 < rotation_angle_deg(pose.rotation, np.eye(3)) < 45.0
    x1n, x2n = general.camera.cam_from_img(general.x1), general.camera.cam_from_img(general.x2)
    assert np.abs(epipolar_residuals(x1n, x2n, pose)).max() < 1e-10

    planar = make_pair("planar", n_points=120, rng=seed)
    assert plane_residual(planar.points3D) < 1e-9
    np.testing.assert_allclose(np.linalg.norm(planar.cam2_from_cam1.translation), 1.0, rtol=1e-12)
    n1 = planar.camera.cam_from_img(planar.x1_true)
    n2 = planar.camera.cam_from_img(planar.x2_true)
    assert homography_transfer_error(n1, n2) < 1e-9

    rotation = make_pair("rotation", n_points=120, rng=seed)
    assert np.linalg.norm(rotation.cam2_from_cam1.translation) < 1e-12
    h1 = np.hstack([rotation.camera.cam_from_img(rotation.x1_true), np.ones((120, 1))]) @ rotation.cam2_from_cam1.rotation.T
    np.testing.assert_allclose(h1[:, :2] / h1[:, 2:], rotation.camera.cam_from_img(rotation.x2_true), rtol=0, atol=1e-12)


def test_make_pair_options():
    cam = Camera.pinhole(600.0, 620.0, 319.5, 239.5, 640, 480)
    pair = make_pair(n_points=80, noise_px=0.5, outlier_fraction=0.25, rng=1, camera=cam, baseline=0.3, depth=(2.0, 5.0))
    assert pair.camera is cam
    assert (pair.x1_true[:, 0] <= 639.5).all() and (pair.x1_true[:, 1] <= 479.5).all()
    np.testing.assert_allclose(np.linalg.norm(pair.cam2_from_cam1.translation), 0.3, rtol=1e-12)
    # the fraction is one of correspondences, exact: round(0.25 * 80) = 20 outliers
    assert (~pair.inlier).sum() == 20
    moved = np.linalg.norm(pair.x2 - pair.x2_true, axis=1)
    assert np.median(moved[~pair.inlier]) > 20 * np.median(moved[pair.inlier])
    with pytest.raises(ValueError, match="kind"):
        make_pair("cubic")


# --------------------------------------------------------------------------- minimal problems


@pytest.mark.parametrize("kind", MINIMAL_KINDS)
def test_minimal_problems(kind):
    camera = default_camera()
    half = np.array([camera.width / 2.0, camera.height / 2.0]) / 1000.0
    for seed in range(40):
        x1n, x2n, pose = random_minimal_problem(seed, 5, kind)
        assert x1n.shape == (5, 2) and x2n.shape == (5, 2)
        assert (np.abs(x1n) <= half + 1e-12).all()
        assert np.abs(epipolar_residuals(x1n, x2n, pose)).max() < 1e-10
        baseline = np.linalg.norm(pose.translation)
        angle = rotation_angle_deg(pose.rotation, np.eye(3))
        if kind == "small_baseline":
            np.testing.assert_allclose(baseline, SMALL_BASELINE_FRACTION * 8.0, rtol=1e-12)
        else:
            np.testing.assert_allclose(baseline, 1.0, rtol=1e-12)
        if kind == "forward":
            np.testing.assert_array_equal(pose.translation, [0.0, 0.0, -1.0])
            assert angle == 0.0
        elif kind == "sideways":
            np.testing.assert_array_equal(pose.translation, [-1.0, 0.0, 0.0])
            assert angle == 0.0
        else:
            assert 0.0 < angle < 25.0


def test_minimal_problem_planarity():
    # 6 points: a homography fits exactly only for the planar kind
    for seed in range(30):
        planar = homography_transfer_error(*random_minimal_problem(seed, 6, "planar")[:2])
        near = homography_transfer_error(*random_minimal_problem(seed, 6, "near_planar")[:2])
        general = homography_transfer_error(*random_minimal_problem(seed, 6, "general")[:2])
        assert planar < 1e-9
        assert 1e-9 < near < 10 * NEAR_PLANAR_FRACTION
        assert general > 1e-4


def test_minimal_problem_more_points_and_validation():
    x1n, x2n, _ = random_minimal_problem(0, 50)
    assert x1n.shape == (50, 2) and len(np.unique(x1n[:, 0])) == 50
    with pytest.raises(ValueError, match="kind"):
        random_minimal_problem(0, 5, "degenerate")
    with pytest.raises(ValueError, match="n"):
        random_minimal_problem(0, 0)


# --------------------------------------------------------------------------- option validation


@pytest.mark.parametrize(
    "name,value",
    [
        ("n_cameras", 1),
        ("n_cameras", 2.0),
        ("n_cameras", True),
        ("n_points", 0),
        ("kind", "spherical"),
        ("layout", "grid"),
        ("motion", "backward"),
        ("noise_px", -0.1),
        ("noise_px", float("nan")),
        ("outlier_fraction", 1.0),
        ("outlier_fraction", -0.01),
        ("depth", (5.0, 5.0)),
        ("depth", (-1.0, 5.0)),
        ("depth", (1.0, np.inf)),
        ("depth", 3.0),
        ("baseline", 0.0),
        ("baseline", -1.0),
        ("max_rotation_deg", 91.0),
        ("max_rotation_deg", -1.0),
        ("camera", "pinhole"),
        ("min_visible", 0),
        ("min_visible", 3),
    ],
)
def test_option_validation_names_the_field(name, value):
    with pytest.raises(ValueError, match=name):
        SceneOptions(**{name: value})


def test_defaults_and_infeasible_options():
    options = SceneOptions()
    assert (options.n_cameras, options.n_points, options.kind, options.layout) == (2, 200, "general", "random")
    assert options.noise_px == 1.0 and options.outlier_fraction == 0.0 and options.depth == (4.0, 12.0)
    np.testing.assert_array_equal(options.camera.K, [[1000.0, 0, 511.5], [0, 1000.0, 383.5], [0, 0, 1]])
    assert (options.camera.width, options.camera.height) == (1024, 768)
    with pytest.raises(ValueError, match="options"):
        make_scene("general", 0)
    # 30 cameras on a long straight-ish sideways path cannot all see one point
    with pytest.raises(ValueError, match="min_visible"):
        make_scene(SceneOptions(n_cameras=30, n_points=10, layout="sequence", baseline=5.0, min_visible=30), 0)
