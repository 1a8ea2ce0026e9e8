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
from sfm.estimators.losses import check_loss, evaluate_loss
from sfm.geometry.essential import homogeneous, pose_candidates, pose_from_essential, sampson_error
from sfm.geometry.rigid import Rigid3, skew

def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation of one axis-angle vector (the scalar path of :func:`so3_exp`, for the LM loop)."""
    theta2 = float(w @ w)
    K = _skew(w)
    if theta2 < 1e-12:
        return np.eye(3) + K + 0.5 * (K @ K)
    theta = np.sqrt(theta2)
    return np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta2) * (K @ K)


def tangent_basis(t: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane orthogonal to the unit vector ``t : (3,)``."""
    t = np.asarray(t, dtype=np.float64)
    a = np.zeros(3)
    a[int(np.argmin(np.abs(t)))] = 1.0
    b1 = _skew(t) @ a
    b1 /= np.sqrt(b1 @ b1)
    return np.column_stack([b1, _skew(t) @ b1])


def _retract(R: np.ndarray, t: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t_new = t + tangent_basis(t) @ delta[3:5]
    return _rodrigues(delta[:3]) @ R, t_new / np.sqrt(t_new @ t_new)


def retract(pose: Rigid3, delta: np.ndarray) -> Rigid3:
    """Apply the increment ``delta = (dw (3), dt (2))`` to a pose with unit translation."""
    t = pose.translation / np.linalg.norm(pose.translation)
    return Rigid3(*_retract(pose.rotation, t, np.asarray(delta, dtype=np.float64)))


def sampson_residuals_and_jacobian(pose: Rigid3, x1: np.ndarray, x2: np.ndarray, focal1=1.0, focal2=1.0
                                   ) -> tuple[np.ndarray, np.ndarray]:
    """Signed Sampson errors and their derivatives w.r.t. the increment of :func:`retract`.

    With ``y = R h1``, ``u = t x h2`` and ``r_c`` the columns of ``R``: ``E h1 = t x y`` and
    ``(E^T h2)_c = -r_c . u``. The rotation increment ``dw_k`` changes ``E`` by
    ``[t]x [e_k]x R`` and the translation increment ``dt_j`` by ``[b_j]x R``; by triple
    products the changes are

    - numerator ``h2^T E h1``: ``(y x (h2 x t))_k`` and ``b_j . (y x h2)``,
    - ``(E h1)_c``: ``delta_kc (t . y) - t_k y_c`` and ``(b_j x y)_c``,
    - ``(E^T h2)_c``: ``(u x r_c)_k`` and ``-b_j . (h2 x r_c)``,

    so everything is a few (N, 3) products.

    Parameters
    ----------
    pose : cam2_from_cam1 with unit translation
    x1, x2 : (N, 2) normalized coordinates (or (N, 3) homogeneous with last coordinate 1)
    focal1, focal2 : scalar or (2,) focal lengths in pixels (errors come out in pixels)

    Returns
    -------
    r : (N,) residuals in pixels
    J : (N, 5) d r / d (dw, dt)
    """
    h1 = x1 if x1.shape[-1] == 3 else homogeneous(x1)
    h2 = x2 if x2.shape[-1] == 3 else homogeneous(x2)
    w2 = 1.0 / np.broadcast_to(np.asarray(focal2, dtype=np.float64), (2,)) ** 2
    w1 = 1.0 / np.broadcast_to(np.asarray(focal1, dtype=np.float64), (2,)) ** 2
    return _sampson(pose.rotation, pose.translation / np.linalg.norm(pose.translation), h1, h2, w1, w2)


def _sampson(R: np.ndarray, t: np.ndarray, h1: np.ndarray, h2: np.ndarray, w1: np.ndarray, w2: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sampson_residuals_and_jacobian` on arrays: homogeneous points, weights ``1 / f^2``.

    All derivative columns of ``(E h1)_c`` and ``(E^T h2)_c`` come from one product of the
    stacked per-point vectors ``[y, u, h2]`` with a fixed (9, 20) matrix.
    """
    B = tangent_basis(t)  # (3, 2)
    St = _skew(t)
    y = h1 @ R.T
    u = h2 @ St.T  # t x h2
    ex = y @ St.T  # E h1 = t x y
    num = np.einsum("ij,ij->i", h2, ex)
    et = -(u @ R[:, :2])  # (E^T h2)_{0,1} = -r_c . u
    den = np.maximum((ex[:, :2] ** 2) @ w2 + (et**2) @ w1, 1e-300)
    ty = y @ t
    # d num: rotation h2 (t.y) - t (y.h2) (= -(y x (t x h2))), translation B^T (y x h2)
    yh2 = np.einsum("ij,ij->i", y, h2)
    yxh2 = y[:, [1, 2, 0]] * h2[:, [2, 0, 1]] - y[:, [2, 0, 1]] * h2[:, [1, 2, 0]]
    dnum = np.concatenate([h2 * ty[:, None] - yh2[:, None] * t, yxh2 @ B], axis=1)
    # rows of the (9, 20) map from [y, u, h2] to the columns of d(E h1)_0, d(E h1)_1,
    # d(E^T h2)_0, d(E^T h2)_1 (5 each); the (t . y) delta terms are added after
    M = np.zeros((9, 4, 5))
    for c in range(2):
        M[0:3, c, :3] = -np.outer(np.eye(3)[c], t)  # rotation: -t_k y_c
        M[0:3, c, 3:] = _skew(B[:, 0])[c][:, None] * np.array([1.0, 0.0]) + _skew(B[:, 1])[c][:, None] * np.array([0.0, 1.0])
        Sr = _skew(R[:, c])
        M[3:6, 2 + c, :3] = Sr  # rotation: (u x r_c)_k = (u @ [r_c]x)_k
        M[6:9, 2 + c, 3:] = -Sr @ B  # translation: -b_j . (h2 x r_c)
    D = (np.concatenate([y, u, h2], axis=1) @ M.reshape(9, 20)).reshape(-1, 4, 5)
    D[:, 0, 0] += ty
    D[:, 1, 1] += ty
    coef = np.concatenate([ex[:, :2] * w2, et * w1], axis=1)  # (N, 4)
    dden = 2.0 * np.einsum("nk,nkp->np", coef, D)
    sq = np.sqrt(den)
    r = num / sq
    J = dnum / sq[:, None] - (0.5 * num / (den * sq))[:, None] * dden
    return r, J


@dataclass(frozen=True)
class RefineResult:
    """Outcome of :func:`refine_relative_pose`: pose, final and initial cost, iterations."""

    pose: Rigid3
    cost: float
    initial_cost: float
    iterations: int


def refine_relative_pose(pose: Rigid3, x1: np.ndarray, x2: np.ndarray, focal1=1.0, focal2=1.0, *,
                         loss: str = "trivial", loss_scale: float = 1.0, max_iterations: int = 20,
                         tolerance: float = 1e-10) -> RefineResult:
    """Levenberg-Marquardt on the Sampson errors (pixels) of the given correspondences.

    Parameters
    ----------
    pose : starting cam2_from_cam1 (its translation is normalized)
    x1, x2 : (N, 2) normalized coordinates, N >= 5
    focal1, focal2 : focal lengths in pixels
    loss, loss_scale : a loss of :mod:`sfm.estimators.losses` (``"trivial"`` is least squares)
        and its scale in pixels; robust losses are iteratively reweighted
    max_iterations : LM iterations
    tolerance : stop when the relative decrease of the cost is below this, or the step is
        below ``tolerance`` (radians and unit-sphere units)

    Returns
    -------
    :class:`RefineResult` with the cost ``0.5 * sum(rho(r^2))``.
    """
    check_loss(loss, loss_scale)

    def cost_of(r: np.ndarray) -> float:
        return 0.5 * float(evaluate_loss(loss, loss_scale, r * r)[0].sum())

    R, t = pose.rotation, pose.translation / np.linalg.norm(pose.translation)
    h1, h2 = homogeneous(x1), homogeneous(x2)
    w1 = 1.0 / np.broadcast_to(np.asarray(focal1, dtype=np.float64), (2,)) ** 2
    w2 = 1.0 / np.broadcast_to(np.asarray(focal2, dtype=np.float64), (2,)) ** 2
    r, J = _sampson(R, t, h1, h2, w1, w2)
    cost = initial = cost_of(r)
    lam = 1e-4
    it = 0
    for it in range(1, max_iterations + 1):
        w = evaluate_loss(loss, loss_scale, r * r)[1]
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
            R_c, t_c = _retract(R, t, step)
            r_c, J_c = _sampson(R_c, t_c, h1, h2, w1, w2)
            c = cost_of(r_c)
            if c < cost:
                improved = True
                decrease = (cost - c) / max(cost, 1e-300)
                R, t, r, J, cost = R_c, t_c, r_c, J_c, c
                decrease = min(decrease, float(np.abs(step).max()))
                lam = max(lam / 10.0, 1e-12)
                break
            lam *= 10.0
        if not improved or decrease < tolerance:
            break
    return RefineResult(Rigid3(R, t), cost, initial, it)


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
        # no root polishing: the local optimisation refines every model that matters
        return five_point(self.x1[samples], self.x2[samples], polish=False)

    def residuals_sq(self, models: np.ndarray, subset: np.ndarray | None = None) -> np.ndarray:
        E = np.asarray(models)
        M = len(E)
        h1, h2 = (self.h1, self.h2) if subset is None else (self.h1[subset], self.h2[subset])
        # one matrix product each for E x1 and E^T x2 over all models
        Ex1 = (E.reshape(3 * M, 3) @ h1.T).reshape(M, 3, -1)
        Etx2 = (np.swapaxes(E, 1, 2).reshape(3 * M, 3) @ h2.T).reshape(M, 3, -1)
        num = Ex1[:, 0] * h2[:, 0] + Ex1[:, 1] * h2[:, 1] + Ex1[:, 2]  # h2 = (x, y, 1)
        den = (Ex1[:, 0] ** 2 * self.w2[0] + Ex1[:, 1] ** 2 * self.w2[1]
               + Etx2[:, 0] ** 2 * self.w1[0] + Etx2[:, 1] ** 2 * self.w1[1])
        return num * num / np.maximum(den, 1e-300)

    #: the cheirality vote uses at most this many inliers (spread over the set)
    max_cheirality_points = 200
    #: the local optimisation refines on at most this many inliers (spread over the set); it
    #: only has to lift a model to the inlier set for scoring, the final refinement uses all
    max_lo_points = 300

    @staticmethod
    def _spread(mask: np.ndarray, at_most: int) -> np.ndarray:
        idx = np.flatnonzero(mask)
        if len(idx) > at_most:
            idx = idx[np.linspace(0, len(idx) - 1, at_most).astype(int)]
        return idx

    def pose(self, E: np.ndarray, inliers: np.ndarray) -> Rigid3:
        """The pose of ``E`` chosen by the cheirality test on (up to 200 of) the inliers."""
        idx = self._spread(inliers, self.max_cheirality_points)
        return pose_from_essential(E, self.x1[idx], self.x2[idx])[0]

    def refine(self, model: np.ndarray, inliers: np.ndarray) -> np.ndarray | None:
        # any of the four decompositions of E gives +-E back (the twisted pair flips the sign),
        # so the cheirality vote is not needed to refine E for scoring
        R, t = pose_candidates(model)
        pose = Rigid3(R[0], t[0])
        idx = self._spread(inliers, self.max_lo_points)
        res = refine_relative_pose(pose, self.x1[idx], self.x2[idx], self.focal1, self.focal2,
                                   max_iterations=4, tolerance=1e-5)
        E = skew(res.pose.translation) @ res.pose.rotation
        return E / np.linalg.norm(E)


__all__ = ["EssentialEstimator", "RefineResult", "refine_relative_pose", "retract",
           "sampson_residuals_and_jacobian", "sampson_error", "tangent_basis"]
