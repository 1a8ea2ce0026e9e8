"""Two- and N-view triangulation of calibrated observations, vectorized over points.

Observations are normalized image coordinates (see :mod:`sfm.conventions`), poses are
``cam_from_world`` (``x_cam = R @ X + t``), given as :class:`~sfm.geometry.rigid.Rigid3`
objects or as a ``(V, 3, 4)`` array ``[R | t]``.

Method
------
1. The world frame is conditioned: moved to the mean of the camera centres and scaled
   so that the centres have unit RMS distance from it (projections do not change).
2. Linear homogeneous DLT: every observing view ``v`` contributes the rows
   ``x * P_v[2] - P_v[0]`` and ``y * P_v[2] - P_v[1]`` (each scaled to unit norm) to
   a ``(2V, 4)`` system ``A X = 0``; rows of views that do not observe the point are
   zero. ``X`` is the eigenvector of the smallest eigenvalue of ``A^T A (4, 4)``, for
   all points at once: by inverse iteration with the adjugate, accepted where an
   eigenvalue-gap bound proves it accurate to ``1e-12``, and with
   :func:`numpy.linalg.eigh` for the rest (small angles; eigh alone is several times
   slower). A system whose second smallest eigenvalue is below ``1e-12`` times the
   largest has a null space of dimension > 1 (e.g. all rays from one centre): the
   point is *degenerate*. A solution with
   homogeneous weight ``|w| <= 1e-12 |X|`` is *at infinity*. Both are marked invalid
   and not refined; points at infinity are returned as NaN (without warnings).
3. Optional refinement: Levenberg-Marquardt on the reprojection error in normalized
   coordinates, one 3x3 damped normal-equation system per point, solved for all
   points at once with :func:`numpy.linalg.solve`; a step is kept only when it does
   not increase the cost and keeps the point in front of the observing cameras.
   For Gaussian noise of standard deviation ``sigma`` per coordinate this is the
   maximum-likelihood estimate.

A point is *in front* of a camera when its depth exceeds ``1e-10`` times its distance
from the camera centre.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3, angle_between_deg
from sfm.validation import as_matrix, as_points, same_length

#: Relative threshold on the second smallest eigenvalue of ``A^T A`` (degenerate system).
_DEGENERATE_EIG_RATIO = 1e-12
#: Applications of the adjugate, and accepted eigenvector error, on the fast DLT path.
_ADJUGATE_STEPS = 3
_EIGVEC_TOL = 1e-12
_EIGVEC_MIN_GAP = 1e-9
#: Homogeneous weight below this fraction of the vector's norm: point at infinity.
_INFINITY_RATIO = 1e-12
#: Depth must exceed this fraction of the distance to the camera centre (cheirality).
_DEPTH_RATIO = 1e-10
#: Below this ``|z|`` (relative, plus an absolute floor) a point cannot be projected.
_PROJECT_RATIO = 1e-12
_PROJECT_FLOOR = 1e-100
#: Levenberg-Marquardt settings.
_LM_MAX_ITERATIONS = 20
_LM_INITIAL_DAMPING = 1e-4
_LM_MAX_DAMPING = 1e8
_LM_STEP_TOL = 1e-10
_LM_COST_TOL = 1e-10
_ROTATION_TOL = 1e-6


@dataclass(frozen=True)
class Triangulation:
    """Triangulated points with their quality measures.

    Attributes
    ----------
    points : (N, 3) points (world frame; frame of camera 1 for two views); NaN for
        points at infinity
    angle_deg : (N,) largest angle in degrees between the viewing rays of two
        observing cameras, measured at the point
    reproj_error : (N, V) reprojection error per view in normalized image units
        (distance on the plane ``z = 1``); NaN where the view does not observe the
        point (or the point cannot be projected into it)
    cheirality : (N,) True when the point is in front of every observing camera
    valid : (N,) True when the point is finite, in front of every observing camera,
        seen in at least ``min_views`` views and its linear system is not degenerate
    reproj_error_px : (N, V) reprojection error in pixels, exact through the camera
        models (``Camera.img_from_normalized`` of the reprojection and of the
        observation); None unless ``cameras`` were given
    """

    points: np.ndarray
    angle_deg: np.ndarray
    reproj_error: np.ndarray
    cheirality: np.ndarray
    valid: np.ndarray
    reproj_error_px: np.ndarray | None = None

    @property
    def mean_reproj_error(self) -> np.ndarray:
        """(N,) mean of :attr:`reproj_error` over the views where it is defined (normalized units)."""
        return _mean_defined(self.reproj_error)

    @property
    def mean_reproj_error_px(self) -> np.ndarray | None:
        """(N,) mean of :attr:`reproj_error_px` over the views where it is defined, or None."""
        return None if self.reproj_error_px is None else _mean_defined(self.reproj_error_px)

    def approx_reproj_error_px(self, focal_px: float | np.ndarray) -> np.ndarray:
        """Reprojection error in pixels, approximated as ``reproj_error * focal_px``.

        Exact for a pinhole camera with ``fx = fy = focal_px`` and no distortion. With
        ``fx != fy`` the true value lies between the errors scaled by ``fx`` and by
        ``fy``; with distortion it is off by the local scale of the distortion map
        (a few percent towards the image corners for typical lenses). Pass
        ``cameras`` to the triangulation functions for the exact value.

        Parameters
        ----------
        focal_px : float or (V,) focal length in pixels, per view

        Returns
        -------
        (N, V) error in pixels, NaN where the view does not observe the point
        """
        n_views = self.reproj_error.shape[1]
        f = np.asarray(focal_px, dtype=np.float64)
        if f.ndim == 0:
            f = np.full(n_views, float(f))
        if f.shape != (n_views,):
            raise ValueError(f"focal_px: expected a number or shape ({n_views},), got {f.shape}")
        if not (np.isfinite(f).all() and (f > 0).all()):
            raise ValueError("focal_px: must be finite and > 0")
        return self.reproj_error * f


def triangulate_two_view(
    x1: np.ndarray,
    x2: np.ndarray,
    cam2_from_cam1: Rigid3 | np.ndarray,
    *,
    refine: bool = True,
    cameras: Sequence[Camera] | None = None,
) -> Triangulation:
    """Triangulate point pairs seen by two calibrated cameras.

    Parameters
    ----------
    x1 : (N, 2) normalized image coordinates in camera 1
    x2 : (N, 2) normalized image coordinates in camera 2
    cam2_from_cam1 : relative pose, a :class:`Rigid3` or a (3, 4) array ``[R | t]``
    refine : refine the linear solution by minimizing the reprojection error
    cameras : optional (camera 1, camera 2) to report the error in pixels exactly

    Returns
    -------
    Triangulation with points in the frame of camera 1 and ``V = 2``
    """
    x1 = as_points("x1", x1, dim=2)
    x2 = as_points("x2", x2, dim=2)
    same_length(("x1", "x2"), x1, x2)
    R, t = _pose_arrays("cam2_from_cam1", cam2_from_cam1)
    Rs = np.stack([np.eye(3), R])
    ts = np.stack([np.zeros(3), t])
    xn = np.stack([x1, x2], axis=1)
    valid = np.ones(xn.shape[:2], dtype=bool)
    return _triangulate(xn, valid, Rs, ts, refine=refine, min_views=2, cameras=_check_cameras(cameras, 2))


def triangulate_multiview(
    xn: np.ndarray,
    valid: np.ndarray,
    cams_from_world: Sequence[Rigid3] | np.ndarray,
    *,
    refine: bool = True,
    min_views: int = 2,
    cameras: Sequence[Camera] | None = None,
) -> Triangulation:
    """Triangulate points from observations in any subset of V calibrated views.

    Parameters
    ----------
    xn : (N, V, 2) normalized image coordinates, ``xn[i, v]`` the observation of
        point ``i`` in view ``v``; entries where ``valid`` is False are ignored (and
        may be NaN)
    valid : (N, V) bool, which views observe each point; every point needs >= 2
    cams_from_world : V poses ``cam_from_world``, :class:`Rigid3` objects or a
        (V, 3, 4) array ``[R | t]``
    refine : refine the linear solution by minimizing the reprojection error
    min_views : points seen in fewer views are triangulated but marked invalid (>= 2)
    cameras : optional V camera models, one per view, to report the error in pixels

    Returns
    -------
    Triangulation with points in the world frame
    """
    R, t = _poses_arrays("cams_from_world", cams_from_world)
    n_views = R.shape[0]
    xn, valid = _check_observations(xn, valid, n_views)
    min_views = _check_min_views(min_views, n_views)
    return _triangulate(xn, valid, R, t, refine=refine, min_views=min_views, cameras=_check_cameras(cameras, n_views))


def reprojection_residuals_and_jacobian(
    points: np.ndarray,
    xn: np.ndarray,
    valid: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection residuals in normalized coordinates and their derivative by the point.

    The residual of point ``X`` in view ``v`` is ``pi(R_v X + t_v) - xn_v`` with
    ``pi(u) = (u_x / u_z, u_y / u_z)``; its Jacobian is
    ``(R_v[:2] - pi(u)[:, None] * R_v[2]) / u_z``.

    Parameters
    ----------
    points : (N, 3) points in the world frame
    xn : (N, V, 2) normalized observations (ignored, may be NaN, where not valid)
    valid : (N, V) bool, which views observe each point
    R : (V, 3, 3) rotations ``cam_from_world``
    t : (V, 3) translations ``cam_from_world``

    Returns
    -------
    residuals : (N, V, 2) normalized units; zero where not valid, NaN where the point
        lies (numerically) on the principal plane ``z = 0`` of an observing camera
    J : (N, V, 2, 3) derivative of the residuals by the point, same zero/NaN pattern
    """
    points = as_points("points", points, dim=3)
    R, t = _rt_arrays(R, t)
    xn, valid = _check_observations(xn, valid, R.shape[0], min_per_point=0)
    same_length(("points", "xn"), points, xn)
    mask = np.ascontiguousarray(valid.T)
    obs = np.where(mask, np.transpose(xn, (2, 1, 0)), 0.0)
    r, J, _ = _residuals_jacobian(np.ascontiguousarray(points.T), obs, mask, R, t)
    return np.ascontiguousarray(np.transpose(r, (2, 1, 0))), np.ascontiguousarray(np.transpose(J, (3, 1, 0, 2)))


def triangulation_angle_deg(center1: np.ndarray, center2: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Angle in degrees at each point between the rays to two camera centres.

    Parameters
    ----------
    center1 : (3,) or (N, 3) first camera centre(s)
    center2 : (3,) or (N, 3) second camera centre(s)
    points : (N, 3) points, same frame as the centres

    Returns
    -------
    (N,) angles in [0, 180] degrees; 0 when a point coincides with a centre
    """
    points = as_points("points", points, dim=3)
    c1 = _center_array("center1", center1, len(points))
    c2 = _center_array("center2", center2, len(points))
    return angle_between_deg(points - c1, points - c2)


# --------------------------------------------------------------------------- core
#
# Internally arrays put the points on the last axis, e.g. observations (2, V, N) and
# points (3, N), so that every elementwise operation runs over long contiguous rows.


def _triangulate(
    xn: np.ndarray,
    valid: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    *,
    refine: bool,
    min_views: int,
    cameras: Sequence[Camera] | None,
) -> Triangulation:
    """Triangulate checked inputs: ``xn (N, V, 2)``, ``valid (N, V)``, ``R (V, 3, 3)``, ``t (V, 3)``."""
    mask = np.ascontiguousarray(valid.T)  # (V, N)
    obs = np.where(mask, np.transpose(xn, (2, 1, 0)), 0.0)  # (2, V, N)
    centers = -np.einsum("vji,vj->vi", R, t)
    origin, scale = _conditioning(centers)
    t_c = (R @ origin + t) / scale
    centers_c = (centers - origin) / scale

    X_h, degenerate = _linear_dlt(obs, mask, R, t_c)  # (4, N)
    finite = np.abs(X_h[3]) > _INFINITY_RATIO * np.linalg.norm(X_h, axis=0)
    points_c = np.full((3, len(xn)), np.nan)
    np.divide(X_h[:3], X_h[3], out=points_c, where=finite)

    if refine:
        start_ok = finite & ~degenerate
        start_ok[start_ok] = _in_front(_cam_coords(points_c[:, start_ok], 1.0, R, t_c), mask[:, start_ok])
        points_c[:, start_ok] = _refine_lm(points_c[:, start_ok], obs[:, :, start_ok], mask[:, start_ok], R, t_c)

    X_h[:3, finite] = points_c[:, finite]
    X_h[3, finite] = 1.0
    x_cam = _cam_coords(X_h[:3], X_h[3], R, t_c)
    proj, projectable = _project(x_cam)
    observed = mask & projectable
    reproj_error = np.full(mask.shape, np.nan)
    reproj_error[observed] = np.hypot(*(proj - obs)[:, observed])
    cheirality = finite & _in_front(x_cam, mask)
    ok = finite & ~degenerate & cheirality & (mask.sum(axis=0) >= min_views) & (observed == mask).all(axis=0)

    return Triangulation(
        points=np.where(finite, points_c * scale + origin[:, None], np.nan).T,
        angle_deg=_max_ray_angle_deg(X_h, centers_c, mask),
        reproj_error=reproj_error.T,
        cheirality=cheirality,
        valid=ok,
        reproj_error_px=None if cameras is None else _pixel_errors(cameras, proj, obs, observed),
    )


def _conditioning(centers: np.ndarray) -> tuple[np.ndarray, float]:
    """Origin ``(3,)`` and scale of a similarity giving the centres ``(V, 3)`` unit RMS spread."""
    origin = centers.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.sum((centers - origin) ** 2, axis=1))))
    return origin, (spread if spread > 0.0 else 1.0)


def _linear_dlt(obs: np.ndarray, mask: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous DLT for observations ``(2, V, N)`` seen where ``mask (V, N)``.

    Returns the unit homogeneous points ``(4, N)`` and a ``(N,)`` mask of degenerate
    systems (null space of dimension > 1).
    """
    P = np.concatenate([R, t[:, :, None]], axis=2)  # (V, 3, 4)
    rows = obs[:, :, None, :] * P[None, :, 2, :, None] - np.transpose(P[:, :2], (1, 0, 2))[..., None]  # (2, V, 4, N)
    rows = rows / np.sqrt(np.sum(rows * rows, axis=2, keepdims=True))
    rows = np.where(mask[None, :, None, :], rows, 0.0)
    return _smallest_eigenvectors(np.einsum("kvin,kvjn->ijn", rows, rows))


def _smallest_eigenvectors(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit eigenvectors ``(4, N)`` of the smallest eigenvalue of symmetric PSD ``M (4, 4, N)``.

    Fast path: ``M`` is scaled to unit trace (eigenvalues ``l1 <= ... <= l4``, sum 1)
    and its adjugate ``C = sum_i (prod_{j != i} l_j) v_i v_i^T`` is applied a few
    times to its own largest-diagonal column: inverse iteration without a division,
    each application shrinks the other components by ``l1 / l_i``. The result ``v``
    is accepted when it is provably accurate: with ``rho = v^T M v >= l1`` and
    ``trace C = l2 l3 l4 + l1 e2(l2, l3, l4)``, ``e2 <= 1/3`` and ``l3 l4 <= 1/4``
    give ``l2 >= 4 (trace C - rho / 3)``, and the Davis-Kahan bound
    ``sin(angle(v, v1)) <= |M v - rho v| / (l2 - rho)`` must be below
    ``_EIGVEC_TOL``, with a gap above ``_EIGVEC_MIN_GAP`` (so such systems are not
    degenerate). The remaining points go through :func:`numpy.linalg.eigh`.

    Returns the eigenvectors and a ``(N,)`` mask of degenerate systems
    (``l2 <= _DEGENERATE_EIG_RATIO * l4``, only possible on the eigh path).
    """
    M = M / np.trace(M)
    C = _adjugate4(M)
    start = np.argmax(np.diagonal(C).T, axis=0)  # (N,)
    v = np.take_along_axis(C, start[None, None, :], axis=1)[:, 0]  # (4, N)
    for _ in range(_ADJUGATE_STEPS):
        v = np.einsum("ijn,jn->in", C, v)
        norm = np.linalg.norm(v, axis=0)
        v = v / np.where(norm > 0.0, norm, 1.0)
    Mv = np.einsum("ijn,jn->in", M, v)
    rho = np.sum(v * Mv, axis=0)
    residual = np.linalg.norm(Mv - rho * v, axis=0)
    gap = 4.0 * (np.trace(C) - rho / 3.0) - rho
    unsure = ~((residual <= _EIGVEC_TOL * gap) & (gap > _EIGVEC_MIN_GAP))
    degenerate = np.zeros(v.shape[1], dtype=bool)
    if unsure.any():
        eigenvalues, eigenvectors = np.linalg.eigh(np.transpose(M[:, :, unsure], (2, 0, 1)))
        v[:, unsure] = eigenvectors[:, :, 0].T
        degenerate[unsure] = eigenvalues[:, 1] <= _DEGENERATE_EIG_RATIO * eigenvalues[:, 3]
    return v, degenerate


def _adjugate4(M: np.ndarray) -> np.ndarray:
    """Adjugate ``(4, 4, N)`` of matrices ``M (4, 4, N)`` (``adj(M) M = det(M) I``), from 2x2 minors."""
    (a00, a01, a02, a03), (a10, a11, a12, a13), (a20, a21, a22, a23), (a30, a31, a32, a33) = M
    s0, s1, s2 = a00 * a11 - a10 * a01, a00 * a12 - a10 * a02, a00 * a13 - a10 * a03
    s3, s4, s5 = a01 * a12 - a11 * a02, a01 * a13 - a11 * a03, a02 * a13 - a12 * a03
    c5, c4, c3 = a22 * a33 - a32 * a23, a21 * a33 - a31 * a23, a21 * a32 - a31 * a22
    c2, c1, c0 = a20 * a33 - a30 * a23, a20 * a32 - a30 * a22, a20 * a31 - a30 * a21
    return np.array(
        [
            [a11 * c5 - a12 * c4 + a13 * c3, -a01 * c5 + a02 * c4 - a03 * c3, a31 * s5 - a32 * s4 + a33 * s3, -a21 * s5 + a22 * s4 - a23 * s3],
            [-a10 * c5 + a12 * c2 - a13 * c1, a00 * c5 - a02 * c2 + a03 * c1, -a30 * s5 + a32 * s2 - a33 * s1, a20 * s5 - a22 * s2 + a23 * s1],
            [a10 * c4 - a11 * c2 + a13 * c0, -a00 * c4 + a01 * c2 - a03 * c0, a30 * s4 - a31 * s2 + a33 * s0, -a20 * s4 + a21 * s2 - a23 * s0],
            [-a10 * c3 + a11 * c1 - a12 * c0, a00 * c3 - a01 * c1 + a02 * c0, -a30 * s3 + a31 * s1 - a32 * s0, a20 * s3 - a21 * s1 + a22 * s0],
        ]
    )


def _refine_lm(points: np.ndarray, obs: np.ndarray, mask: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Levenberg-Marquardt on the reprojection error, independently for each point ``(3, M)``.

    A point stops when its next step is below ``_LM_STEP_TOL`` (relative) or is
    predicted to lower the cost by less than ``_LM_COST_TOL`` (relative; such a change
    is far below the point's uncertainty), or when its damping exceeds
    ``_LM_MAX_DAMPING`` (no step lowers the cost). Only the points still running are
    carried along.
    """
    refined = points.copy()
    idx = np.arange(points.shape[1])
    P = points.copy()
    r, J, _ = _residuals_jacobian(P, obs, mask, R, t)
    cost = np.einsum("kvn,kvn->n", r, r)
    damping = np.full(idx.size, _LM_INITIAL_DAMPING)
    for _ in range(_LM_MAX_ITERATIONS):
        H = np.einsum("kvin,kvjn->nij", J, J)
        g = np.einsum("kvin,kvn->ni", J, r)
        diag = np.diagonal(H, axis1=1, axis2=2)
        floor = 1e-12 * diag.sum(axis=1, keepdims=True)
        H_damped = H + (damping[:, None] * diag + floor)[:, :, None] * np.eye(3)
        step = np.linalg.solve(H_damped, -g[:, :, None])[:, :, 0].T  # (3, n)
        predicted_gain = -np.einsum("in,ni->n", step, g)
        tiny_step = np.linalg.norm(step, axis=0) <= _LM_STEP_TOL * (1.0 + np.linalg.norm(P, axis=0))
        done = tiny_step | (predicted_gain <= _LM_COST_TOL * cost) | (damping > _LM_MAX_DAMPING)
        if done.any():
            refined[:, idx[done]] = P[:, done]
            keep = ~done
            idx, P, r, J, cost, damping, step = idx[keep], P[:, keep], r[..., keep], J[..., keep], cost[keep], damping[keep], step[:, keep]
            obs, mask = obs[..., keep], mask[:, keep]
        if idx.size == 0:
            break
        trial = P + step
        r_t, J_t, x_cam = _residuals_jacobian(trial, obs, mask, R, t)
        cost_t = np.einsum("kvn,kvn->n", r_t, r_t)
        accept = np.isfinite(cost_t) & (cost_t <= cost) & _in_front(x_cam, mask)
        P = np.where(accept, trial, P)
        r = np.where(accept, r_t, r)
        J = np.where(accept, J_t, J)
        cost = np.where(accept, cost_t, cost)
        damping = np.where(accept, np.maximum(damping * 0.1, 1e-12), damping * 10.0)
    refined[:, idx] = P
    return refined


def _residuals_jacobian(
    points: np.ndarray, obs: np.ndarray, mask: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals ``(2, V, N)``, Jacobian ``(2, V, 3, N)`` and camera-frame points ``(V, 3, N)``.

    Zero where not observed, NaN where observed but not projectable.
    """
    x_cam = _cam_coords(points, 1.0, R, t)
    proj, projectable = _project(x_cam)
    inv_z = np.divide(1.0, x_cam[:, 2], out=np.full_like(proj[0], np.nan), where=projectable)
    J = (np.transpose(R[:, :2], (1, 0, 2))[..., None] - proj[:, :, None, :] * R[None, :, 2, :, None]) * inv_z[:, None, :]
    r = np.where(mask, proj - obs, 0.0)
    J = np.where(mask[:, None, :], J, 0.0)
    return r, J, x_cam


def _cam_coords(X: np.ndarray, w: np.ndarray | float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous points ``(X (3, N), w)`` to camera frames ``(V, 3, N)`` as ``R X + w t``."""
    n_views = R.shape[0]
    return (R.reshape(3 * n_views, 3) @ X).reshape(n_views, 3, -1) + t[:, :, None] * w


def _project(x_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points ``(V, 3, N)`` -> normalized coordinates ``(2, V, N)`` (NaN where not projectable) and mask ``(V, N)``."""
    z = x_cam[:, 2]
    projectable = np.abs(z) > _PROJECT_RATIO * np.linalg.norm(x_cam, axis=1) + _PROJECT_FLOOR
    proj = np.full((2,) + z.shape, np.nan)
    np.divide(np.transpose(x_cam[:, :2], (1, 0, 2)), z, out=proj, where=projectable)
    return proj, projectable


def _in_front(x_cam: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N,) True when every observing view has depth > ``_DEPTH_RATIO`` times the distance; ``x_cam (V, 3, N)``."""
    front = x_cam[:, 2] > _DEPTH_RATIO * np.linalg.norm(x_cam, axis=1)
    return np.all(front | ~mask, axis=0)


def _max_ray_angle_deg(X_h: np.ndarray, centers: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N,) largest angle between rays from the observing centres ``(V, 3)`` to the points ``(4, N)``.

    The ray from centre ``C`` to ``(X, w)`` has direction ``X - w C`` (defined at
    infinity too; a common sign flip does not change angles).
    """
    rays = X_h[None, :3] - X_h[3] * centers[:, :, None]  # (V, 3, N)
    best = np.zeros(X_h.shape[1])
    for i in range(centers.shape[0] - 1):
        a, b = rays[i][:, None], rays[i + 1 :].transpose(1, 0, 2)  # (3, 1, N), (3, V-i-1, N)
        cross = np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
        angle = np.arctan2(np.linalg.norm(cross, axis=0), np.sum(a * b, axis=0))
        both = mask[i] & mask[i + 1 :]
        best = np.maximum(best, np.max(np.where(both, angle, 0.0), axis=0))
    return np.degrees(best)


def _pixel_errors(cameras: Sequence[Camera], proj: np.ndarray, obs: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(N, V) exact reprojection errors in pixels through each view's camera model."""
    errors = np.full(observed.shape, np.nan)
    for v, camera in enumerate(cameras):
        m = observed[v]
        diff = camera.img_from_normalized(proj[:, v, m].T) - camera.img_from_normalized(obs[:, v, m].T)
        errors[v, m] = np.linalg.norm(diff, axis=1)
    return errors.T


def _mean_defined(errors: np.ndarray) -> np.ndarray:
    """(N,) mean over the finite entries of each row of ``errors (N, V)``; NaN if none."""
    defined = np.isfinite(errors)
    count = defined.sum(axis=1)
    total = np.where(defined, errors, 0.0).sum(axis=1)
    mean = np.full(len(errors), np.nan)
    np.divide(total, count, out=mean, where=count > 0)
    return mean


# --------------------------------------------------------------------------- checks


def _pose_arrays(name: str, pose: Rigid3 | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One pose (a :class:`Rigid3` or a (3, 4) array) as ``R (3, 3)``, ``t (3,)``."""
    if isinstance(pose, Rigid3):
        return pose.rotation, pose.translation
    arr = _numeric(name, pose, "a Rigid3 or a (3, 4) array")
    if arr.shape != (3, 4):
        raise ValueError(f"{name}: expected a Rigid3 or a (3, 4) array, got shape {arr.shape}")
    arr = as_matrix(name, arr, (3, 4))
    _check_rotations(name, arr[None, :, :3])
    return arr[:, :3], arr[:, 3]


def _poses_arrays(name: str, poses: Sequence[Rigid3] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """V poses (:class:`Rigid3` objects or a (V, 3, 4) array) as ``R (V, 3, 3)``, ``t (V, 3)``."""
    if isinstance(poses, (list, tuple)) and len(poses) > 0 and all(isinstance(p, Rigid3) for p in poses):
        return np.stack([p.rotation for p in poses]), np.stack([p.translation for p in poses])
    arr = _numeric(name, poses, "a sequence of Rigid3 or a (V, 3, 4) array")
    if arr.ndim != 3 or arr.shape[1:] != (3, 4) or arr.shape[0] == 0:
        raise ValueError(f"{name}: expected a sequence of Rigid3 or shape (V, 3, 4) with V >= 1, got shape {arr.shape}")
    arr = as_matrix(name, arr, arr.shape)
    _check_rotations(name, arr[:, :, :3])
    return arr[:, :, :3], arr[:, :, 3]


def _rt_arrays(R, t) -> tuple[np.ndarray, np.ndarray]:
    """Rotations ``R (V, 3, 3)`` and translations ``t (V, 3)``, checked."""
    R = _numeric("R", R, "a (V, 3, 3) array")
    if R.ndim != 3 or R.shape[1:] != (3, 3) or R.shape[0] == 0:
        raise ValueError(f"R: expected shape (V, 3, 3) with V >= 1, got {R.shape}")
    R = as_matrix("R", R, R.shape)
    _check_rotations("R", R)
    t = as_matrix("t", _numeric("t", t, f"a ({R.shape[0]}, 3) array"), (R.shape[0], 3))
    return R, t


def _numeric(name: str, a, expected: str) -> np.ndarray:
    """``a`` as a float64 array, or a ValueError naming ``name``."""
    if isinstance(a, Rigid3):
        raise ValueError(f"{name}: expected {expected}, got a single Rigid3")
    try:
        return np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected {expected}, got {type(a).__name__}") from exc


def _check_rotations(name: str, R: np.ndarray) -> None:
    """Raise unless every ``R (V, 3, 3)`` is a rotation matrix."""
    orth = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    bad = (orth > _ROTATION_TOL) | (np.abs(np.linalg.det(R) - 1.0) > _ROTATION_TOL)
    if bad.any():
        raise ValueError(f"{name}: pose {int(np.flatnonzero(bad)[0])} has no rotation matrix (R R^T != I or det R != 1)")


def _check_observations(xn, valid, n_views: int, min_per_point: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Observations ``(N, V, 2)`` finite where valid, and a bool mask ``(N, V)``."""
    try:
        xn = np.asarray(xn, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"xn: expected a numeric array of shape (N, {n_views}, 2), got {type(xn).__name__}") from exc
    if xn.ndim != 3 or xn.shape[1:] != (n_views, 2):
        raise ValueError(f"xn: expected shape (N, {n_views}, 2) for {n_views} views, got {xn.shape}")
    mask = np.asarray(valid)
    if mask.shape != xn.shape[:2]:
        raise ValueError(f"valid: expected shape {xn.shape[:2]}, got {mask.shape}")
    if mask.dtype != bool:
        if mask.dtype.kind not in "iu" or not np.isin(mask, (0, 1)).all():
            raise ValueError(f"valid: expected a bool array, got dtype {mask.dtype}")
        mask = mask.astype(bool)
    bad = mask & ~np.isfinite(xn).all(axis=2)
    if bad.any():
        i, v = np.argwhere(bad)[0]
        raise ValueError(f"xn: {int(bad.sum())} observation(s) marked valid have NaN or infinite values (first: point {i}, view {v})")
    few = mask.sum(axis=1) < min_per_point
    if few.any():
        raise ValueError(f"valid: {int(few.sum())} point(s) are seen in fewer than {min_per_point} views (first at index {int(np.flatnonzero(few)[0])})")
    return xn, mask


def _check_min_views(min_views: int, n_views: int) -> int:
    """An integer in ``[2, n_views]``."""
    if isinstance(min_views, bool) or not isinstance(min_views, (int, np.integer)) or not 2 <= min_views <= n_views:
        raise ValueError(f"min_views: must be an integer in [2, {n_views}], got {min_views!r}")
    return int(min_views)


def _check_cameras(cameras: Sequence[Camera] | None, n_views: int) -> Sequence[Camera] | None:
    """None, or a sequence of ``n_views`` camera models."""
    if cameras is None:
        return None
    if not isinstance(cameras, (list, tuple)) or len(cameras) != n_views or not all(hasattr(c, "img_from_normalized") for c in cameras):
        got = f"{len(cameras)} item(s)" if isinstance(cameras, (list, tuple)) else type(cameras).__name__
        raise ValueError(f"cameras: expected a list of {n_views} camera models (one per view), got {got}")
    return cameras


def _center_array(name: str, center, n: int) -> np.ndarray:
    """A centre ``(3,)`` broadcast to ``(n, 3)``, or ``(n, 3)`` centres."""
    if np.ndim(center) == 1:
        return np.broadcast_to(as_matrix(name, center, (3,)), (n, 3))
    c = as_points(name, center, dim=3)
    if len(c) != n:
        raise ValueError(f"{name}: expected shape (3,) or ({n}, 3), got {c.shape}")
    return c
