"""Covariances of a bundle adjustment from the inverse of the reduced camera system.

At the solution, with the (robustly weighted) Jacobian of :mod:`sfm.bundle.normal` and no
damping, the camera-side covariance is ``Sigma_c = S^-1`` on the free parameters (zero rows
and columns for fixed ones: the covariance holds *in the gauge stated* by the result), and by
back-substitution the covariance of point ``p`` is::

    Sigma_p = V_p^-1 + Y_p^T Sigma_c Y_p,    Y_p = W_p V_p^-1

(its marginal covariance, the cameras' uncertainty included; ``V_p^-1`` alone is the
covariance conditioned on fixed cameras, which is what pycolmap's ``get_point_cov`` returns).
These are cofactor matrices for unit weight; the a posteriori covariances are multiplied by
``sigma0**2``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from sfm.bundle.normal import Layout, Normal, lower_times, lower_t_times, chunk_factors, chunk_matrix, reduced_system


@dataclass(frozen=True)
class BundleCovariance:
    """Covariances of the refined unknowns.

    Attributes
    ----------
    poses : (V, 6, 6) covariance of each pose increment ``(dw, dt)`` (``R <- exp(dw) R``,
        radians; ``t <- t + dt``, scene units); zero rows and columns for fixed parameters
    points : (P, 3, 3) marginal covariance of each point, scene units squared (zero for fixed points)
    intrinsics : per camera, covariance of its refined parameters (in ``intrinsic_params``
        order), pixels squared (empty when none is refined)
    intrinsic_params : per camera, indices into its ``params`` of the refined parameters
    scale : factor applied to the cofactor matrices: ``sigma0**2`` (a posteriori) or 1 (a priori)
    """

    poses: np.ndarray
    points: np.ndarray
    intrinsics: tuple[np.ndarray, ...]
    intrinsic_params: tuple[np.ndarray, ...]
    scale: float

    def pose_std(self) -> np.ndarray:
        """(V, 6) standard deviations of ``(dw, dt)``."""
        return np.sqrt(np.diagonal(self.poses, axis1=1, axis2=2))

    def point_std(self) -> np.ndarray:
        """(P, 3) standard deviations of the point coordinates."""
        return np.sqrt(np.diagonal(self.points, axis1=1, axis2=2))


def estimate_covariance(layout: Layout, normal: Normal, scale: float) -> BundleCovariance:
    """Covariances from the undamped normal equations ``normal`` at the solution.

    Raises
    ------
    ValueError
        when a point block or the reduced camera system is singular (an unobservable point,
        or a gauge freedom left open)
    """
    red = reduced_system(layout, normal, 0.0, sparse=False)
    if red is None:
        raise ValueError("covariance: the normal matrix of a point is singular (a point is not determined by its observations)")
    free = layout.cam_free
    n_cam = layout.n_cam
    sigma_c = np.zeros((n_cam, n_cam))
    if free.any():
        try:
            factor = scipy.linalg.cho_factor(red.S[np.ix_(free, free)], lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            raise ValueError("covariance: the reduced camera system is singular (is the gauge fixed?)") from None
        sigma_c[np.ix_(free, free)] = scipy.linalg.cho_solve(factor, np.eye(int(free.sum())), check_finite=False)
    V = layout.n_images
    poses = np.stack([sigma_c[6 * v : 6 * v + 6, 6 * v : 6 * v + 6] for v in range(V)]) if V else np.zeros((0, 6, 6))
    intrinsics = []
    offset = 6 * V
    for free_k in layout.free_intrinsics:
        intrinsics.append(sigma_c[offset : offset + len(free_k), offset : offset + len(free_k)].copy() * scale)
        offset += len(free_k)
    points = _point_covariances(layout, normal, red.M, sigma_c)
    return BundleCovariance(poses * scale, points * scale, tuple(intrinsics), tuple(layout.free_intrinsics), float(scale))


def _point_covariances(layout: Layout, normal: Normal, M: np.ndarray, sigma_c: np.ndarray) -> np.ndarray:
    """(P, 3, 3) ``V_p^-1 + Y_p^T Sigma_c Y_p`` (zero for fixed coordinates)."""
    P = layout.n_points
    eye = np.eye(3)
    # columns of V^-1 = M^T M
    v_inv = np.stack([lower_t_times(M, lower_times(M, np.broadcast_to(eye[j][:, None], (3, P)))).T for j in range(3)], axis=2)
    mask = layout.point_mask
    cov = v_inv * mask[:, :, None] * mask[:, None, :]
    # Y_o = W_o V_p^-1 = Jc_o^T (K_o M_p) with K_o = Jp_o M_p^T
    K = chunk_factors(layout, normal, M)
    Mo = M[:, layout.pt[layout.chunk_perm]]
    KM = np.stack([K[:, 0] * Mo[0] + K[:, 1] * Mo[1] + K[:, 2] * Mo[3], K[:, 1] * Mo[2] + K[:, 2] * Mo[4], K[:, 2] * Mo[5]], axis=1)
    for chunk in layout.chunks:
        Yc = chunk_matrix(chunk, normal.Jc_perm, KM)
        T = sigma_c[np.ix_(chunk.rows, chunk.rows)] @ Yc
        r = len(chunk.rows)
        blocks = np.einsum("rpi,rpj->pij", Yc.reshape(r, chunk.n_points, 3), T.reshape(r, chunk.n_points, 3), optimize=True)
        cov[chunk.points] += blocks
    return cov


def center_jacobian(pose) -> np.ndarray:
    """(3, 6) derivative of the camera centre ``C = -R^T t`` of a ``cam_from_world`` pose w.r.t.
    its increment ``(dw, dt)`` (``R <- exp(dw) R``, ``t <- t + dt``): ``[-R^T [t]x, -R^T]``."""
    from sfm.geometry.rigid import skew

    Rt = pose.rotation.T
    return np.hstack([-Rt @ skew(pose.translation), -Rt])


def center_covariance(pose, pose_covariance: np.ndarray) -> np.ndarray:
    """(3, 3) covariance of the camera centre from the (6, 6) covariance of the pose increment
    (:attr:`BundleCovariance.poses`), scene units squared, in the gauge of that covariance."""
    J = center_jacobian(pose)
    cov = J @ np.asarray(pose_covariance, dtype=np.float64) @ J.T
    return 0.5 * (cov + cov.T)
