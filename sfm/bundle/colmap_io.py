"""Conversion of a :class:`~sfm.bundle.problem.BundleProblem` to and from ``pycolmap.Reconstruction``,
and the same bundle adjustment run by pycolmap (Ceres) for comparison.

Identifiers: camera ``k`` becomes COLMAP camera (and trivial rig) ``k + 1``, image ``v``
becomes image (and trivial frame) ``v + 1`` named ``image{v}``, point ``p`` becomes 3D point
``p + 1``; the keypoints of image ``v`` are its observations in the problem's order.
Pixels and principal points are shifted by +0.5 into COLMAP's convention on the way out and
by -0.5 on the way back (:func:`sfm.conventions.to_colmap_pixels`, ``Camera.to_pycolmap``).

A reconstruction has no observation covariances: :func:`to_pycolmap` refuses a weighted
problem unless told to drop them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from sfm.bundle.problem import BundleProblem
from sfm.bundle.solver import BundleOptions
from sfm.conventions import from_colmap_pixels, to_colmap_pixels
from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3

#: Our loss names -> pycolmap.LossFunctionType names.
_COLMAP_LOSS = {"trivial": "TRIVIAL", "huber": "HUBER", "soft_l1": "SOFT_L1", "cauchy": "CAUCHY"}


@dataclass(frozen=True)
class ColmapIds:
    """COLMAP identifiers of the cameras, images and points of a problem read by :func:`from_pycolmap`.

    Attributes
    ----------
    camera_ids : (K,) COLMAP camera id of each camera
    image_ids : (V,) COLMAP image id of each image
    point3D_ids : (P,) COLMAP 3D point id of each point
    """

    camera_ids: np.ndarray
    image_ids: np.ndarray
    point3D_ids: np.ndarray


def to_pycolmap(problem: BundleProblem, *, drop_covariances: bool = False):
    """The problem as a ``pycolmap.Reconstruction`` (see the module docstring for the ids).

    Parameters
    ----------
    problem : the problem
    drop_covariances : convert a weighted problem anyway, losing its covariances

    Returns
    -------
    pycolmap.Reconstruction with every image registered at its pose
    """
    import pycolmap

    if not isinstance(problem, BundleProblem):
        raise ValueError(f"problem: must be a BundleProblem, got {type(problem).__name__}")
    if problem.covariances is not None and not drop_covariances:
        raise ValueError("problem: has observation covariances, which a pycolmap.Reconstruction cannot hold; pass drop_covariances=True")
    rec = pycolmap.Reconstruction()
    for k, cam in enumerate(problem.cameras):
        rec.add_camera_with_trivial_rig(Camera(cam.model, cam.width, cam.height, cam.params, k + 1).to_pycolmap())
    order = np.argsort(problem.image_index, kind="stable")
    starts = np.searchsorted(problem.image_index[order], np.arange(problem.n_images + 1))
    keypoint = np.empty(problem.n_observations, dtype=np.int64)
    colmap_xy = to_colmap_pixels(problem.pixels)
    for v, pose in enumerate(problem.poses):
        obs = order[starts[v] : starts[v + 1]]
        keypoint[obs] = np.arange(len(obs))
        image = pycolmap.Image(
            name=f"image{v}", keypoints=colmap_xy[obs], camera_id=int(problem.image_camera[v]) + 1, image_id=v + 1
        )
        rec.add_image_with_trivial_frame(image, pose.to_pycolmap())
    by_point = np.argsort(problem.point_index, kind="stable")
    pstarts = np.searchsorted(problem.point_index[by_point], np.arange(problem.n_points + 1))
    image_ids = problem.image_index + 1
    for p in range(problem.n_points):
        obs = by_point[pstarts[p] : pstarts[p + 1]]
        track = pycolmap.Track([pycolmap.TrackElement(int(image_ids[o]), int(keypoint[o])) for o in obs])
        point = pycolmap.Point3D()
        point.xyz = problem.points[p]
        point.track = track
        rec.add_point3D_with_id(p + 1, point)
    return rec


def from_pycolmap(rec) -> tuple[BundleProblem, ColmapIds]:
    """A problem from a ``pycolmap.Reconstruction``: its cameras, posed images, 3D points and their tracks.

    Parameters
    ----------
    rec : pycolmap.Reconstruction; images without a pose are left out (ValueError when a
        track refers to one)

    Returns
    -------
    problem : cameras sorted by camera id, images by image id, points by point id; the
        observations are the 2D points of the tracks, shifted to our pixel convention
    ids : the COLMAP identifiers in the same order
    """
    camera_ids = np.array(sorted(rec.cameras), dtype=np.int64)
    cameras = tuple(Camera.from_pycolmap(rec.cameras[int(c)]) for c in camera_ids)
    cam_index = {int(c): k for k, c in enumerate(camera_ids)}
    image_ids = np.array(sorted(i for i, im in rec.images.items() if im.has_pose), dtype=np.int64)
    if len(image_ids) == 0:
        raise ValueError("rec: no registered image")
    image_pos = {int(i): v for v, i in enumerate(image_ids)}
    point_ids = np.array(sorted(rec.point3D_ids()), dtype=np.int64)
    points = np.array([rec.points3D[int(p)].xyz for p in point_ids], dtype=np.float64).reshape(-1, 3)
    poses, image_camera = [], []
    img_idx, pt_idx, xy = [], [], []
    for p, pid in enumerate(point_ids):
        for el in rec.points3D[int(pid)].track.elements:
            if el.image_id not in image_pos:
                raise ValueError(f"rec: point {int(pid)} is observed in image {el.image_id}, which has no pose")
            img_idx.append(image_pos[el.image_id])
            pt_idx.append(p)
            xy.append(rec.images[el.image_id].points2D[el.point2D_idx].xy)
    for i in image_ids:
        image = rec.images[int(i)]
        poses.append(Rigid3.from_pycolmap(image.cam_from_world()))
        image_camera.append(cam_index[int(image.camera_id)])
    problem = BundleProblem(
        cameras=cameras,
        image_camera=np.array(image_camera, dtype=np.int64),
        poses=tuple(poses),
        points=points,
        image_index=np.array(img_idx, dtype=np.int64),
        point_index=np.array(pt_idx, dtype=np.int64),
        pixels=from_colmap_pixels(np.array(xy, dtype=np.float64).reshape(-1, 2)),
    )
    return problem, ColmapIds(camera_ids, image_ids, point_ids)


def _state_from_reconstruction(problem: BundleProblem, rec) -> BundleProblem:
    """``problem`` with the cameras, poses and points of ``rec`` (made by :func:`to_pycolmap`)."""
    cameras = [Camera.from_pycolmap(rec.cameras[k + 1]) for k in range(len(problem.cameras))]
    cameras = [Camera(c.model, c.width, c.height, c.params, old.camera_id) for c, old in zip(cameras, problem.cameras)]
    poses = [Rigid3.from_pycolmap(rec.images[v + 1].cam_from_world()) for v in range(problem.n_images)]
    points = np.array([rec.points3D[p + 1].xyz for p in range(problem.n_points)], dtype=np.float64).reshape(-1, 3)
    return problem.with_state(poses=poses, points=points, cameras=cameras)


def colmap_options(options: BundleOptions):
    """``(pycolmap.BundleAdjustmentOptions, gauge)`` doing what ``options`` asks of our solver.

    Same loss and scale, same refined intrinsic groups (focal length, principal point,
    extra = distortion), poses and points refined or not, and Ceres' iteration limit set to
    ``options.max_iterations``; Ceres' own convergence tolerances are kept (pycolmap's
    defaults: gradient 1e-4, function and parameter tolerances off). Our robustness rounds
    (outlier removal) have no counterpart and must be off.
    """
    import pycolmap

    if options.outlier_threshold is not None:
        raise ValueError("options: outlier_threshold has no pycolmap counterpart; set it to None")
    if options.gauge == "seven_points":
        raise ValueError("options: gauge 'seven_points' has no pycolmap counterpart (THREE_POINTS fixes 9 coordinates)")
    ba = pycolmap.BundleAdjustmentOptions()
    ba.print_summary = False
    ba.refine_focal_length = options.refine_focal
    ba.refine_principal_point = options.refine_principal_point
    ba.refine_extra_params = options.refine_distortion
    ba.refine_rig_from_world = options.refine_poses
    ba.refine_points3D = options.refine_points
    ba.ceres.loss_function_type = pycolmap.LossFunctionType(_COLMAP_LOSS[options.loss])
    ba.ceres.loss_function_scale = options.loss_scale
    ba.ceres.solver_options.max_num_iterations = options.max_iterations
    gauge = pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD if options.gauge == "two_cams" else pycolmap.BundleAdjustmentGauge.UNSPECIFIED
    return ba, gauge


def colmap_config(problem: BundleProblem, options: BundleOptions):
    """The ``pycolmap.BundleAdjustmentConfig`` of ``options`` for a reconstruction made by :func:`to_pycolmap`."""
    import pycolmap

    _, gauge = colmap_options(options)
    config = pycolmap.BundleAdjustmentConfig()
    for v in range(problem.n_images):
        config.add_image(v + 1)
    for v in options.fixed_poses:
        config.set_constant_rig_from_world_pose(int(v) + 1)
    for k in options.fixed_cameras:
        config.set_constant_cam_intrinsics(int(k) + 1)
    for p in options.fixed_points:
        config.add_constant_point(int(p) + 1)
    config.fix_gauge(gauge)
    return config


@dataclass(frozen=True)
class ColmapRun:
    """The outcome of :func:`colmap_bundle_adjust`.

    Attributes
    ----------
    problem : the problem at pycolmap's solution
    initial_cost, final_cost : Ceres' ``0.5 * sum rho(|r|^2)``, pixels squared
    iterations : Ceres' successful plus unsuccessful steps
    seconds : wall time of the solve alone
    converged : Ceres' termination type is CONVERGENCE
    message : Ceres' termination message
    reconstruction : the pycolmap.Reconstruction after the solve
    adjuster : the pycolmap.CeresBundleAdjuster (for ``pycolmap.estimate_ba_covariance``)
    """

    problem: BundleProblem
    initial_cost: float
    final_cost: float
    iterations: int
    seconds: float
    converged: bool
    message: str
    reconstruction: object
    adjuster: object


def colmap_bundle_adjust(problem: BundleProblem, options: BundleOptions | None = None) -> ColmapRun:
    """Solve ``problem`` with pycolmap's Ceres bundle adjuster as ``options`` asks of ours.

    This is what ``pycolmap.bundle_adjustment`` runs (its controller builds a config of all
    registered images, fixes the gauge with TWO_CAMS_FROM_WORLD and calls
    ``create_default_bundle_adjuster(...).solve()``), with the config built here so that the
    caller's fixed poses, points and cameras are passed too and Ceres' summary (costs,
    iterations) is returned.
    """
    import pycolmap

    options = BundleOptions() if options is None else options
    ba, _ = colmap_options(options)
    rec = to_pycolmap(problem)
    config = colmap_config(problem, options)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(ba, config, rec)
    start = time.perf_counter()
    summary = adjuster.solve()
    seconds = time.perf_counter() - start
    ceres = summary.ceres_summary
    return ColmapRun(
        problem=_state_from_reconstruction(problem, rec),
        initial_cost=float(ceres.initial_cost),
        final_cost=float(ceres.final_cost),
        iterations=int(ceres.num_successful_steps + ceres.num_unsuccessful_steps),
        seconds=seconds,
        converged=summary.termination_type == pycolmap.BundleAdjustmentTerminationType.CONVERGENCE,
        message=str(ceres.message),
        reconstruction=rec,
        adjuster=adjuster,
    )


def colmap_pose_covariances(run: ColmapRun, pose_fixed: np.ndarray) -> list[np.ndarray | None]:
    """pycolmap's pose covariances at the solution of ``run``, converted to our tangent space.

    ``pycolmap.estimate_ba_covariance`` returns, per image, the covariance in Ceres' tangent
    space ``[rotation, translation]``, with the rows and columns of constant dimensions
    omitted. Ceres' quaternion update ``q <- [cos|d|, sin|d| d/|d|] * q`` turns by ``2|d|``,
    so its rotation tangent is half our axis-angle increment ``dw`` (``R <- exp(dw) R``); the
    translation tangent is ours. The result is unscaled (a priori, unit weights): multiply
    by ``sigma0**2`` to compare with an a posteriori covariance.

    Parameters
    ----------
    run : a solve of :func:`colmap_bundle_adjust`
    pose_fixed : (V, 6) bool, the pose dimensions ``(dw, dt)`` held constant (caller and
        gauge, e.g. ``BundleResult.pose_fixed``); pycolmap omits exactly these

    Returns
    -------
    per image, (6, 6) covariance of ``(dw, dt)`` with zero rows and columns where the
    dimension is constant, or None where the whole pose is constant
    """
    import pycolmap

    pose_fixed = np.asarray(pose_fixed, dtype=bool)
    if pose_fixed.shape != (run.problem.n_images, 6):
        raise ValueError(f"pose_fixed: expected shape ({run.problem.n_images}, 6), got {pose_fixed.shape}")
    cov = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), run.reconstruction, run.adjuster)
    if cov is None:
        raise ValueError("run: pycolmap.estimate_ba_covariance failed on this problem")
    scale = np.array([2.0, 2.0, 2.0, 1.0, 1.0, 1.0])
    out: list[np.ndarray | None] = []
    for v in range(run.problem.n_images):
        c = cov.get_cam_cov_from_world(v + 1)
        free = np.flatnonzero(~pose_fixed[v])
        if c is None or len(free) == 0:
            out.append(None)
            continue
        c = np.asarray(c, dtype=np.float64)
        if c.shape != (len(free), len(free)):
            raise ValueError(f"pose_fixed: image {v} has {len(free)} free dimensions here but {c.shape[0]} in pycolmap")
        full = np.zeros((6, 6))
        full[np.ix_(free, free)] = c
        out.append(full * scale[:, None] * scale[None, :])
    return out
