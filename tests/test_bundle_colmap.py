"""Tests of sfm.bundle against pycolmap: conversion, same costs as Ceres, same pose covariances."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from sfm.bundle import (
    BundleOptions,
    bundle_adjust,
    colmap_bundle_adjust,
    colmap_pose_covariances,
    from_pycolmap,
    perturb_problem,
    problem_from_scene,
    to_pycolmap,
)
from sfm.geometry.camera import Camera
from sfm.synthetic import SceneOptions, make_scene


def problem_of(seed: int, n_cameras: int = 6, n_points: int = 200, noise_px: float = 1.0, **kw):
    scene = make_scene(SceneOptions(n_cameras=n_cameras, n_points=n_points, layout="sequence", noise_px=noise_px, **kw), seed)
    problem = problem_from_scene(scene)
    return perturb_problem(problem, np.random.default_rng(seed), rotation_deg=0.2, center_sigma=0.03, point_sigma=0.03)


def test_round_trip_through_a_reconstruction_keeps_everything():
    camera = Camera("RADIAL", 1024, 768, [950.0, 515.0, 380.0, -0.08, 0.01])
    problem = problem_of(0, camera=camera)
    rec = to_pycolmap(problem)
    assert rec.num_reg_images() == problem.n_images and rec.num_points3D() == problem.n_points
    # COLMAP's pixel convention: keypoints and principal point +0.5
    o = 17
    v, p = problem.image_index[o], problem.point_index[o]
    image = rec.images[int(v) + 1]
    xy = [pt.xy for pt in image.points2D if pt.point3D_id == p + 1]
    np.testing.assert_allclose(xy[0], problem.pixels[o] + 0.5, atol=1e-12)
    assert rec.cameras[1].params[1] == pytest.approx(camera.params[1] + 0.5)
    back, ids = from_pycolmap(rec)
    np.testing.assert_array_equal(ids.image_ids, np.arange(1, problem.n_images + 1))
    np.testing.assert_array_equal(ids.point3D_ids, np.arange(1, problem.n_points + 1))
    np.testing.assert_allclose(back.cameras[0].params, camera.params, atol=1e-12)
    np.testing.assert_allclose(back.points, problem.points, atol=1e-12)
    for a, b in zip(back.poses, problem.poses):
        np.testing.assert_allclose(a.matrix, b.matrix, atol=1e-12)
    # the same observations, possibly in another order
    key = lambda pr: np.lexsort((pr.image_index, pr.point_index))  # noqa: E731
    ka, kb = key(back), key(problem)
    np.testing.assert_array_equal(back.image_index[ka], problem.image_index[kb])
    np.testing.assert_array_equal(back.point_index[ka], problem.point_index[kb])
    np.testing.assert_allclose(back.pixels[ka], problem.pixels[kb], atol=1e-12)
    np.testing.assert_allclose(back.reprojection_residuals()[ka], problem.reprojection_residuals()[kb], atol=1e-9)


def test_weighted_problems_need_consent_to_lose_their_covariances():
    problem = problem_of(1, n_cameras=3, n_points=30)
    weighted = type(problem)(problem.cameras, problem.image_camera, problem.poses, problem.points, problem.image_index,
                             problem.point_index, problem.pixels, np.tile(np.eye(2), (problem.n_observations, 1, 1)))
    with pytest.raises(ValueError, match="covariances"):
        to_pycolmap(weighted)
    assert to_pycolmap(weighted, drop_covariances=True).num_points3D() == problem.n_points


@pytest.mark.parametrize("loss", ["trivial", "huber", "soft_l1", "cauchy"])
def test_costs_match_ceres_for_every_loss(loss):
    problem = problem_of(2, noise_px=2.0)  # residuals spread over both branches of the losses
    options = BundleOptions(loss=loss, loss_scale=1.5)
    ours = bundle_adjust(problem, options)
    ceres = colmap_bundle_adjust(problem, options)
    # Huber from this start converges slowly in both (IRLS weights on its linear branch):
    # both may stop at the iteration limit, at the same cost
    assert ours.success or ours.iterations == options.max_iterations
    assert ours.initial_cost == pytest.approx(ceres.initial_cost, rel=1e-10)
    assert ours.final_cost == pytest.approx(ceres.final_cost, rel=1e-6)
    np.testing.assert_allclose(ours.problem.points, ceres.problem.points, atol=1e-3)
    # the gauge is the same: pose 0 untouched by both
    np.testing.assert_allclose(ceres.problem.poses[0].matrix, problem.poses[0].matrix, atol=1e-12)


def test_intrinsics_and_fixed_parameters_match_ceres():
    camera = Camera("RADIAL", 1024, 768, [950.0, 515.0, 380.0, -0.08, 0.01])
    problem = problem_of(3, camera=camera)
    problem = problem.with_state(cameras=[Camera("RADIAL", 1024, 768, [960.0, 515.0, 380.0, -0.05, 0.0])])
    options = BundleOptions(refine_focal=True, refine_distortion=True, fixed_points=(0, 5, 9), fixed_poses=(2,))
    ours = bundle_adjust(problem, options)
    ceres = colmap_bundle_adjust(problem, options)
    assert ours.success and ceres.converged
    assert ours.final_cost == pytest.approx(ceres.final_cost, rel=1e-6)
    np.testing.assert_allclose(ours.problem.cameras[0].params, ceres.problem.cameras[0].params, rtol=1e-5)
    np.testing.assert_allclose(ceres.problem.points[[0, 5, 9]], problem.points[[0, 5, 9]], atol=1e-12)
    np.testing.assert_allclose(ceres.problem.poses[2].matrix, problem.poses[2].matrix, atol=1e-12)
    assert "held fixed by the caller" in ours.gauge.description


@pytest.mark.parametrize("seed", range(3))
def test_pose_covariances_match_pycolmap(seed):
    problem = problem_of(10 + seed, n_cameras=7, n_points=250)
    options = BundleOptions(compute_covariance=True, covariance_a_posteriori=False)
    ours = bundle_adjust(problem, options)
    ceres = colmap_bundle_adjust(problem, options)
    theirs = colmap_pose_covariances(ceres, ours.pose_fixed)
    assert theirs[0] is None  # image 0 is the fixed pose of the gauge, in both
    for v in range(1, problem.n_images):
        free = ~ours.pose_fixed[v]
        mine = np.diag(ours.covariance.poses[v])[free]
        other = np.diag(theirs[v])[free]
        np.testing.assert_allclose(mine, other, rtol=0.01)
        np.testing.assert_allclose(ours.covariance.poses[v], theirs[v], rtol=0.02, atol=1e-3 * np.abs(theirs[v]).max())
    assert pycolmap.__version__.startswith("4.2")


def test_pycolmap_bundle_adjustment_solves_the_same_problem():
    """``pycolmap.bundle_adjustment`` on ``to_pycolmap(problem)`` reaches our minimum, in our gauge."""
    problem = problem_of(4)
    ours = bundle_adjust(problem)
    rec = to_pycolmap(problem)
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = False
    options.refine_extra_params = False
    pycolmap.bundle_adjustment(rec, options)
    theirs, _ = from_pycolmap(rec)
    cost = 0.5 * float(np.sum(theirs.reprojection_residuals() ** 2))
    assert cost == pytest.approx(ours.final_cost, rel=1e-6)
    for a, b in zip(theirs.poses, ours.problem.poses):
        np.testing.assert_allclose(a.matrix, b.matrix, atol=1e-5)
