"""Calibrated relative pose: the essential-matrix estimator for RANSAC and its refinement.

The refinement minimizes the Sampson errors of the correspondences, in pixels, over the
five degrees of freedom of a relative pose: a rotation increment ``R <- exp([dw]_x) R``
and a translation direction ``t <- (t + B dt) / |t + B dt|`` with ``B : (3, 2)`` an
orthonormal basis of the tangent plane of the unit sphere at ``t``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfm.estimators.five_point import five_point
from sfm.geometry.essential import homogeneous, pose_from_essential, sampson_error
from sfm.geometry.rigid import Rigid3, skew, so3_exp

_GENERATORS = skew(np.eye(3))  # (3, 3, 3): [e_k]_x


def tangent_basis(t: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane orthogonal to the unit vector ``t : (3,)``."""
    t = np.asarray(t, dtype=np.float64)
    a = np.eye(3)[int(np.argmin(np.abs(t)))]
    b1 = np.cross(t, a)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(t, b1)], axis=1)


def retract(pose: Rigid3, delta: np.ndarray) -> Rigid3:
    """Apply the increment ``delta = (dw (3), dt (2))`` to a pose with unit translation."""
    t = pose.translation / np.linalg.norm(pose.translation)
    t_new = t + tangent_basis(t) @ delta[3:5]
    return Rigid3(so3_exp(delta[:3]) @ pose.rotation, t_new / np.linalg.norm(t_new))


def sampson_residuals_and_jacobian(pose: Rigid3, x1: np.ndarray, x2: np.ndarray, focal1=1.0, focal2=1.0
                                   ) -> tuple[np.ndarray, np.ndarray]:
    """Signed Sampson errors and their derivatives w.r.t. the increment of :func:`retract`.

    Parameters
    ----------
    pose : cam2_from_cam1 with unit translation
    x1, x2 : (N, 2) normalized coordinates
    focal1, focal2 : scalar or (2,) focal lengths in pixels (errors come out in pixels)

    Returns
    -------
    r : (N,) residuals in pixels
    J : (N, 5) d r / d (dw, dt)
    """
    R = pose.rotation
    t = pose.translation / np.linalg.norm(pose.translation)
    E = skew(t) @ R
    B = tangent_basis(t)
    # dE / d parameter: [t]x [e_k]x R for the rotation, [b_j]x R for the translation
    G = np.concatenate([skew(t) @ _GENERATORS @ R, skew(B.T) @ R], axis=0)  # (5, 3, 3)
    h1, h2 = homogeneous(x1), homogeneous(x2)
    w2 = 1.0 / np.broadcast_to(np.asarray(focal2, dtype=np.float64), (2,)) ** 2
    w1 = 1.0 / np.broadcast_to(np.asarray(focal1, dtype=np.float64), (2,)) ** 2
    Ex1 = h1 @ E.T  # (N, 3)
    Etx2 = h2 @ E
    num = np.sum(h2 * Ex1, axis=1)
    den = Ex1[:, 0] ** 2 * w2[0] + Ex1[:, 1] ** 2 * w2[1] + Etx2[:, 0] ** 2 * w1[0] + Etx2[:, 1] ** 2 * w1[1]
    den = np.maximum(den, 1e-300)
    Gx1 = h1 @ np.swapaxes(G, 1, 2)  # (5, N, 3): G_k h1
    Gtx2 = h2 @ G  # (5, N, 3): G_k^T h2
    dnum = np.sum(h2[None] * Gx1, axis=2)  # (5, N)
    dden = 2.0 * (Ex1[None, :, 0] * Gx1[:, :, 0] * w2[0] + Ex1[None, :, 1] * Gx1[:, :, 1] * w2[1]
                  + Etx2[None, :, 0] * Gtx2[:, :, 0] * w1[0] + Etx2[None, :, 1] * Gtx2[:, :, 1] * w1[1])
    sq = np.sqrt(den)
    r = num / sq
    J = (dnum / sq - 0.5 * num * dden / (den * sq)).T
    return r, J


@dataclass(frozen=True)
class RefineResult:
    """Outcome of :func:`refine_relative_pose`: pose, final and initial cost, iterations."""

    pose: Rigid3
    cost: float
    initial_cost: float
    iterations: int


def refine_relative_pose(pose: Rigid3, x1: np.ndarray, x2: np.ndarray, focal1=1.0, focal2=1.0, *,
                         loss_scale: float | None = None, max_iterations: int = 20,
                         tolerance: float = 1e-10) -> RefineResult:
    """Levenberg-Marquardt on the Sampson errors (pixels) of the given correspondences.

    Parameters
    ----------
    pose : starting cam2_from_cam1 (its translation is normalized)
    x1, x2 : (N, 2) normalized coordinates, N >= 5
    focal1, focal2 : focal lengths in pixels
    loss_scale : if given, a Cauchy loss ``s^2 log(1 + r^2 / s^2)`` with this scale in pixels
        (iteratively reweighted); otherwise least squares
    max_iterations : LM iterations
    tolerance : stop when the relative decrease of the cost is below this

    Returns
    -------
    :class:`RefineResult` with the cost ``0.5 * sum(loss(r))``.
    """
    def cost_of(r: np.ndarray) -> float:
        if loss_scale is None:
            return 0.5 * float(r @ r)
        s2 = loss_scale**2
        return 0.5 * s2 * float(np.log1p(r * r / s2).sum())

    pose = Rigid3(pose.rotation, pose.translation / np.linalg.norm(pose.translation))
    r, J = sampson_residuals_and_jacobian(pose, x1, x2, focal1, focal2)
    cost = initial = cost_of(r)
    lam = 1e-4
    it = 0
    for it in range(1, max_iterations + 1):
        w = np.ones_like(r) if loss_scale is None else 1.0 / (1.0 + r * r / loss_scale**2)
        Jw = J * w[:, None]
        H = J.T @ Jw
        g = Jw.T @ r
        improved = False
        for _ in range(10):
            A = H + lam * np.diag(np.diag(H) + 1e-12)
            try:
                step = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            cand = retract(pose, step)
            r_c, J_c = sampson_residuals_and_jacobian(cand, x1, x2, focal1, focal2)
            c = cost_of(r_c)
            if c < cost:
                improved = True
                decrease = (cost - c) / max(cost, 1e-300)
                pose, r, J, cost = cand, r_c, J_c, c
                lam = max(lam / 10.0, 1e-12)
                break
            lam *= 10.0
        if not improved or decrease < tolerance:
            break
    return RefineResult(pose, cost, initial, it)


class EssentialEstimator:
    """Essential matrices for :func:`sfm.estimators.ransac.ransac`.

    Models are stacked ``(M, 3, 3)`` essential matrices; residuals are squared Sampson
    errors in pixels; :meth:`refine` decomposes E with the cheirality test and refines the
    pose on the inliers (:func:`refine_relative_pose`).

    Parameters
    ----------
    x1, x2 : (N, 2) normalized coordinates
    focal1, focal2 : scalar or (2,) focal lengths in pixels
    """

    sample_size = 5

    def __init__(self, x1: np.ndarray, x2: np.ndarray, focal1=1.0, focal2=1.0) -> None:
        self.x1, self.x2 = x1, x2
        self.h1, self.h2 = homogeneous(x1), homogeneous(x2)
        self.num_data = len(x1)
        self.w1 = 1.0 / np.broadcast_to(np.asarray(focal1, dtype=np.float64), (2,)) ** 2
        self.w2 = 1.0 / np.broadcast_to(np.asarray(focal2, dtype=np.float64), (2,)) ** 2
        self.focal1, self.focal2 = focal1, focal2

    def estimate(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return five_point(self.x1[samples], self.x2[samples])

    def residuals_sq(self, models: np.ndarray) -> np.ndarray:
        E = np.asarray(models)
        M = len(E)
        # one matrix product each for E x1 and E^T x2 over all models
        Ex1 = (E.reshape(3 * M, 3) @ self.h1.T).reshape(M, 3, -1)
        Etx2 = (np.swapaxes(E, 1, 2).reshape(3 * M, 3) @ self.h2.T).reshape(M, 3, -1)
        num = Ex1[:, 0] * self.h2[:, 0] + Ex1[:, 1] * self.h2[:, 1] + Ex1[:, 2]  # h2 = (x, y, 1)
        den = (Ex1[:, 0] ** 2 * self.w2[0] + Ex1[:, 1] ** 2 * self.w2[1]
               + Etx2[:, 0] ** 2 * self.w1[0] + Etx2[:, 1] ** 2 * self.w1[1])
        return num * num / np.maximum(den, 1e-300)

    def pose(self, E: np.ndarray, inliers: np.ndarray) -> Rigid3:
        """The pose of ``E`` chosen by the cheirality test on the inliers."""
        return pose_from_essential(E, self.x1[inliers], self.x2[inliers])[0]

    def refine(self, model: np.ndarray, inliers: np.ndarray) -> np.ndarray | None:
        pose = self.pose(model, inliers)
        res = refine_relative_pose(pose, self.x1[inliers], self.x2[inliers], self.focal1, self.focal2,
                                   max_iterations=10)
        E = skew(res.pose.translation) @ res.pose.rotation
        return E / np.linalg.norm(E)


__all__ = ["EssentialEstimator", "RefineResult", "refine_relative_pose", "retract",
           "sampson_residuals_and_jacobian", "sampson_error", "tangent_basis"]
