"""Tests of sfm.bundle: Jacobians, losses, convergence, gauge, fixed parameters, intrinsics, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from sfm.bundle import BundleOptions, BundleProblem, bundle_adjust, perturb_problem, problem_from_scene
from sfm.estimators.losses import LOSSES, evaluate_loss
from sfm.bundle.normal import State, build_layout, linearize, normal_equations, residuals, whitening
from sfm.geometry.camera import Camera
from sfm.geometry.rigid import rotation_angle_deg, so3_exp
from sfm.synthetic import SceneOptions, make_scene

SEEDS = range(4)


def scene_problem(seed: int, n_cameras: int = 5, n_points: int = 80, noise_px: float = 0.0, camera: Camera | None = None, **kw):
    """A sequence scene and its problem (noisy observations unless ``noise_px`` is 0)."""
    opts = dict(n_cameras=n_cameras, n_points=n_points, layout="sequence", noise_px=noise_px, **kw)
    if camera is not None:
        opts["camera"] = camera
    scene = make_scene(SceneOptions(**opts), seed)
    return scene, problem_from_scene(scene, noise_free=noise_px == 0.0)


def radial_camera() -> Camera:
    return Camera("RADIAL", 1024, 768, [950.0, 515.0, 380.0, -0.08, 0.01])


def opencv_camera() -> Camera:
    return Camera("OPENCV", 1024, 768, [980.0, 1010.0, 500.0, 390.0, -0.1, 0.02, 1e-3, -5e-4])


def layout_of(problem: BundleProblem, free_intrinsics, whiten=None):
    n = problem.n_observations
    return build_layout(
        problem.n_images,
        problem.n_points,
        np.arange(n),
        problem.image_index,
        problem.point_index,
        problem.pixels,
        whiten,
        problem.image_camera,
        free_intrinsics,
        np.zeros((problem.n_images, 6), dtype=bool),
        np.ones((problem.n_points, 3)),
    )


def state_of(problem: BundleProblem) -> State:
    return State(problem.rotations(), problem.translations(), np.array(problem.points), problem.cameras)


def random_covariances(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 2, 2) anisotropic covariances, standard deviations 0.2 to 2 px, random orientation."""
    sd = rng.uniform(0.2, 2.0, (n, 2))
    angle = rng.uniform(0, np.pi, n)
    c, s = np.cos(angle), np.sin(angle)
    Rm = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return Rm @ (sd[:, :, None] ** 2 * np.eye(2)) @ np.swapaxes(Rm, 1, 2)


# ---------------------------------------------------------------------- Jacobians


def _whitened(layout, state):
    _, _, r = residuals(layout, state, "trivial", 1.0)
    if layout.whiten is None:
        return r
    a, b, c = layout.whiten
    return np.stack([a * r[0], b * r[0] + c * r[1]])


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("camera", [None, "radial", "opencv"])
def test_jacobians_equal_central_differences(seed, camera):
    rng = np.random.default_rng(seed)
    cam = {None: None, "radial": radial_camera(), "opencv": opencv_camera()}[camera]
    _, problem = scene_problem(seed, n_cameras=3, n_points=15, noise_px=1.0, camera=cam)
    problem = perturb_problem(problem, rng, rotation_deg=0.5, center_sigma=0.05, point_sigma=0.05)
    free = [np.arange(len(problem.cameras[0].params))]
    whiten = whitening(random_covariances(rng, problem.n_observations))
    layout = layout_of(problem, free, whiten)
    state = state_of(problem)
    lin = linearize(layout, state, "trivial", 1.0)
    np.testing.assert_allclose(lin.r, _whitened(layout, state), rtol=1e-12, atol=1e-9)
    h = 1e-6
    obs = np.arange(problem.n_observations)
    for v in range(problem.n_images):
        mine = obs[layout.img == v]
        for k in range(6):
            d = np.zeros(6)
            d[k] = h
            plus = State(state.R.copy(), state.t.copy(), state.X, state.cameras)
            minus = State(state.R.copy(), state.t.copy(), state.X, state.cameras)
            plus.R[v] = so3_exp(d[:3]) @ state.R[v]
            minus.R[v] = so3_exp(-d[:3]) @ state.R[v]
            plus.t[v] = state.t[v] + d[3:]
            minus.t[v] = state.t[v] - d[3:]
            fd = (_whitened(layout, plus) - _whitened(layout, minus)) / (2 * h)
            np.testing.assert_allclose(lin.Jc[:, k, mine], fd[:, mine], rtol=1e-5, atol=1e-4 * np.abs(fd).max())
    for p in range(problem.n_points):
        mine = obs[layout.pt == p]
        for j in range(3):
            Xp, Xm = state.X.copy(), state.X.copy()
            Xp[p, j] += h
            Xm[p, j] -= h
            fd = (_whitened(layout, State(state.R, state.t, Xp, state.cameras)) - _whitened(layout, State(state.R, state.t, Xm, state.cameras))) / (2 * h)
            np.testing.assert_allclose(lin.Jp[:, j, mine], fd[:, mine], rtol=1e-5, atol=1e-4 * np.abs(fd).max())
    base = problem.cameras[0]
    for i in range(len(base.params)):
        step = h * max(1.0, abs(base.params[i]))
        pp, pm = np.array(base.params), np.array(base.params)
        pp[i] += step
        pm[i] -= step
        cp = Camera(base.model, base.width, base.height, pp)
        cm = Camera(base.model, base.width, base.height, pm)
        fd = (_whitened(layout, State(state.R, state.t, state.X, (cp,))) - _whitened(layout, State(state.R, state.t, state.X, (cm,)))) / (2 * step)
        np.testing.assert_allclose(lin.Jc[:, 6 + i], fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())


@pytest.mark.parametrize("loss", LOSSES)
def test_robust_gradient_equals_central_differences_of_the_cost(loss):
    rng = np.random.default_rng(3)
    _, problem = scene_problem(3, n_cameras=3, n_points=20, noise_px=2.0, outlier_fraction=0.1)
    problem = perturb_problem(problem, rng, rotation_deg=0.2, center_sigma=0.02, point_sigma=0.02)
    layout = layout_of(problem, [np.array([], dtype=np.int64)])
    state = state_of(problem)
    normal = normal_equations(layout, linearize(layout, state, loss, 1.5))
    h = 1e-6
    for v, k in [(1, 0), (1, 4), (2, 2), (2, 5)]:
        d = np.zeros(6)
        d[k] = h
        costs = []
        for sign in (1, -1):
            R, t = state.R.copy(), state.t.copy()
            R[v] = so3_exp(sign * d[:3]) @ R[v]
            t[v] = t[v] + sign * d[3:]
            costs.append(residuals(layout, State(R, t, state.X, state.cameras), loss, 1.5)[0])
        fd = (costs[0] - costs[1]) / (2 * h)
        assert normal.g_c[6 * v + k] == pytest.approx(fd, rel=1e-5, abs=1e-6 * abs(normal.g_c).max())
    for p, j in [(0, 0), (5, 2), (11, 1)]:
        costs = []
        for sign in (1, -1):
            X = state.X.copy()
            X[p, j] += sign * h
            costs.append(residuals(layout, State(state.R, state.t, X, state.cameras), loss, 1.5)[0])
        fd = (costs[0] - costs[1]) / (2 * h)
        assert normal.g_p[j, p] == pytest.approx(fd, rel=1e-5, abs=1e-6 * abs(normal.g_p).max())


# ---------------------------------------------------------------------- losses


def test_losses_have_ceres_values_and_derivatives():
    a = 2.0
    s = np.array([0.0, 0.5, 3.9, 4.0, 4.1, 25.0, 1e4])
    expected = {
        "trivial": s,
        "huber": np.where(s <= a * a, s, 2 * a * np.sqrt(s) - a * a),
        "soft_l1": 2 * a * a * (np.sqrt(1 + s / (a * a)) - 1),
        "cauchy": a * a * np.log1p(s / (a * a)),
    }
    h = 1e-6
    for loss in LOSSES:
        rho, weight = evaluate_loss(loss, a, s)
        np.testing.assert_allclose(rho, expected[loss], rtol=1e-12)
        sp = s + h
        sm = np.maximum(s - h, 0.0)
        fd = (evaluate_loss(loss, a, sp)[0] - evaluate_loss(loss, a, sm)[0]) / (sp - sm)
        np.testing.assert_allclose(weight, fd, rtol=1e-5)
        assert np.all(weight > 0) and np.all(weight <= 1)


# ---------------------------------------------------------------------- convergence


@pytest.mark.parametrize("seed", SEEDS)
def test_cost_and_gradient_vanish_at_the_noise_free_truth(seed):
    _, problem = scene_problem(seed, n_cameras=6, n_points=120)
    layout = layout_of(problem, [np.array([], dtype=np.int64)])
    state = state_of(problem)
    lin = linearize(layout, state, "trivial", 1.0)
    normal = normal_equations(layout, lin)
    assert 0.0 <= lin.cost < 1e-18
    assert np.abs(normal.g_c).max() < 1e-8
    assert np.abs(normal.g_p).max() < 1e-8
    result = bundle_adjust(problem, BundleOptions(gradient_tolerance=1e-7))
    assert result.success
    assert result.iterations == 0
    assert result.final_cost < 1e-18 and result.rms_px < 1e-9


@pytest.mark.parametrize("seed", SEEDS)
def test_noise_free_problem_converges_back_to_the_truth(seed):
    _, truth = scene_problem(seed, n_cameras=6, n_points=150)
    start = perturb_problem(truth, np.random.default_rng(seed), rotation_deg=0.3, center_sigma=0.05, point_sigma=0.05, keep_images=[0, 1])
    result = bundle_adjust(start, BundleOptions(function_tolerance=1e-14))
    assert result.success
    assert result.initial_cost > 1e3
    assert result.final_cost < 1e-12
    # image 0 and t_x of image 1 held the datum at the true values (image 1 was not perturbed)
    scale = np.linalg.norm(truth.poses[1].center - truth.poses[0].center)
    for est, true in zip(result.problem.poses, truth.poses):
        assert rotation_angle_deg(est.rotation, true.rotation) < 1e-6
        assert np.linalg.norm(est.center - true.center) < 1e-7 * scale
    np.testing.assert_allclose(result.problem.points, truth.points, atol=1e-7 * scale)


@pytest.mark.parametrize("solver", ["dense", "sparse", "cg"])
def test_linear_solvers_reach_the_same_solution(solver):
    _, problem = scene_problem(2, n_cameras=6, n_points=150, noise_px=1.0)
    start = perturb_problem(problem, np.random.default_rng(2), rotation_deg=0.2, center_sigma=0.03, point_sigma=0.03)
    reference = bundle_adjust(start, BundleOptions(linear_solver="dense", function_tolerance=1e-12))
    result = bundle_adjust(start, BundleOptions(linear_solver=solver, function_tolerance=1e-12))
    assert result.success
    assert result.final_cost == pytest.approx(reference.final_cost, rel=1e-9)
    np.testing.assert_allclose(result.problem.points, reference.problem.points, atol=1e-6)


# ---------------------------------------------------------------------- gauge and fixed parameters


def test_two_cams_gauge_fixes_first_pose_and_one_coordinate_of_the_second():
    _, problem = scene_problem(1, n_cameras=5, n_points=100, noise_px=1.0)
    start = perturb_problem(problem, np.random.default_rng(1), rotation_deg=0.3, center_sigma=0.05, point_sigma=0.05)
    result = bundle_adjust(start, BundleOptions())
    gauge = result.gauge
    assert gauge.kind == "two_cams"
    assert [p for p in gauge.fixed_pose_params if p[0] == 0] == [(0, k) for k in range(6)]
    (v1, k1), = [p for p in gauge.fixed_pose_params if p[0] != 0]
    assert v1 == 1 and 3 <= k1 <= 5
    centre_in_0 = start.poses[0].translation - start.poses[0].rotation @ start.poses[1].rotation.T @ start.poses[1].translation
    assert k1 - 3 == int(np.argmax(np.abs(centre_in_0)))
    np.testing.assert_array_equal(result.problem.poses[0].rotation, start.poses[0].rotation)
    np.testing.assert_array_equal(result.problem.poses[0].translation, start.poses[0].translation)
    assert result.problem.poses[1].translation[k1 - 3] == start.poses[1].translation[k1 - 3]
    assert f"image {v1}" in gauge.description and "image 0" in gauge.description
    assert result.pose_fixed.sum() == 7 and result.n_unknowns == 6 * 5 - 7 + 3 * 100


def test_seven_points_gauge_fixes_seven_point_coordinates():
    _, problem = scene_problem(4, n_cameras=5, n_points=100, noise_px=0.5)
    start = perturb_problem(problem, np.random.default_rng(4), rotation_deg=0.2, center_sigma=0.03, point_sigma=0.03)
    result = bundle_adjust(start, BundleOptions(gauge="seven_points", compute_covariance=True))
    assert result.success
    coords = result.gauge.fixed_point_coords
    assert len(coords) == 7 and len({p for p, _ in coords}) == 3
    for p, axis in coords:
        assert result.problem.points[p, axis] == start.points[p, axis]
        assert result.covariance.points[p, axis, axis] == 0.0
    assert not result.pose_fixed.any()
    # all poses are free, with finite positive variances
    assert np.all(np.diagonal(result.covariance.poses, axis1=1, axis2=2) > 0)
    # the same minimum as with the two_cams gauge: the cost does not depend on the datum
    other = bundle_adjust(start, BundleOptions())
    assert result.final_cost == pytest.approx(other.final_cost, rel=1e-7)


def test_fixed_poses_points_and_cameras_stay_fixed():
    _, problem = scene_problem(5, n_cameras=5, n_points=80, noise_px=1.0)
    start = perturb_problem(problem, np.random.default_rng(5), rotation_deg=0.2, center_sigma=0.03, point_sigma=0.03)
    result = bundle_adjust(start, BundleOptions(fixed_poses=(2, 3), fixed_points=(0, 7), gauge="none", refine_focal=True, fixed_cameras=(0,)))
    assert result.success and result.gauge.kind == "none"
    for v in (2, 3):
        np.testing.assert_array_equal(result.problem.poses[v].translation, start.poses[v].translation)
    for p in (0, 7):
        np.testing.assert_array_equal(result.problem.points[p], start.points[p])
    np.testing.assert_array_equal(result.problem.cameras[0].params, start.cameras[0].params)
    assert result.n_unknowns == 6 * 3 + 3 * 78
    moved = [np.linalg.norm(a.center - b.center) for a, b in zip(result.problem.poses, start.poses)]
    assert moved[0] > 0 and moved[4] > 0


def test_two_fixed_poses_add_no_gauge():
    _, problem = scene_problem(5, n_cameras=4, n_points=60, noise_px=1.0)
    result = bundle_adjust(problem, BundleOptions(fixed_poses=(0, 3)))
    assert result.gauge.fixed_pose_params == () and "2 pose(s)" in result.gauge.description


@pytest.mark.parametrize("seed", SEEDS)
def test_shared_intrinsics_are_recovered(seed):
    camera = radial_camera()
    _, truth = scene_problem(seed, n_cameras=6, n_points=200, camera=camera)
    wrong = Camera("RADIAL", 1024, 768, camera.params * np.array([1.02, 1.0, 1.0, 0.5, 0.0]) + np.array([0, 4.0, -3.0, 0, 0]))
    start = perturb_problem(truth, np.random.default_rng(seed), rotation_deg=0.1, center_sigma=0.01, point_sigma=0.01, keep_images=[0, 1])
    start = start.with_state(cameras=[wrong])
    options = BundleOptions(refine_focal=True, refine_principal_point=True, refine_distortion=True, function_tolerance=1e-14)
    result = bundle_adjust(start, options)
    assert result.success and result.final_cost < 1e-10
    np.testing.assert_allclose(result.problem.cameras[0].params, camera.params, rtol=1e-6, atol=1e-8)


def test_per_image_intrinsics_are_recovered():
    _, truth = scene_problem(7, n_cameras=5, n_points=200)
    rng = np.random.default_rng(7)
    true_cams = [Camera.pinhole(1000 + 10 * v, 1000 - 5 * v, 511.5 + v, 383.5 - v, 1024, 768, v + 1) for v in range(5)]
    # re-observe with per-image cameras
    x_cam = np.einsum("nij,nj->ni", truth.rotations()[truth.image_index], truth.points[truth.point_index]) + truth.translations()[truth.image_index]
    pixels = np.vstack([true_cams[v].img_from_cam(x_cam[o : o + 1]) for o, v in enumerate(truth.image_index)])
    truth = BundleProblem(tuple(true_cams), np.arange(5), truth.poses, truth.points, truth.image_index, truth.point_index, pixels)
    wrong = [Camera.pinhole(*(c.params * [*rng.uniform(0.99, 1.01, 2), 1, 1]), 1024, 768, c.camera_id) for c in true_cams]
    start = truth.with_state(cameras=wrong)
    result = bundle_adjust(start, BundleOptions(refine_focal=True, function_tolerance=1e-14, fixed_poses=(0,)))
    assert result.success and result.final_cost < 1e-10
    for est, true, w in zip(result.problem.cameras, true_cams, wrong):
        np.testing.assert_allclose(est.focal, true.focal, rtol=1e-7)
        np.testing.assert_array_equal(est.principal_point, w.principal_point)  # not refined
        assert est.camera_id == true.camera_id


# ---------------------------------------------------------------------- bad input


def test_observations_of_unknown_points_or_images_are_refused():
    _, problem = scene_problem(0, n_cameras=3, n_points=20)
    args = dict(cameras=problem.cameras, image_camera=problem.image_camera, poses=problem.poses, points=problem.points,
                image_index=problem.image_index, point_index=problem.point_index, pixels=problem.pixels)
    bad = problem.point_index.copy()
    bad[4] = 20
    with pytest.raises(ValueError, match="point_index: .*unknown point.*observation 4 refers to point 20"):
        BundleProblem(**{**args, "point_index": bad})
    bad = problem.image_index.copy()
    bad[2] = -1
    with pytest.raises(ValueError, match="image_index: .*unknown image.*observation 2"):
        BundleProblem(**{**args, "image_index": bad})
    with pytest.raises(ValueError, match="image_camera: image 1 refers to unknown camera 3"):
        BundleProblem(**{**args, "image_camera": np.array([0, 3, 0])})


def test_non_finite_values_are_refused():
    _, problem = scene_problem(0, n_cameras=3, n_points=20)
    args = dict(cameras=problem.cameras, image_camera=problem.image_camera, poses=problem.poses, points=problem.points,
                image_index=problem.image_index, point_index=problem.point_index, pixels=problem.pixels)
    pixels = problem.pixels.copy()
    pixels[3, 1] = np.nan
    with pytest.raises(ValueError, match="pixels: 1 row.*NaN or infinite.*index 3"):
        BundleProblem(**{**args, "pixels": pixels})
    points = problem.points.copy()
    points[5, 0] = np.inf
    with pytest.raises(ValueError, match="points: 1 row.*index 5"):
        BundleProblem(**{**args, "points": points})
    cov = np.tile(np.eye(2), (problem.n_observations, 1, 1))
    cov[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="covariances: 1 matrix.*NaN.*observation 1"):
        BundleProblem(**{**args, "covariances": cov})
    cov[1] = [[1.0, 2.0], [2.0, 1.0]]
    with pytest.raises(ValueError, match="covariances: .*not positive definite.*observation 1"):
        BundleProblem(**{**args, "covariances": cov})


def test_fewer_observations_than_unknowns_is_refused():
    # 3 images and 3 points seen in all: 18 equations for 3 * 6 - 7 + 3 * 3 = 20 unknowns
    _, problem = scene_problem(0, n_cameras=3, n_points=3, min_visible=3)
    assert problem.n_observations == 9
    with pytest.raises(ValueError, match="problem: 9 observations give 18 equations for 20 unknowns"):
        bundle_adjust(problem)
    # with 5 points: 30 equations for 26 unknowns, solvable
    _, problem = scene_problem(0, n_cameras=3, n_points=5, min_visible=3)
    assert bundle_adjust(problem).redundancy == 4


def test_too_few_observations_per_point_or_image_is_refused():
    _, problem = scene_problem(0, n_cameras=4, n_points=30)
    drop = np.flatnonzero(problem.point_index == 3)[1:]
    keep = np.ones(problem.n_observations, dtype=bool)
    keep[drop] = False
    with pytest.raises(ValueError, match="free point.*fewer than 2 observations.*point 3"):
        bundle_adjust(problem.subset(keep))
    points = problem.points.copy()
    points[2] = 2 * problem.poses[0].center - points[2]  # mirrored behind camera 0
    with pytest.raises(ValueError, match="behind their camera"):
        bundle_adjust(problem.with_state(points=points))


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="loss: must be one of"):
        BundleOptions(loss="tukey")
    with pytest.raises(ValueError, match="gauge: must be one of"):
        BundleOptions(gauge="free")
    with pytest.raises(ValueError, match="loss_scale"):
        BundleOptions(loss_scale=0)
    with pytest.raises(ValueError, match="max_iterations"):
        BundleOptions(max_iterations=0)
    _, problem = scene_problem(0, n_cameras=3, n_points=20)
    with pytest.raises(ValueError, match="fixed_poses: unknown image 3"):
        bundle_adjust(problem, BundleOptions(fixed_poses=(3,)))


def test_no_convergence_returns_the_state_with_the_reason():
    _, problem = scene_problem(6, n_cameras=5, n_points=80, noise_px=1.0)
    start = perturb_problem(problem, np.random.default_rng(6), rotation_deg=1.0, center_sigma=0.2, point_sigma=0.2)
    result = bundle_adjust(start, BundleOptions(max_iterations=2))
    assert not result.success
    assert "maximum of 2 iterations" in result.message
    assert result.iterations == 2
    assert result.final_cost < result.initial_cost
    assert np.isfinite(result.problem.points).all()
    full = bundle_adjust(start)
    assert full.success and full.final_cost < result.final_cost
