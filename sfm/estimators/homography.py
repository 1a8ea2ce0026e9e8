"""Homographies: normalized DLT (batched over samples), Sampson errors, a RANSAC estimator.

``x2 ~ H x1`` for pixel (or any planar) coordinates. The DLT works on coordinates
normalized by a similarity (Hartley & Zisserman, algorithm 4.2) so that the centroid
is at the origin and the mean distance is sqrt(2).
"""

from __future__ import annotations

import numpy as np

from sfm.geometry.essential import homogeneous


def normalizing_transform(x: np.ndarray) -> np.ndarray:
    """(3, 3) similarity taking points ``x : (N, 2)`` to centroid 0 and mean distance sqrt(2)."""
    c = x.mean(axis=0)
    d = np.sqrt(((x - c) ** 2).sum(axis=1)).mean()
    s = np.sqrt(2.0) / d if d > 0 else 1.0
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def _dlt_rows(p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """(..., 2n, 9) DLT rows of normalized correspondences ``p1, p2 : (..., n, 2)``."""
    x, y = p1[..., 0], p1[..., 1]
    u, v = p2[..., 0], p2[..., 1]
    o, z = np.ones_like(x), np.zeros_like(x)
    r1 = np.stack([z, z, z, -x, -y, -o, v * x, v * y, v], axis=-1)
    r2 = np.stack([x, y, o, z, z, z, -u * x, -u * y, -u], axis=-1)
    return np.concatenate([r1, r2], axis=-2)


def homography_dlt(x1: np.ndarray, x2: np.ndarray, T1: np.ndarray | None = None, T2: np.ndarray | None = None,
                   weights: np.ndarray | None = None) -> np.ndarray:
    """Homographies from (stacks of) correspondences by the normalized DLT.

    Parameters
    ----------
    x1, x2 : (B, n, 2) or (n, 2) points, n >= 4
    T1, T2 : (3, 3) normalizing similarities (computed from the points when omitted)
    weights : (n,) optional non-negative weights of the correspondences (single problem only)

    Returns
    -------
    (B, 3, 3) or (3, 3) homographies with ``H[2, 2] = 1`` where possible (else unit norm)
    """
    x1 = np.asarray(x1, dtype=np.float64)
    x2 = np.asarray(x2, dtype=np.float64)
    single = x1.ndim == 2
    if single:
        x1, x2 = x1[None], x2[None]
    if T1 is None:
        T1 = normalizing_transform(x1.reshape(-1, 2))
    if T2 is None:
        T2 = normalizing_transform(x2.reshape(-1, 2))
    p1 = x1 @ T1[:2, :2].T + T1[:2, 2]
    p2 = x2 @ T2[:2, :2].T + T2[:2, 2]
    A = _dlt_rows(p1, p2)
    if weights is not None:
        w = np.sqrt(np.concatenate([weights, weights]))
        A = A * w[None, :, None]
    if A.shape[-2] > 9:
        A = np.swapaxes(A, -1, -2) @ A  # same null vector, smaller SVD
    Hn = np.linalg.svd(A)[2][:, -1, :].reshape(-1, 3, 3)
    H = np.linalg.inv(T2) @ Hn @ T1
    h33 = H[:, 2:3, 2:3]
    norm = np.linalg.norm(H, axis=(1, 2), keepdims=True)
    H = np.where(np.abs(h33) > 1e-12 * norm, H / np.where(h33 == 0, 1.0, h33), H / norm)
    return H[0] if single else H


def homography_sampson_sq(H: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Squared Sampson errors of ``x2 ~ H x1`` in the joint 4-D space of both points.

    The first-order geometric error of the two algebraic equations
    ``e = (x2 * (h3 . x1) - h1 . x1, y2 * (h3 . x1) - h2 . x1)``: ``e^T (J J^T)^-1 e`` with
    ``J`` the (2, 4) derivative of ``e`` w.r.t. ``(x1, y1, x2, y2)``.

    Parameters
    ----------
    H : (M, 3, 3) or (3, 3)
    x1, x2 : (N, 2)

    Returns
    -------
    (M, N) or (N,) squared errors in the units of the coordinates
    """
    H = np.asarray(H, dtype=np.float64)
    single = H.ndim == 2
    H = H.reshape(-1, 3, 3)
    M = len(H)
    h1 = homogeneous(x1)
    Hx = (H.reshape(3 * M, 3) @ h1.T).reshape(M, 3, -1)  # (M, 3, N)
    a, b, c = Hx[:, 0], Hx[:, 1], Hx[:, 2]
    u, v = x2[:, 0], x2[:, 1]
    e1 = u * c - a
    e2 = v * c - b
    # derivatives w.r.t. x1, y1 (through H x1) and x2, y2
    j1x = u * H[:, 2, 0, None] - H[:, 0, 0, None]
    j1y = u * H[:, 2, 1, None] - H[:, 0, 1, None]
    j2x = v * H[:, 2, 0, None] - H[:, 1, 0, None]
    j2y = v * H[:, 2, 1, None] - H[:, 1, 1, None]
    # J J^T = [[j1x^2 + j1y^2 + c^2, j1x j2x + j1y j2y], [., j2x^2 + j2y^2 + c^2]]
    s11 = j1x * j1x + j1y * j1y + c * c
    s22 = j2x * j2x + j2y * j2y + c * c
    s12 = j1x * j2x + j1y * j2y
    det = np.maximum(s11 * s22 - s12 * s12, 1e-300)
    err = (e1 * e1 * s22 - 2.0 * e1 * e2 * s12 + e2 * e2 * s11) / det
    return err[0] if single else err


class HomographyEstimator:
    """Homographies for :func:`sfm.estimators.ransac.ransac` (4-point DLT, Sampson residuals,
    refinement by a DLT on all inliers).

    Parameters
    ----------
    x1, x2 : (N, 2) points, typically undistorted pixels
    """

    sample_size = 4

    def __init__(self, x1: np.ndarray, x2: np.ndarray) -> None:
        self.x1, self.x2 = x1, x2
        self.num_data = len(x1)
        self.T1 = normalizing_transform(x1)
        self.T2 = normalizing_transform(x2)

    def estimate(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        H = homography_dlt(self.x1[samples], self.x2[samples], self.T1, self.T2)
        ok = np.isfinite(H).all(axis=(1, 2)) & (np.abs(np.linalg.det(H)) > 1e-12)
        return H[ok], np.flatnonzero(ok)

    def residuals_sq(self, models: np.ndarray, subset: np.ndarray | None = None) -> np.ndarray:
        if subset is None:
            return homography_sampson_sq(np.asarray(models), self.x1, self.x2)
        return homography_sampson_sq(np.asarray(models), self.x1[subset], self.x2[subset])

    def refine(self, model: np.ndarray, inliers: np.ndarray) -> np.ndarray | None:
        H = homography_dlt(self.x1[inliers], self.x2[inliers], self.T1, self.T2)
        return H if np.isfinite(H).all() else None
