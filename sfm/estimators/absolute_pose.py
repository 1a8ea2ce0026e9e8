"""Calibrated absolute pose: our P3P solver, its RANSAC estimator and the pose refinement.

P3P after Persson & Nordberg, "Lambda Twist: An Accurate Fast Robust Perspective Three Point
(P3P) Solver", ECCV 2018, batched over many minimal samples. With unit bearings ``y_i`` and
world points ``x_i`` (``i = 1, 2, 3``) the unknown depths ``lambda_i`` of the points along their
bearings satisfy

    |lambda_i y_i - lambda_j y_j|^2 = lambda_i^2 + lambda_j^2 + b_ij lambda_i lambda_j = a_ij,

``a_ij = |x_i - x_j|^2``, ``b_ij = -2 y_i . y_j``: three quadrics ``L^T M_ij L = a_ij`` in
``L = (lambda_1, lambda_2, lambda_3)``. Eliminating the right-hand sides gives two homogeneous
conics ``D1 = a_23 M_12 - a_12 M_23`` and ``D2 = a_23 M_13 - a_13 M_23`` through the (up to four)
solutions. A degenerate member ``D0 = p D1 + q D2`` of their pencil (``det D0 = 0``, a cubic in
``q / p``, solved in closed form and polished by Newton) is a pair of lines through those
solutions: with its eigenvalues ``s_- < 0 = s_0 < s_+`` and eigenvectors ``e_-, e_0, e_+``, the
lines are ``sqrt(s_+) e_+ . L = +-sqrt(-s_-) e_- . L``. Each line meets a second member of the
pencil in two points (a quadratic), whose scale follows from the sum of the three distance
equations; the depths are polished by Gauss-Newton on the three equations, and the pose by
aligning the triangle of camera points ``lambda_i y_i`` with the world triangle.

Every real root of the cubic would do in exact arithmetic (when only one is real, its line
pair is real; when three are, either all are or there is no real solution), so the root whose
line pair is best conditioned (largest ``min(-s_-, s_+)`` of the normalized ``D0``) is taken.

Near-degenerate configurations, as for every P3P solver: nearly collinear world points (the
rotation about their line is undetermined), camera centres near the *danger cylinder* (the
cylinder through the three points perpendicular to their plane, where two solutions merge and
the Jacobian of the distance equations is singular: accuracy falls to about the square root
of the distance to it) and far points (small angles between the bearings). ``tests/
test_absolute_pose.py`` measures the recovery rates of each.

The estimator (:class:`AbsolutePoseEstimator`) follows the protocol of
:func:`sfm.estimators.ransac.ransac`; models are stacked ``(M, 3, 4)`` matrices ``[R | t]``
(``cam_from_world``), residuals squared reprojection errors in pixels through the camera
model (distortion included), with points behind the camera as outliers. The refinement
(:func:`refine_absolute_pose`) is Levenberg-Marquardt on the reprojection errors over the six
degrees of freedom of :func:`retract_pose`: ``cam_from_world <- (exp([dw]x), dt) * cam_from_world``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from sfm.conventions import make_rng
from sfm.estimators.losses import check_loss, evaluate_loss
from sfm.estimators.ransac import RansacOptions, ransac
from sfm.estimators.relative_pose import RefineResult
from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3, skew, so3_exp
from sfm.validation import as_points, check_fields_at_least, in_range, positive, same_length

#: Gauss-Newton steps on the depths of each P3P solution.
_DEPTH_STEPS = 3
#: Newton steps polishing each root of the cubic.
_CUBIC_STEPS = 3
#: Relative tolerance below which a negative discriminant counts as zero (a double root).
_TANGENT_RTOL = 1e-10


# ----------------------------------------------------------------------------- P3P


def _real_cubic_roots(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Real roots of ``x^3 + a x^2 + b x + c`` (all ``(K,)``), in closed form, Newton-polished.

    Returns
    -------
    roots : (K, 3) the real roots (the first always valid, the others where ``valid``)
    valid : (K, 3) bool
    """
    p = b - a * a / 3.0
    q = (2.0 * a * a * a - 9.0 * a * b) / 27.0 + c
    disc = 0.25 * q * q + p * p * p / 27.0
    three = disc < 0.0
    roots = np.zeros(a.shape + (3,))
    with np.errstate(all="ignore"):
        # one real root (Cardano, without cancellation)
        big = -np.sign(q + (q == 0)) * np.cbrt(0.5 * np.abs(q) + np.sqrt(np.maximum(disc, 0.0)))
        small = np.where(big != 0.0, -p / (3.0 * np.where(big != 0.0, big, 1.0)), 0.0)
        one = big + small
        # three real roots (trigonometric)
        r = np.sqrt(np.maximum(-p / 3.0, 0.0))
        cos3 = np.clip(-0.5 * q / np.where(r > 0, r * r * r, 1.0), -1.0, 1.0)
        phi = np.arccos(cos3) / 3.0
        for k in range(3):
            trig = 2.0 * r * np.cos(phi - 2.0 * np.pi * k / 3.0)
            roots[..., k] = np.where(three, trig, one if k == 0 else 0.0) - a / 3.0
        for _ in range(_CUBIC_STEPS):
            x = roots
            f = ((x + a[..., None]) * x + b[..., None]) * x + c[..., None]
            df = (3.0 * x + 2.0 * a[..., None]) * x + b[..., None]
            step = np.where(np.abs(df) > 1e-300, f / np.where(df != 0, df, 1.0), 0.0)
            roots = np.where(np.isfinite(step), x - step, x)
    valid = np.zeros(roots.shape, bool)
    valid[..., 0] = True
    valid[..., 1:] = three[..., None]
    return roots, valid & np.isfinite(roots)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Cross products of ``(..., 3)`` stacks (``np.cross`` without its per-call overhead)."""
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], axis=-1)


def _det_coefficients(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, ...]:
    """Coefficients of ``det(A + g B) = c3 g^3 + c2 g^2 + c1 g + c0`` for ``(K, 3, 3)`` stacks."""

    def det3(u, v, w):  # det of the matrix with columns u, v, w
        return np.einsum("ki,ki->k", u, _cross(v, w))

    a0, a1, a2 = A[:, :, 0], A[:, :, 1], A[:, :, 2]
    b0, b1, b2 = B[:, :, 0], B[:, :, 1], B[:, :, 2]
    c0 = det3(a0, a1, a2)
    c1 = det3(b0, a1, a2) + det3(a0, b1, a2) + det3(a0, a1, b2)
    c2 = det3(a0, b1, b2) + det3(b0, a1, b2) + det3(b0, b1, a2)
    c3 = det3(b0, b1, b2)
    return c3, c2, c1, c0


def _frames(p: np.ndarray) -> np.ndarray:
    """(K, 3, 3) orthonormal frames (columns) of triangles ``p : (K, 3, 3)`` (rows are vertices):
    the first edge, the second made orthogonal to it (twice, against rounding), their normal.
    NaN for triangles whose height is below 1e-10 of their second edge (collinear vertices)."""
    u = p[:, 1] - p[:, 0]
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    e = p[:, 2] - p[:, 0]
    w = e - np.einsum("ki,ki->k", u, e)[:, None] * u
    w = w - np.einsum("ki,ki->k", u, w)[:, None] * u
    height = np.linalg.norm(w, axis=1)
    flat = ~(height > 1e-10 * np.linalg.norm(e, axis=1))
    w = w / np.where(flat, np.nan, height)[:, None]
    return np.stack([u, w, _cross(u, w)], axis=2)


def p3p(bearings: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All poses ``cam_from_world`` of (stacks of) three bearing-point correspondences.

    Parameters
    ----------
    bearings : (K, 3, 3) or (3, 3) bearing vectors in the camera frame, one per row (normalized
        here; rows of a sample must be distinct directions)
    points : (K, 3, 3) or (3, 3) the world points, one per row

    Returns
    -------
    R : (M, 3, 3) rotations, ``x_cam = R @ x_world + t``
    t : (M, 3) translations
    sample : (M,) index of the sample each pose solves, at most 4 per sample (all zeros for a
        single sample); only solutions with every point in front of the camera (positive depths)
    """
    y = np.asarray(bearings, dtype=np.float64)
    x = np.asarray(points, dtype=np.float64)
    if y.ndim == 2:
        y, x = y[None], x[None]
    if y.ndim != 3 or y.shape[1:] != (3, 3):
        raise ValueError(f"bearings: expected shape (K, 3, 3) or (3, 3), got {np.shape(bearings)}")
    if x.shape != y.shape:
        raise ValueError(f"points: expected the shape of bearings {y.shape}, got {np.shape(points)}")
    if not (np.isfinite(y).all() and np.isfinite(x).all()):
        raise ValueError("bearings, points: have NaN or infinite values")
    K = len(y)
    with np.errstate(all="ignore"):
        y = y / np.linalg.norm(y, axis=2, keepdims=True)
        d = x[:, [0, 0, 1]] - x[:, [1, 2, 2]]  # x1 - x2, x1 - x3, x2 - x3
        a = np.einsum("kij,kij->ki", d, d)  # a12, a13, a23
        scale = a.sum(axis=1) / 3.0  # lengths normalized for the conditioning
        a = a / np.where(scale > 0, scale, 1.0)[:, None]
        a12, a13, a23 = a[:, 0], a[:, 1], a[:, 2]
        c12 = np.einsum("ki,ki->k", y[:, 0], y[:, 1])  # -b_ij / 2
        c13 = np.einsum("ki,ki->k", y[:, 0], y[:, 2])
        c23 = np.einsum("ki,ki->k", y[:, 1], y[:, 2])
        M12, M13, M23 = np.zeros((3, K, 3, 3))
        M12[:, 0, 0] = M12[:, 1, 1] = M13[:, 0, 0] = M13[:, 2, 2] = M23[:, 1, 1] = M23[:, 2, 2] = 1.0
        M12[:, 0, 1] = M12[:, 1, 0] = -c12
        M13[:, 0, 2] = M13[:, 2, 0] = -c13
        M23[:, 1, 2] = M23[:, 2, 1] = -c23
        Msum = M12 + M13 + M23
        D1 = a23[:, None, None] * M12 - a12[:, None, None] * M23
        D2 = a23[:, None, None] * M13 - a13[:, None, None] * M23
        D1 = D1 / np.linalg.norm(D1, axis=(1, 2), keepdims=True)
        D2 = D2 / np.linalg.norm(D2, axis=(1, 2), keepdims=True)
        # degenerate members of the pencil: det(D1 + g D2) = 0, or det(h D1 + D2) = 0 with h = 1 / g
        c3, c2, c1, c0 = _det_coefficients(D1, D2)
        forward = np.abs(c3) >= np.abs(c0)
        lead = np.where(forward, c3, c0)
        lead = np.where(lead != 0, lead, 1e-300)
        roots, valid = _real_cubic_roots(np.where(forward, c2, c1) / lead, np.where(forward, c1, c2) / lead,
                                         np.where(forward, c0, c3) / lead)
        pw = np.where(forward[:, None], 1.0, roots)  # (K, 3): D0 = pw D1 + qw D2
        qw = np.where(forward[:, None], roots, 1.0)
        D0 = pw[:, :, None, None] * D1[:, None] + qw[:, :, None, None] * D2[:, None]
        D0 = D0 / np.linalg.norm(D0, axis=(2, 3), keepdims=True)
        valid &= np.isfinite(D0).all(axis=(2, 3))
        w = np.zeros((K, 3, 3))
        E = np.zeros((K, 3, 3, 3))
        w[valid], E[valid] = np.linalg.eigh(D0[valid])  # ascending eigenvalues
        score = np.where(valid, np.minimum(-w[..., 0], w[..., 2]), -np.inf)
        best = np.argmax(score, axis=1)
        kk = np.arange(K)
        w, E = w[kk, best], E[kk, best]
        pw, qw = pw[kk, best], qw[kk, best]
        norm_pq = np.hypot(pw, qw)
        Dc = (-qw / norm_pq)[:, None, None] * D1 + (pw / norm_pq)[:, None, None] * D2  # a second member
        sm = np.sqrt(np.maximum(-w[:, 0], 0.0))[:, None]
        sp = np.sqrt(np.maximum(w[:, 2], 0.0))[:, None]
        e_m, e_0, e_p = E[:, :, 0], E[:, :, 1], E[:, :, 2]
        lams = []
        for sign in (1.0, -1.0):
            direction = sm * e_p - sign * sp * e_m  # on the line sqrt(s+) e+.L = sign sqrt(-s-) e-.L, with e_0
            A_ = np.einsum("ki,kij,kj->k", e_0, Dc, e_0)
            B_ = np.einsum("ki,kij,kj->k", e_0, Dc, direction)
            C_ = np.einsum("ki,kij,kj->k", direction, Dc, direction)
            disc = B_ * B_ - A_ * C_
            tangent = (disc < 0) & (disc > -_TANGENT_RTOL * (B_ * B_ + np.abs(A_ * C_)))
            disc = np.where(tangent, 0.0, disc)
            root = np.sqrt(disc)
            qq = -(B_ + np.where(B_ >= 0, 1.0, -1.0) * root)
            for alpha, beta in ((qq, A_), (C_, qq)):
                L = alpha[:, None] * e_0 + beta[:, None] * direction
                L = np.where((disc >= 0)[:, None], L, np.nan)
                lams.append(L)
        L = np.stack(lams, axis=1)  # (K, 4, 3)
        quad = np.einsum("kai,kij,kaj->ka", L, Msum, L)
        L = L * (np.sqrt(a.sum(axis=1)[:, None] / quad) * np.sign(L.sum(axis=2)))[:, :, None]
        L = _polish_depths(L, a, c12, c13, c23)
        ok = np.isfinite(L).all(axis=2) & (L > 0).all(axis=2)
        k_idx, s_idx = np.nonzero(ok)
        L = L[k_idx, s_idx] * np.sqrt(scale[k_idx])[:, None]
        Xc = L[:, :, None] * y[k_idx]  # (M, 3, 3) camera points
        Xw = x[k_idx]
        R = _frames(Xc) @ np.swapaxes(_frames(Xw), 1, 2)
        t = Xc.mean(axis=1) - np.einsum("mij,mj->mi", R, Xw.mean(axis=1))
    good = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
    R, t, k_idx = R[good], t[good], k_idx[good]
    # the same solution found on both lines (a tangent line pair): keep it once
    if len(R) > 1:
        key = np.concatenate([k_idx[:, None].astype(np.float64), t], axis=1)
        order = np.lexsort(key.T[::-1])
        same = np.zeros(len(R), bool)
        dR = np.abs(R[order][1:] - R[order][:-1]).max(axis=(1, 2))
        dt = np.abs(t[order][1:] - t[order][:-1]).max(axis=1) / (1.0 + np.abs(t[order][1:]).max(axis=1))
        same[order[1:]] = (k_idx[order][1:] == k_idx[order][:-1]) & (dR < 1e-12) & (dt < 1e-12)
        R, t, k_idx = R[~same], t[~same], k_idx[~same]
    return R, t, k_idx.astype(np.int64)


def _polish_depths(L: np.ndarray, a: np.ndarray, c12: np.ndarray, c13: np.ndarray, c23: np.ndarray) -> np.ndarray:
    """Gauss-Newton on the three distance equations for depths ``L : (K, S, 3)``; a step is kept
    only where it lowers the residual."""

    def residual(L):
        l1, l2, l3 = L[..., 0], L[..., 1], L[..., 2]
        return np.stack([l1 * l1 + l2 * l2 - 2.0 * c12[:, None] * l1 * l2 - a[:, None, 0],
                         l1 * l1 + l3 * l3 - 2.0 * c13[:, None] * l1 * l3 - a[:, None, 1],
                         l2 * l2 + l3 * l3 - 2.0 * c23[:, None] * l2 * l3 - a[:, None, 2]], -1)

    f = residual(L)
    for _ in range(_DEPTH_STEPS):
        l1, l2, l3 = L[..., 0], L[..., 1], L[..., 2]
        zero = np.zeros_like(l1)
        # the columns of the Jacobian d f / d L; J^-1 f by the adjugate (rows: crosses of columns / det)
        c0 = np.stack([2 * l1 - 2 * c12[:, None] * l2, 2 * l1 - 2 * c13[:, None] * l3, zero], -1)
        c1 = np.stack([2 * l2 - 2 * c12[:, None] * l1, zero, 2 * l2 - 2 * c23[:, None] * l3], -1)
        c2 = np.stack([zero, 2 * l3 - 2 * c13[:, None] * l1, 2 * l3 - 2 * c23[:, None] * l2], -1)
        adj = np.stack([_cross(c1, c2), _cross(c2, c0), _cross(c0, c1)], axis=-2)
        det = np.einsum("...i,...i->...", c0, adj[..., 0, :])
        usable = np.isfinite(det) & (np.abs(det) > 1e-14) & np.isfinite(f).all(axis=-1)
        step = np.einsum("...ij,...j->...i", adj, f) / np.where(usable, det, 1.0)[..., None]
        L_new = L - np.where(usable[..., None], step, 0.0)
        f_new = residual(L_new)
        better = usable & (np.abs(f_new).max(axis=-1) < np.abs(f).max(axis=-1))
        L = np.where(better[..., None], L_new, L)
        f = np.where(better[..., None], f_new, f)
    return L


# ----------------------------------------------------------------------------- residuals and refinement


def pose_from_model(model: np.ndarray) -> Rigid3 | None:
    """The :class:`Rigid3` of a ``(3, 4)`` model ``[R | t]``, ``R`` projected onto the rotations
    (the nearest by SVD: the products of a minimal solution drift from orthonormality by rounding
    in near-degenerate configurations); None where it is not finite or not near a rotation."""
    model = np.asarray(model, dtype=np.float64)
    if model.shape != (3, 4) or not np.isfinite(model).all():
        return None
    U, sv, Vt = np.linalg.svd(model[:, :3])
    if np.linalg.det(U @ Vt) < 0 or sv.min() < 0.5 or sv.max() > 2.0:
        return None
    return Rigid3(U @ Vt, model[:, 3])


def retract_pose(pose: Rigid3, delta: np.ndarray) -> Rigid3:
    """``(exp([dw]x), dt) * pose`` for ``delta = (dw (3) radians, dt (3))``: the increment acts in
    the camera frame, ``x_cam <- exp([dw]x) x_cam + dt``."""
    delta = np.asarray(delta, dtype=np.float64).reshape(6)
    dR = so3_exp(delta[:3])
    return Rigid3(dR @ pose.rotation, dR @ pose.translation + delta[3:])


def _project(R: np.ndarray, t: np.ndarray, points: np.ndarray, camera: Camera, r2_limit: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera points, pixels and validity of ``points (N, 3)`` under one pose ``R, t``."""
    Xc = points @ R.T + t
    z = Xc[:, 2]
    ok = z > 0
    xn = np.where(ok[:, None], Xc[:, :2] / np.where(ok, z, 1.0)[:, None], 0.0)
    ok &= np.einsum("ni,ni->n", xn, xn) <= r2_limit
    xn = np.where(ok[:, None], xn, 0.0)
    return Xc, xn, ok


def reprojection_residuals_and_jacobian(pose: Rigid3, pixels: np.ndarray, points: np.ndarray, camera: Camera
                                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reprojection errors and their derivatives with respect to the increment of :func:`retract_pose`.

    With ``X_c = R X + t`` the camera point, ``x_n = (X_c[0], X_c[1]) / X_c[2]`` and the pixel
    ``p = img_from_normalized(x_n)`` (distortion included), the increment changes ``X_c`` by
    ``-[X_c]x dw + dt``, so ``d p / d (dw, dt) = (d p / d x_n) (d x_n / d X_c) [-[X_c]x | I]``.

    Parameters
    ----------
    pose : cam_from_world
    pixels : (N, 2) observed pixels
    points : (N, 3) world points
    camera : the camera model

    Returns
    -------
    r : (N, 2) projected minus observed pixels (0 where the point is behind the camera)
    J : (N, 2, 6) d r / d (dw, dt) (0 where behind)
    front : (N,) bool, the point is in front of the camera
    """
    pixels = as_points("pixels", pixels, 2)
    points = as_points("points", points, 3)
    same_length(("pixels", "points"), pixels, points)
    return _residuals_and_jacobian(pose.rotation, pose.translation, pixels, points, camera, np.inf)


def _residuals_and_jacobian(R, t, pixels, points, camera, r2_limit):
    Xc, xn, ok = _project(R, t, points, camera, r2_limit)
    proj, d_xn, _ = camera.img_from_normalized_jacobian(xn)
    z = np.where(ok, Xc[:, 2], 1.0)
    dxn_dXc = np.zeros((len(Xc), 2, 3))
    dxn_dXc[:, 0, 0] = dxn_dXc[:, 1, 1] = 1.0 / z
    dxn_dXc[:, :, 2] = -xn / z[:, None]
    dXc = np.concatenate([-skew(Xc), np.broadcast_to(np.eye(3), (len(Xc), 3, 3))], axis=2)  # (N, 3, 6)
    J = d_xn @ dxn_dXc @ dXc
    r = np.where(ok[:, None], proj - pixels, 0.0)
    return r, np.where(ok[:, None, None], J, 0.0), ok


def refine_absolute_pose(pose: Rigid3, pixels: np.ndarray, points: np.ndarray, camera: Camera, *,
                         loss: str = "trivial", loss_scale: float = 1.0, max_iterations: int = 20,
                         tolerance: float = 1e-10) -> RefineResult:
    """Levenberg-Marquardt on the reprojection errors (pixels) of 2D-3D correspondences.

    Parameters
    ----------
    pose : starting cam_from_world
    pixels : (N, 2) observed pixels, N >= 3
    points : (N, 3) world points; those behind the starting pose are left out, and a step that
        puts a point behind the camera is refused
    camera : the camera model (distortion included)
    loss, loss_scale : a loss of :mod:`sfm.estimators.losses` and its scale in pixels (robust
        losses are iteratively reweighted)
    max_iterations : LM iterations
    tolerance : stop when the relative decrease of the cost, or the largest step (radians and
        units of the points), is below this

    Returns
    -------
    :class:`~sfm.estimators.relative_pose.RefineResult` with the cost ``0.5 * sum(rho(|r|^2))``.
    """
    check_loss(loss, loss_scale)
    pixels = as_points("pixels", pixels, 2)
    points = as_points("points", points, 3)
    same_length(("pixels", "points"), pixels, points)
    R, t = pose.rotation, pose.translation
    front = (points @ R[2] + t[2]) > 0
    pixels, points = pixels[front], points[front]

    def evaluate(R, t):
        r, J, ok = _residuals_and_jacobian(R, t, pixels, points, camera, np.inf)
        s = np.einsum("ni,ni->n", r, r)
        cost = 0.5 * float(evaluate_loss(loss, loss_scale, s)[0].sum()) if ok.all() else math.inf
        return r, J, s, cost

    r, J, s, cost = evaluate(R, t)
    initial = cost
    lam = 1e-4
    it = 0
    if len(points) < 3 or not math.isfinite(cost):
        return RefineResult(Rigid3(R, t), cost, initial, 0)
    for it in range(1, max_iterations + 1):
        w = evaluate_loss(loss, loss_scale, s)[1]
        Jf = J.reshape(-1, 6)
        Jw = Jf * np.repeat(w, 2)[:, None]
        H = Jf.T @ Jw
        g = Jw.T @ r.reshape(-1)
        improved = False
        decrease = 0.0
        for _ in range(10):
            A = H + lam * np.diag(np.diag(H) + 1e-12)
            try:
                step = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            dR = so3_exp(step[:3])
            R_c, t_c = dR @ R, dR @ t + step[3:]
            r_c, J_c, s_c, c = evaluate(R_c, t_c)
            if c < cost:
                improved = True
                decrease = min((cost - c) / max(cost, 1e-300), float(np.abs(step).max()))
                R, t, r, J, s, cost = R_c, t_c, r_c, J_c, s_c, c
                lam = max(lam / 10.0, 1e-12)
                break
            lam *= 10.0
        if not improved or decrease < tolerance:
            break
    # re-orthonormalize against the accumulated rounding of the products
    U, _, Vt = np.linalg.svd(R)
    return RefineResult(Rigid3(U @ Vt, t), cost, initial, it)


# ----------------------------------------------------------------------------- estimator


class AbsolutePoseEstimator:
    """Absolute poses for :func:`sfm.estimators.ransac.ransac`.

    Models are stacked ``(M, 3, 4)`` matrices ``[R | t]`` (cam_from_world) from :func:`p3p`;
    residuals are squared reprojection errors in pixels through ``camera`` (distortion
    included), ``inf`` for points behind the camera or projecting beyond twice the largest
    radius of the observed rays (where a distortion polynomial may fold back onto the image);
    :meth:`refine` is :func:`refine_absolute_pose` on (up to ``max_lo_points`` of) the inliers.

    Parameters
    ----------
    pixels : (N, 2) observed pixels (their rays must be finite: see ``Camera.rays``)
    points : (N, 3) world points
    camera : the camera model
    """

    sample_size = 3
    #: the local optimisation refines on at most this many inliers (spread over the set)
    max_lo_points = 300

    def __init__(self, pixels: np.ndarray, points: np.ndarray, camera: Camera) -> None:
        self.pixels = np.asarray(pixels, dtype=np.float64)
        self.points = np.asarray(points, dtype=np.float64)
        self.camera = camera
        self.num_data = len(self.pixels)
        self.bearings = camera.rays(self.pixels)
        xn = self.bearings[:, :2] / self.bearings[:, 2:]
        self.r2_limit = 4.0 * float(np.max(np.einsum("ni,ni->n", xn, xn), initial=0.0)) + 1e-12
        self._plain = not camera.has_distortion
        self._focal, self._pp = camera.focal, camera.principal_point

    def estimate(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R, t, sample = p3p(self.bearings[samples], self.points[samples])
        return np.concatenate([R, t[:, :, None]], axis=2), sample

    def residuals_sq(self, models: np.ndarray, subset: np.ndarray | None = None) -> np.ndarray:
        P = np.asarray(models, dtype=np.float64).reshape(-1, 3, 4)
        X = self.points if subset is None else self.points[subset]
        obs = self.pixels if subset is None else self.pixels[subset]
        Xc = np.einsum("mij,nj->mni", P[:, :, :3], X) + P[:, None, :, 3]
        z = Xc[..., 2]
        with np.errstate(all="ignore"):
            xn = Xc[..., :2] / z[..., None]
        r2n = np.einsum("mni,mni->mn", xn, xn)
        ok = (z > 0) & (r2n <= self.r2_limit)
        xn = np.where(ok[..., None], xn, 0.0)
        if self._plain:
            proj = xn * self._focal + self._pp
        else:
            proj = self.camera.img_from_normalized(xn.reshape(-1, 2)).reshape(xn.shape)
        d = proj - obs
        return np.where(ok, np.einsum("mni,mni->mn", d, d), np.inf)

    @staticmethod
    def _spread(mask: np.ndarray, at_most: int) -> np.ndarray:
        idx = np.flatnonzero(mask)
        if len(idx) > at_most:
            idx = idx[np.linspace(0, len(idx) - 1, at_most).astype(int)]
        return idx

    def refine(self, model: np.ndarray, inliers: np.ndarray, max_iterations: int = 5,
               max_points: int | None = None) -> np.ndarray | None:
        idx = self._spread(inliers, self.max_lo_points if max_points is None else max_points)
        if len(idx) < 4:
            return None
        pose = pose_from_model(model)
        if pose is None:
            return None
        res = refine_absolute_pose(pose, self.pixels[idx], self.points[idx], self.camera,
                                   max_iterations=max_iterations, tolerance=1e-8)
        if not math.isfinite(res.cost):
            return None
        return res.pose.matrix


# ----------------------------------------------------------------------------- the whole estimate


@dataclass(frozen=True)
class AbsolutePoseOptions:
    """Options of :func:`estimate_absolute_pose`.

    Attributes
    ----------
    max_error_px : inlier threshold on the reprojection error, pixels
    confidence : RANSAC confidence of having drawn one all-inlier sample
    min_trials, max_trials : bounds on the number of minimal samples (of three)
    trials_multiplier : RANSAC draws this many times the samples its stopping rule asks for
    min_inliers : fewer inliers than this is a failure ("no consensus"); at least 4, since three
        points have up to four poses
    refine_rounds : the final refinement (least squares on all inliers, then the inliers
        selected again) at most this often, or until the inliers no longer change
    min_spread : the inliers' world points are degenerate when the second singular value of
        their centred coordinates is below this fraction of the first (nearly collinear: the
        rotation about their line is undetermined)
    seed : used when no generator is passed
    """

    max_error_px: float = 3.0
    confidence: float = 0.9999
    min_trials: int = 10
    max_trials: int = 10000
    trials_multiplier: float = 3.0
    min_inliers: int = 12
    refine_rounds: int = 3
    min_spread: float = 1e-3
    seed: int = 0

    def __post_init__(self) -> None:
        positive("max_error_px", self.max_error_px)
        in_range("confidence", self.confidence, 0.0, 1.0, lo_open=True, hi_open=True)
        check_fields_at_least(self, 0, "min_trials")
        check_fields_at_least(self, 1, "max_trials", "trials_multiplier", "refine_rounds")
        check_fields_at_least(self, 4, "min_inliers")
        if int(self.max_trials) < max(1, int(self.min_trials)):
            raise ValueError(f"max_trials: must be >= max(1, min_trials), got {self.max_trials}")
        in_range("min_spread", self.min_spread, 0.0, 1.0, hi_open=True)


@dataclass
class AbsolutePoseResult:
    """Outcome of :func:`estimate_absolute_pose`.

    Attributes
    ----------
    success : a pose with at least ``min_inliers`` inliers and a non-degenerate inlier set
    cam_from_world : the pose (also on a degenerate failure, for inspection), or None
    inlier_mask : (N,) bool over the input correspondences
    num_inliers : int
    rms_px : RMS reprojection error of the inliers, pixels (NaN without a pose)
    errors_px : (N,) reprojection errors, pixels (inf behind the camera or not usable)
    reason : why it failed (``"too few correspondences: ..."``, ``"no consensus: ..."``,
        ``"degenerate: ..."``), empty on success
    trials : minimal samples drawn
    seconds : wall time
    """

    success: bool
    cam_from_world: Rigid3 | None
    inlier_mask: np.ndarray
    num_inliers: int
    rms_px: float
    errors_px: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    reason: str = ""
    trials: int = 0
    seconds: float = 0.0


def estimate_absolute_pose(pixels: np.ndarray, points: np.ndarray, camera: Camera,
                           options: AbsolutePoseOptions | None = None,
                           rng: np.random.Generator | None = None) -> AbsolutePoseResult:
    """Robust absolute pose of a calibrated camera from 2D-3D correspondences.

    P3P in MSAC with local optimisation (:func:`sfm.estimators.ransac.ransac`), then least
    squares on the inliers, selected again (``refine_rounds``), and the degeneracy check.

    Parameters
    ----------
    pixels : (N, 2) pixels in the image of ``camera``
    points : (N, 3) world points
    camera : the camera model (distortion included)
    options : :class:`AbsolutePoseOptions`
    rng : seeded generator (default: one from ``options.seed``)

    Returns
    -------
    :class:`AbsolutePoseResult`; bad data fail with a reason, only invalid arguments raise
    :class:`ValueError`.
    """
    t0 = time.perf_counter()
    options = AbsolutePoseOptions() if options is None else options
    if not isinstance(options, AbsolutePoseOptions):
        raise ValueError(f"options: expected AbsolutePoseOptions, got {type(options).__name__}")
    if not isinstance(camera, Camera):
        raise ValueError(f"camera: expected an sfm.geometry.camera.Camera, got {type(camera).__name__}")
    pixels = as_points("pixels", pixels, 2)
    points = as_points("points", points, 3)
    same_length(("pixels", "points"), pixels, points)
    rng = make_rng(options.seed if rng is None else rng)
    n = len(pixels)
    errors = np.full(n, np.inf)

    def fail(reason: str, pose: Rigid3 | None = None, mask=None, trials: int = 0) -> AbsolutePoseResult:
        mask = np.zeros(n, bool) if mask is None else mask
        rms = float(np.sqrt(np.mean(errors[mask] ** 2))) if mask.any() else float("nan")
        return AbsolutePoseResult(False, pose, mask, int(mask.sum()), rms, errors, reason, trials,
                                  time.perf_counter() - t0)

    usable = np.isfinite(camera.rays(pixels)).all(axis=1) if n else np.zeros(0, bool)
    idx = np.flatnonzero(usable)
    need = int(options.min_inliers)
    if len(idx) < need:
        return fail(f"too few correspondences: {len(idx)} usable, need {need}")
    est = AbsolutePoseEstimator(pixels[idx], points[idx], camera)
    ropt = RansacOptions(max_error=options.max_error_px, confidence=options.confidence, min_trials=options.min_trials,
                         max_trials=options.max_trials, trials_multiplier=options.trials_multiplier,
                         min_inliers=options.min_inliers)
    res = ransac(est, ropt, rng)
    if res.model is None:
        return fail(f"no consensus: {res.message}", trials=res.trials)
    thr2 = options.max_error_px**2
    model, inl = res.model, res.inlier_mask
    for _ in range(options.refine_rounds):
        if inl.sum() < 4:
            break
        refined = est.refine(model, inl, max_iterations=30, max_points=len(idx))
        if refined is None:
            break
        r2 = est.residuals_sq(refined[None])[0]
        new = r2 < thr2
        if new.sum() < inl.sum() * 0.5:  # a refinement that loses the consensus is not taken
            break
        model = refined
        if np.array_equal(new, inl):
            break
        inl = new
    r2 = est.residuals_sq(model[None])[0]
    inl = r2 < thr2
    errors[idx] = np.sqrt(r2)
    mask = np.zeros(n, bool)
    mask[idx[inl]] = True
    pose = pose_from_model(model)
    if pose is None:
        return fail("degenerate: the best model is not a rotation and a translation", None, mask, res.trials)
    k = int(mask.sum())
    if k < need:
        return fail(f"no consensus: the best pose has {k} inliers within {options.max_error_px} px, need {need}",
                    pose, mask, res.trials)
    X = points[mask]
    sv = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    if not sv[1] > options.min_spread * sv[0]:
        return fail(f"degenerate: the {k} inlier points are nearly collinear (singular values "
                    f"{sv[0]:.3g}, {sv[1]:.3g})", pose, mask, res.trials)
    rms = float(np.sqrt(np.mean(errors[mask] ** 2)))
    return AbsolutePoseResult(True, pose, mask, k, rms, errors, "", res.trials, time.perf_counter() - t0)


__all__ = ["AbsolutePoseEstimator", "AbsolutePoseOptions", "AbsolutePoseResult", "estimate_absolute_pose", "p3p",
           "refine_absolute_pose", "reprojection_residuals_and_jacobian", "retract_pose"]
