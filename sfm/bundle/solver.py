"""Robust sparse bundle adjustment: Levenberg-Marquardt on the Schur complement over the points.

:func:`bundle_adjust` minimizes Ceres' cost ``0.5 * sum_i rho(|A_i (pixel_i - observed_i)|^2)``
(``A_i`` the whitening of observation ``i``'s 2x2 covariance, identity without one; ``rho``
from :mod:`sfm.estimators.losses`) over the poses (on the manifold), the points and the refined
intrinsics, with the gauge fixed explicitly (:mod:`sfm.bundle.gauge`).

Levenberg-Marquardt as Ceres' trust-region LM: the damped system ``(J^T J + lambda D^2) dx = -g``
with ``D^2 = clip(diag J^T J, 1e-6, 1e32)``, ``lambda = 1 / radius`` starting at
``initial_damping``; a step is accepted when the ratio of actual to predicted decrease exceeds
1e-3, then ``lambda *= max(1/3, 1 - (2 ratio - 1)^3)``, else ``lambda *= nu, nu *= 2``. The
system is reduced to the cameras (:mod:`sfm.bundle.normal`) and solved densely by Cholesky
when it has at most ``dense_max_parameters`` free parameters, else by a sparse LU or
block-Jacobi preconditioned conjugate gradients. ``iterations`` counts the solves of the
linear system (Ceres' successful plus unsuccessful steps).

Robustness, as in photogrammetric practice: observations are weighted by their covariances;
the robust loss reweights them within each step (iteratively reweighted least squares); with
``outlier_threshold`` set, after each round (a converged LM) every observation is classified
again by its *normalized residual* (its whitened residual normalized by its redundancy and by
the standard deviation of unit weight of the kept observations, see :func:`_classify`): those
above the threshold are removed, those below kept (an observation removed while the state was
still pulled by outliers comes back), and the next round starts from the current state, until
the kept set repeats or ``max_rounds`` is reached; then, with a robust loss and
``final_least_squares``, a last round of plain least squares on the kept observations. The
robust rounds may stop at a looser ``robust_function_tolerance`` (they only decide the
outliers; a robust loss converges linearly). A point left with fewer than 2 kept
observations, or an image with fewer than 3, is held fixed, its observations are not used,
and it is reported as not valid.

Precision: ``sigma0 = sqrt(sum |A r|^2 / redundancy)`` over the kept observations, with
``redundancy = 2 * observations - unknowns`` (unknowns after fixing the gauge), and on request
the covariances of :mod:`sfm.bundle.covariance`, in the gauge stated in the result.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass, field, replace

import numpy as np

try:  # optional: caps BLAS threads, whose spinning slows small products on a busy machine
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - depends on the environment
    threadpool_limits = None

from sfm.bundle.covariance import BundleCovariance, estimate_covariance
from sfm.bundle.gauge import GAUGES, Gauge, seven_points_gauge, two_cams_gauge
from sfm.estimators.losses import check_loss
from sfm.bundle.normal import (
    Layout,
    State,
    apply_step,
    back_substitute,
    build_layout,
    gradient_max,
    linearize,
    model_decrease,
    normal_equations,
    redundancy_residuals,
    reduced_system,
    residuals,
    solve_cameras,
    whitening,
)
from sfm.bundle.problem import BundleProblem
from sfm.geometry.rigid import Rigid3
from sfm.validation import positive

LINEAR_SOLVERS = ("auto", "dense", "sparse", "cg")
_FOCAL = ("f", "fx", "fy")
_PRINCIPAL = ("cx", "cy")
#: Smallest accepted ratio of actual to predicted cost decrease (Ceres' min_relative_decrease).
_MIN_RELATIVE_DECREASE = 1e-3
#: Damping above which LM stops (Ceres' min_trust_region_radius = 1e-32).
_MAX_DAMPING = 1e32
#: Medians of chi-square distributions with 0 (unused), 1 and 2 degrees of freedom.
_CHI2_MEDIAN = np.array([1.0, 0.454936423119572, 2.0 * np.log(2.0)])
#: Floor of the standard deviation of unit weight used by the outlier test (noise-free data).
_MIN_SIGMA0 = 1e-6
_MIN_POINT_OBSERVATIONS = 2
_MIN_IMAGE_OBSERVATIONS = 3


def _index_tuple(name: str, values) -> tuple[int, ...]:
    try:
        out = tuple(int(v) for v in values)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a sequence of integers, got {values!r}") from exc
    if any(v < 0 for v in out):
        raise ValueError(f"{name}: indices must be >= 0, got {values!r}")
    return out


@dataclass(frozen=True)
class BundleOptions:
    """What :func:`bundle_adjust` refines and how.

    Attributes
    ----------
    loss : ``"trivial"``, ``"huber"``, ``"soft_l1"`` or ``"cauchy"`` (:mod:`sfm.estimators.losses`)
    loss_scale : scale ``a`` of the loss, in units of the whitened residual (pixels
        without covariances)
    refine_poses, refine_points : refine the poses, the points at all
    refine_focal, refine_principal_point, refine_distortion : refine these intrinsic
        parameter groups of every camera (COLMAP's refine_focal_length,
        refine_principal_point, refine_extra_params)
    fixed_poses, fixed_points, fixed_cameras : indices of images, points and cameras held
        fixed
    gauge : ``"two_cams"``, ``"seven_points"`` or ``"none"`` (:mod:`sfm.bundle.gauge`)
    max_iterations : limit on the linear solves of one round
    function_tolerance : converged when an accepted step lowers the cost by less than
        this fraction
    gradient_tolerance : converged when the largest gradient entry is below this
    parameter_tolerance : converged when ``|dx| <= tol * (|x| + tol)``
    initial_damping : first ``lambda`` (Ceres: 1 / initial_trust_region_radius = 1e-4)
    outlier_threshold : remove observations with a normalized residual above this (in
        robust standard deviations) between rounds; None for a single round
    max_rounds : limit on the rounds of outlier removal
    final_least_squares : with ``outlier_threshold`` and a robust loss, end with a round of
        plain least squares (trivial loss) on the kept observations, as in photogrammetric
        practice: the robust loss finds the outliers, least squares gives the optimal
        estimate, sigma0 and the covariances of the cleaned problem
    robust_function_tolerance : the function tolerance of the robust rounds when that last
        round of least squares follows them (None: ``function_tolerance``). Those rounds only
        decide which observations are kept and give the start of the next round; the
        estimate is the last round's, which keeps ``function_tolerance``. A robust loss
        converges only linearly (the reweighting ignores its curvature), so a looser
        tolerance here saves most of the iterations.
    linear_solver : ``"auto"`` (dense up to ``dense_max_parameters`` free camera-side
        parameters, sparse LU above), ``"dense"``, ``"sparse"`` or ``"cg"``
    dense_max_parameters : see ``linear_solver``
    cg_rtol : relative residual of the conjugate gradients
    compute_covariance : compute the covariances of poses, points and intrinsics
    covariance_a_posteriori : scale them by ``sigma0**2`` (else by 1: unit weight a priori)
    blas_threads : threads of the BLAS library during the solve (with ``threadpoolctl``
        when installed; None leaves them as they are). The BLAS products here are small,
        and spinning BLAS threads slow them badly when the cores are shared.
    """

    loss: str = "trivial"
    loss_scale: float = 1.0
    refine_poses: bool = True
    refine_points: bool = True
    refine_focal: bool = False
    refine_principal_point: bool = False
    refine_distortion: bool = False
    fixed_poses: tuple[int, ...] = ()
    fixed_points: tuple[int, ...] = ()
    fixed_cameras: tuple[int, ...] = ()
    gauge: str = "two_cams"
    max_iterations: int = 100
    function_tolerance: float = 1e-8
    gradient_tolerance: float = 1e-10
    parameter_tolerance: float = 1e-10
    initial_damping: float = 1e-4
    outlier_threshold: float | None = None
    max_rounds: int = 5
    final_least_squares: bool = True
    robust_function_tolerance: float | None = None
    linear_solver: str = "auto"
    dense_max_parameters: int = 4000
    cg_rtol: float = 1e-10
    compute_covariance: bool = False
    covariance_a_posteriori: bool = True
    blas_threads: int | None = 1

    def __post_init__(self) -> None:
        check_loss(self.loss, self.loss_scale)
        object.__setattr__(self, "loss_scale", float(self.loss_scale))
        if self.gauge not in GAUGES:
            raise ValueError(f"gauge: must be one of {GAUGES}, got {self.gauge!r}")
        if self.linear_solver not in LINEAR_SOLVERS:
            raise ValueError(f"linear_solver: must be one of {LINEAR_SOLVERS}, got {self.linear_solver!r}")
        for name in ("fixed_poses", "fixed_points", "fixed_cameras"):
            object.__setattr__(self, name, _index_tuple(name, getattr(self, name)))
        for name in ("max_iterations", "max_rounds", "dense_max_parameters"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {value!r}")
        tolerances = ["function_tolerance", "gradient_tolerance", "parameter_tolerance"]
        if self.robust_function_tolerance is not None:
            tolerances.append("robust_function_tolerance")
        for name in tolerances:
            value = float(getattr(self, name))
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {getattr(self, name)!r}")
        positive("initial_damping", self.initial_damping)
        positive("cg_rtol", self.cg_rtol)
        if self.outlier_threshold is not None:
            positive("outlier_threshold", self.outlier_threshold)
        if self.blas_threads is not None and (
            isinstance(self.blas_threads, bool) or not isinstance(self.blas_threads, (int, np.integer)) or self.blas_threads < 1
        ):
            raise ValueError(f"blas_threads: must be None or an integer >= 1, got {self.blas_threads!r}")


@dataclass(frozen=True)
class BundleResult:
    """The outcome of :func:`bundle_adjust`.

    Attributes
    ----------
    problem : the problem at the solution (refined cameras, poses, points; same observations)
    success : every round converged
    message : why the last round stopped
    initial_cost, final_cost : ``0.5 * sum rho`` at the start (all observations) and at the
        end (kept observations), pixels squared without covariances
    iterations : linear solves over all rounds
    rounds : rounds run
    sigma0 : a posteriori standard deviation of unit weight (NaN without redundancy)
    rms_px : ``sqrt(mean |pixel - observed|^2)`` over the kept observations, pixels
    redundancy, n_unknowns : ``2 * kept observations - unknowns`` and the unknowns
    inlier : (N,) bool, observations kept by the outlier test (those of points or images
        reported not valid are not used all the same)
    num_outliers : observations removed by the outlier test
    point_valid : (P,) bool, points with at least 2 kept observations
    image_valid : (V,) bool, images with at least 3 kept observations
    pose_fixed : (V, 6) bool, pose increments ``(dw, dt)`` held fixed (caller and gauge)
    gauge : the datum fixed
    covariance : the covariances, when requested
    cost_history : cost after each round
    """

    problem: BundleProblem
    success: bool
    message: str
    initial_cost: float
    final_cost: float
    iterations: int
    rounds: int
    sigma0: float
    rms_px: float
    redundancy: int
    n_unknowns: int
    inlier: np.ndarray
    num_outliers: int
    point_valid: np.ndarray
    image_valid: np.ndarray
    pose_fixed: np.ndarray
    gauge: Gauge
    covariance: BundleCovariance | None = None
    cost_history: tuple[float, ...] = field(default_factory=tuple)


@dataclass
class _Run:
    """Outcome of one Levenberg-Marquardt round."""

    state: State
    initial_cost: float
    final_cost: float
    iterations: int
    converged: bool
    message: str


def _free_intrinsics(problem: BundleProblem, options: BundleOptions) -> list[np.ndarray]:
    """Per camera, indices of the refined parameters."""
    out = []
    for k, cam in enumerate(problem.cameras):
        names = cam.param_names
        take = [
            i
            for i, n in enumerate(names)
            if k not in options.fixed_cameras
            and (
                (n in _FOCAL and options.refine_focal)
                or (n in _PRINCIPAL and options.refine_principal_point)
                or (n not in _FOCAL + _PRINCIPAL and options.refine_distortion)
            )
        ]
        out.append(np.array(take, dtype=np.int64))
    return out


def _check_indices(name: str, values: tuple[int, ...], count: int, what: str) -> None:
    bad = [v for v in values if v >= count]
    if bad:
        raise ValueError(f"{name}: unknown {what} {bad[0]} (there are {count})")


def _initial_masks(problem: BundleProblem, options: BundleOptions) -> tuple[np.ndarray, np.ndarray]:
    """``pose_fixed (V, 6)`` bool and ``point_mask (P, 3)`` float of the caller's choices."""
    _check_indices("fixed_poses", options.fixed_poses, problem.n_images, "image")
    _check_indices("fixed_points", options.fixed_points, problem.n_points, "point")
    _check_indices("fixed_cameras", options.fixed_cameras, len(problem.cameras), "camera")
    pose_fixed = np.full((problem.n_images, 6), not options.refine_poses)
    pose_fixed[list(options.fixed_poses)] = True
    point_mask = np.full((problem.n_points, 3), 1.0 if options.refine_points else 0.0)
    point_mask[list(options.fixed_points)] = 0.0
    return pose_fixed, point_mask


def _check_observed(problem: BundleProblem, pose_fixed: np.ndarray, point_mask: np.ndarray) -> None:
    """ValueError for free images or points without enough observations, or points behind cameras."""
    n_img = np.bincount(problem.image_index, minlength=problem.n_images)
    bad = np.flatnonzero((n_img < _MIN_IMAGE_OBSERVATIONS) & ~pose_fixed.all(axis=1))
    if len(bad):
        raise ValueError(
            f"observations: {len(bad)} image(s) with a free pose have fewer than {_MIN_IMAGE_OBSERVATIONS} observations "
            f"(first: image {bad[0]} with {n_img[bad[0]]}); fix their poses or remove them"
        )
    n_pt = np.bincount(problem.point_index, minlength=problem.n_points)
    bad = np.flatnonzero((n_pt < _MIN_POINT_OBSERVATIONS) & point_mask.any(axis=1))
    if len(bad):
        raise ValueError(
            f"observations: {len(bad)} free point(s) have fewer than {_MIN_POINT_OBSERVATIONS} observations "
            f"(first: point {bad[0]} with {n_pt[bad[0]]}); fix or remove them"
        )
    R, t = problem.rotations(), problem.translations()
    depth = np.einsum("nj,nj->n", R[problem.image_index, 2], problem.points[problem.point_index]) + t[problem.image_index, 2]
    behind = np.flatnonzero(~(depth > 0))
    if len(behind):
        o = behind[0]
        raise ValueError(
            f"observations: {len(behind)} observation(s) of points behind their camera "
            f"(first: observation {o}, point {problem.point_index[o]} in image {problem.image_index[o]})"
        )


def _choose_gauge(
    problem: BundleProblem, options: BundleOptions, pose_fixed: np.ndarray, point_mask: np.ndarray
) -> Gauge:
    """The gauge of ``options``, applied to the masks in place."""
    if options.gauge == "none":
        return Gauge("none", "none added by the solver")
    if options.gauge == "two_cams":
        if not options.refine_poses:
            return Gauge("two_cams", "none added: the poses are not refined")
        gauge = two_cams_gauge(problem.rotations(), problem.translations(), pose_fixed.all(axis=1))
        for v, k in gauge.fixed_pose_params:
            pose_fixed[v, k] = True
        return gauge
    n_obs = np.bincount(problem.point_index, minlength=problem.n_points)
    gauge = seven_points_gauge(problem.points, n_obs, point_mask.all(axis=1) & (n_obs >= _MIN_POINT_OBSERVATIONS))
    for p, axis in gauge.fixed_point_coords:
        point_mask[p, axis] = 0.0
    return gauge


def _state_of(problem: BundleProblem) -> State:
    return State(problem.rotations(), problem.translations(), np.array(problem.points), problem.cameras)


def _problem_of(problem: BundleProblem, state: State) -> BundleProblem:
    poses = [Rigid3(R, t) for R, t in zip(state.R, state.t)]
    return problem.with_state(poses=poses, points=state.X, cameras=state.cameras)


def _x_norm(layout: Layout, state: State) -> float:
    """Norm of the parameter vector for the parameter tolerance (translations, points, intrinsics)."""
    intr = sum(float(np.sum(np.asarray(c.params)[f] ** 2)) for c, f in zip(state.cameras, layout.free_intrinsics))
    return float(np.sqrt(np.sum(state.t**2) + np.sum((state.X * layout.point_mask) ** 2) + intr))


def _levenberg_marquardt(layout: Layout, state: State, options: BundleOptions) -> _Run:
    """One round of Levenberg-Marquardt from ``state`` (see the module docstring)."""
    method = options.linear_solver
    if method == "auto":
        method = "dense" if int(layout.cam_free.sum()) <= options.dense_max_parameters else "sparse"
    sparse = method != "dense"
    lin = linearize(layout, state, options.loss, options.loss_scale)
    if not np.isfinite(lin.cost):
        return _Run(state, lin.cost, lin.cost, 0, False, "the initial cost is not finite")
    normal = normal_equations(layout, lin)
    cost = initial = lin.cost
    lam, nu = options.initial_damping, 2.0
    if gradient_max(layout, normal) <= options.gradient_tolerance:
        return _Run(state, initial, cost, 0, True, "converged: gradient below tolerance at the start")
    for iteration in range(1, options.max_iterations + 1):
        red = reduced_system(layout, normal, lam, sparse)
        dc = None if red is None else solve_cameras(layout, red, method, options.cg_rtol)
        if dc is not None:
            dX = back_substitute(layout, normal, red, dc)
            step = float(np.sqrt(np.sum(dc[layout.cam_free] ** 2) + np.sum(dX**2)))
            x_norm = _x_norm(layout, state)
            if step <= options.parameter_tolerance * (x_norm + options.parameter_tolerance):
                return _Run(state, initial, cost, iteration, True, "converged: step below parameter tolerance")
            candidate = apply_step(layout, state, dc, dX)
            new_cost, _, _ = residuals(layout, candidate, options.loss, options.loss_scale)
            predicted = model_decrease(normal, red, dc, dX, layout.cam_free)
            ratio = (cost - new_cost) / predicted if predicted > 0 and np.isfinite(new_cost) else -np.inf
            if ratio > _MIN_RELATIVE_DECREASE:
                decrease = cost - new_cost
                state = candidate
                lin = linearize(layout, state, options.loss, options.loss_scale)
                normal = normal_equations(layout, lin)
                cost = lin.cost
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3)
                nu = 2.0
                if decrease <= options.function_tolerance * (cost + decrease):
                    return _Run(state, initial, cost, iteration, True, "converged: cost decrease below function tolerance")
                if gradient_max(layout, normal) <= options.gradient_tolerance:
                    return _Run(state, initial, cost, iteration, True, "converged: gradient below tolerance")
                continue
        lam *= nu
        nu *= 2.0
        if lam > _MAX_DAMPING:
            return _Run(state, initial, cost, iteration, True, "converged: no decreasing step at the largest damping")
    return _Run(state, initial, cost, options.max_iterations, False, f"no convergence: maximum of {options.max_iterations} iterations reached")


def _layout(
    problem: BundleProblem,
    whiten: np.ndarray | None,
    active: np.ndarray,
    free_intrinsics: list[np.ndarray],
    pose_fixed: np.ndarray,
    point_mask: np.ndarray,
) -> Layout:
    ids = np.flatnonzero(active)
    return build_layout(
        problem.n_images,
        problem.n_points,
        ids,
        problem.image_index[ids],
        problem.point_index[ids],
        problem.pixels[ids],
        None if whiten is None else whiten[ids],
        problem.image_camera,
        free_intrinsics,
        pose_fixed,
        point_mask,
    )


def bundle_adjust(problem: BundleProblem, options: BundleOptions | None = None) -> BundleResult:
    """Refine a bundle adjustment problem (see the module docstring).

    Parameters
    ----------
    problem : cameras, poses, points and observations, with the starting values
    options : what to refine and how (default :class:`BundleOptions`)

    Returns
    -------
    BundleResult; ``success`` is False (with the reason in ``message``) when a round did not
    converge, and the state reached is returned all the same.

    Raises
    ------
    ValueError
        for indices out of range in ``options``, free images or points with too few
        observations, points behind their cameras, a gauge that cannot be fixed, or fewer
        observation coordinates than unknowns
    """
    if not isinstance(problem, BundleProblem):
        raise ValueError(f"problem: must be a BundleProblem, got {type(problem).__name__}")
    options = BundleOptions() if options is None else options
    if not isinstance(options, BundleOptions):
        raise ValueError(f"options: must be a BundleOptions, got {type(options).__name__}")
    limit = threadpool_limits is not None and options.blas_threads is not None
    with threadpool_limits(limits=options.blas_threads, user_api="blas") if limit else nullcontext():
        return _bundle_adjust(problem, options)


def _bundle_adjust(problem: BundleProblem, options: BundleOptions) -> BundleResult:
    """:func:`bundle_adjust` once the arguments are checked."""
    free_intrinsics = _free_intrinsics(problem, options)
    pose_fixed, point_mask = _initial_masks(problem, options)
    _check_observed(problem, pose_fixed, point_mask)
    gauge = _choose_gauge(problem, options, pose_fixed, point_mask)
    n_unknowns = int((~pose_fixed).sum() + point_mask.sum() + sum(len(f) for f in free_intrinsics))
    if 2 * problem.n_observations < n_unknowns:
        raise ValueError(
            f"problem: {problem.n_observations} observations give {2 * problem.n_observations} equations "
            f"for {n_unknowns} unknowns"
        )
    whiten = None if problem.covariances is None else whitening(problem.covariances)
    active = np.ones(problem.n_observations, dtype=bool)
    everything = None
    tried = [active]
    state = _state_of(problem)
    iterations, history = 0, []
    initial_cost = None
    success = True
    last_least_squares = options.outlier_threshold is not None and options.loss != "trivial" and options.final_least_squares
    round_options = options
    if last_least_squares and options.robust_function_tolerance is not None:
        round_options = replace(options, function_tolerance=options.robust_function_tolerance)
    for round_index in range(1, options.max_rounds + 1):
        point_valid, image_valid = _strong(problem, active)
        round_pose_fixed = pose_fixed | ~image_valid[:, None]
        round_point_mask = point_mask * point_valid[:, None]
        used = active & point_valid[problem.point_index] & image_valid[problem.image_index]
        layout = _layout(problem, whiten, used, free_intrinsics, round_pose_fixed, round_point_mask)
        run = _levenberg_marquardt(layout, state, round_options)
        state = run.state
        iterations += run.iterations
        history.append(run.final_cost)
        initial_cost = run.initial_cost if initial_cost is None else initial_cost
        success = success and run.converged
        if options.outlier_threshold is None or not np.isfinite(run.final_cost) or round_index == options.max_rounds:
            break
        if everything is None:
            everything = _layout(problem, whiten, np.ones_like(active), free_intrinsics, pose_fixed, point_mask)
        kept = _classify(problem, everything, state, active, options)
        if any(np.array_equal(kept, seen) for seen in tried):
            break
        tried.append(kept)
        active = kept
    rounds = round_index
    if last_least_squares:
        options = replace(options, loss="trivial")
        run = _levenberg_marquardt(layout, state, options)
        state = run.state
        iterations += run.iterations
        history.append(run.final_cost)
        success = success and run.converged
        rounds += 1
    return _finish(problem, options, layout, state, run, success, initial_cost, iterations, rounds, active,
                   point_valid, image_valid, round_pose_fixed, gauge, tuple(history))


def _strong(problem: BundleProblem, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points with at least 2 and images with at least 3 kept observations."""
    n_pt = np.bincount(problem.point_index[active], minlength=problem.n_points)
    n_img = np.bincount(problem.image_index[active], minlength=problem.n_images)
    return n_pt >= _MIN_POINT_OBSERVATIONS, n_img >= _MIN_IMAGE_OBSERVATIONS


def _classify(problem: BundleProblem, everything: Layout, state: State, active: np.ndarray, options: BundleOptions) -> np.ndarray:
    """The observations to keep: normalized residual at most the threshold.

    The normalized residual of observation ``o`` is ``sqrt(q_o) / sigma_r`` with ``q_o`` its
    squared whitened residual normalized by its redundancy
    (:func:`sfm.bundle.normal.redundancy_residuals`) and ``sigma_r`` the standard deviation
    of unit weight of the kept observations: robust while all are kept,
    ``sigma_r^2 = median(q_o / m_dof)`` (``m_dof`` the median of a chi-square with the
    observation's degrees of freedom), then ``sum q_o / sum dof_o``. Every observation is
    judged again in each round: one removed while the state was still pulled by outliers
    comes back when it fits. Observations without redundancy are kept. A kept observation
    with ``q_o`` below its squared whitened residual (impossible at a solution, where the
    residual lies in the range of its cofactor matrix: a point not converged, or running off
    to infinity, whose linearization "explains" any residual) is judged by that residual.
    """
    kept = active[everything.obs_ids]
    q, dof = redundancy_residuals(everything, state, kept)
    counted = kept & (dof > 0)
    if not counted.any():
        return active
    if kept.all():
        sigma2 = float(np.median(q[counted] / _CHI2_MEDIAN[dof[counted]]))
    else:
        sigma2 = float(np.sum(q[counted]) / np.sum(dof[counted]))
    sigma2 = max(sigma2, _MIN_SIGMA0**2)
    # at a solution the residual of a kept observation lies in the range of its cofactor
    # matrix, so q >= |A r|^2; less means the linearization does not hold there (a point not
    # yet converged, or running off to infinity, whose tiny Jacobian "explains" any
    # residual): such an observation is judged by its whitened residual itself
    _, e2, _ = residuals(everything, state, "trivial", 1.0)
    tested = np.where(kept & (dof > 0), np.maximum(q, e2), q)
    out = np.empty(problem.n_observations, dtype=bool)
    out[everything.obs_ids] = tested <= options.outlier_threshold**2 * sigma2
    return out


def _finish(
    problem: BundleProblem,
    options: BundleOptions,
    layout: Layout,
    state: State,
    run: _Run,
    success: bool,
    initial_cost: float,
    iterations: int,
    rounds: int,
    active: np.ndarray,
    point_valid: np.ndarray,
    image_valid: np.ndarray,
    pose_fixed: np.ndarray,
    gauge: Gauge,
    history: tuple[float, ...],
) -> BundleResult:
    """σ0, RMS, covariances and the result."""
    final_cost, e2, r = residuals(layout, state, options.loss, options.loss_scale)
    n_unknowns = layout.n_unknowns
    redundancy = 2 * len(e2) - n_unknowns
    sigma0 = float(np.sqrt(np.sum(e2) / redundancy)) if redundancy > 0 and np.isfinite(final_cost) else float("nan")
    rms = float(np.sqrt(np.mean(np.sum(r**2, axis=0)))) if r.shape[1] else float("nan")
    covariance = None
    if options.compute_covariance and np.isfinite(final_cost):
        lin = linearize(layout, state, options.loss, options.loss_scale)
        scale = sigma0**2 if options.covariance_a_posteriori else 1.0
        covariance = estimate_covariance(layout, normal_equations(layout, lin), scale)
    return BundleResult(
        problem=_problem_of(problem, state) if np.isfinite(state.X).all() else problem,
        success=success,
        message=run.message,
        initial_cost=float(initial_cost),
        final_cost=float(final_cost),
        iterations=iterations,
        rounds=rounds,
        sigma0=sigma0,
        rms_px=rms,
        redundancy=int(redundancy),
        n_unknowns=n_unknowns,
        inlier=active.copy(),
        num_outliers=int((~active).sum()),
        point_valid=point_valid.copy(),
        image_valid=image_valid.copy(),
        pose_fixed=pose_fixed.copy(),
        gauge=gauge,
        covariance=covariance,
        cost_history=history,
    )

