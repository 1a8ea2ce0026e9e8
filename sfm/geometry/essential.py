"""Essential matrices: from poses, decomposition with the cheirality test, Sampson errors.

With normalized coordinates ``x1, x2`` (see :mod:`sfm.conventions`) and the relative pose
``cam2_from_cam1 = (R, t)``, the epipolar constraint is ``x2^T E x1 = 0`` with
``E = [t]_x R`` (Hartley & Zisserman, eq. 9.12).
"""

from __future__ import annotations

import numpy as np

from sfm.geometry.rigid import Rigid3, skew


def essential_from_pose(cam2_from_cam1: Rigid3) -> np.ndarray:
    """``E = [t]_x R`` of a relative pose; (3, 3), not normalized."""
    return skew(cam2_from_cam1.translation) @ cam2_from_cam1.rotation


def homogeneous(x: np.ndarray) -> np.ndarray:
    """``(..., 2)`` -> ``(..., 3)`` with a trailing 1."""
    x = np.asarray(x, dtype=np.float64)
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1)


def pose_candidates(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The four poses ``(R, t)`` of essential matrices (H&Z result 9.19).

    Parameters
    ----------
    E : (M, 3, 3) or (3, 3)

    Returns
    -------
    R : (M, 4, 3, 3) rotations
    t : (M, 4, 3) unit translations (``t`` and ``-t`` for each of the two rotations)
    """
    E = np.asarray(E, dtype=np.float64)
    single = E.ndim == 2
    E = E.reshape(-1, 3, 3)
    U, _, Vt = np.linalg.svd(E)
    U = U * np.sign(np.linalg.det(U))[:, None, None]
    Vt = Vt * np.sign(np.linalg.det(Vt))[:, None, None]
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    Ra = U @ W @ Vt
    Rb = U @ W.T @ Vt
    u3 = U[:, :, 2]
    R = np.stack([Ra, Ra, Rb, Rb], axis=1)
    t = np.stack([u3, -u3, u3, -u3], axis=1)
    return (R[0], t[0]) if single else (R, t)


def two_view_depths(R: np.ndarray, t: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depths of the midpoint triangulation of rays ``x1, x2`` under poses ``(R, t)``.

    Parameters
    ----------
    R : (..., 3, 3), t : (..., 3) poses cam2_from_cam1
    x1, x2 : (N, 2) normalized coordinates

    Returns
    -------
    d1, d2 : (..., N) depths along the (unnormalized) rays ``(x, y, 1)`` in camera 1 and 2;
        ``d2 * h2 ~ d1 * R h1 + t``. Parallel rays give depths of 0.
    """
    h1 = homogeneous(x1)
    h2 = homogeneous(x2)
    a = np.einsum("...ij,nj->...ni", R, h1)  # R h1: (..., N, 3)
    b = np.broadcast_to(h2, a.shape)
    # least squares for d1 a - d2 b = -t
    aa = np.sum(a * a, -1)
    bb = np.sum(b * b, -1)
    ab = np.sum(a * b, -1)
    at = np.einsum("...ni,...i->...n", a, t)
    bt = np.einsum("...ni,...i->...n", b, t)
    det = aa * bb - ab * ab
    ok = det > 1e-14 * aa * bb
    safe = np.where(ok, det, 1.0)
    d1 = np.where(ok, (-bb * at + ab * bt) / safe, 0.0)
    d2 = np.where(ok, (aa * bt - ab * at) / safe, 0.0)
    return d1, d2


def pose_from_essential(E: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> tuple[Rigid3, np.ndarray]:
    """The pose of ``E : (3, 3)`` that puts most points in front of both cameras.

    Parameters
    ----------
    x1, x2 : (N, 2) normalized coordinates of (inlier) correspondences

    Returns
    -------
    cam2_from_cam1 : Rigid3 with unit translation
    in_front : (N,) bool, points with positive depth in both cameras for that pose
    """
    R, t = pose_candidates(E)
    d1, d2 = two_view_depths(R, t, x1, x2)
    front = (d1 > 0) & (d2 > 0)
    best = int(np.argmax(front.sum(axis=1)))
    return Rigid3(R[best], t[best]), front[best]


def sampson_error(E: np.ndarray, x1: np.ndarray, x2: np.ndarray, focal1: np.ndarray | float = 1.0,
                  focal2: np.ndarray | float = 1.0) -> np.ndarray:
    """Signed Sampson error of correspondences, in pixels when focal lengths are given.

    For ``F = K2^-T E K1^-1`` the pixel Sampson error of pixel correspondences equals
    ``x2n^T E x1n / sqrt((E x1n)_0^2 / fx2^2 + (E x1n)_1^2 / fy2^2 + (E^T x2n)_0^2 / fx1^2 + (E^T x2n)_1^2 / fy1^2)``
    for the normalized ones, so no pixel coordinates are needed.

    Parameters
    ----------
    E : (M, 3, 3) or (3, 3) essential matrices
    x1, x2 : (N, 2) normalized coordinates
    focal1, focal2 : scalar or (2,) focal lengths (fx, fy) of each camera in pixels

    Returns
    -------
    (M, N) or (N,) signed errors (square them for the distance to the epipolar variety)
    """
    E = np.asarray(E, dtype=np.float64)
    h1 = homogeneous(x1)
    h2 = homogeneous(x2)
    f1 = np.broadcast_to(np.asarray(focal1, dtype=np.float64), (2,))
    f2 = np.broadcast_to(np.asarray(focal2, dtype=np.float64), (2,))
    Ex1 = h1 @ np.swapaxes(E, -1, -2)  # (..., N, 3)
    Etx2 = h2 @ E  # (..., N, 3)
    num = np.sum(h2 * Ex1, axis=-1)
    den = (Ex1[..., 0] / f2[0]) ** 2 + (Ex1[..., 1] / f2[1]) ** 2 + (Etx2[..., 0] / f1[0]) ** 2 + (Etx2[..., 1] / f1[1]) ** 2
    return num / np.sqrt(np.maximum(den, 1e-300))


def symmetric_epipolar_distance(E: np.ndarray, x1: np.ndarray, x2: np.ndarray, focal1=1.0, focal2=1.0) -> np.ndarray:
    """Mean of the point-to-epipolar-line distances in image 2 and image 1, in pixels.

    Parameters as in :func:`sampson_error`; returns ``(N,)`` (``(M, N)`` for a stack of E).
    """
    E = np.asarray(E, dtype=np.float64)
    h1 = homogeneous(x1)
    h2 = homogeneous(x2)
    f1 = np.broadcast_to(np.asarray(focal1, dtype=np.float64), (2,))
    f2 = np.broadcast_to(np.asarray(focal2, dtype=np.float64), (2,))
    Ex1 = h1 @ np.swapaxes(E, -1, -2)
    Etx2 = h2 @ E
    num = np.abs(np.sum(h2 * Ex1, axis=-1))
    d2 = num / np.sqrt(np.maximum((Ex1[..., 0] / f2[0]) ** 2 + (Ex1[..., 1] / f2[1]) ** 2, 1e-300))
    d1 = num / np.sqrt(np.maximum((Etx2[..., 0] / f1[0]) ** 2 + (Etx2[..., 1] / f1[1]) ** 2, 1e-300))
    return 0.5 * (d1 + d2)
