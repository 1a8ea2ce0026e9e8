"""Rotations and rigid poses.

A :class:`Rigid3` named ``b_from_a`` maps ``x_b = R @ x_a + t`` (see :mod:`sfm.conventions`).
Composition reads right to left like the names: ``c_from_a = c_from_b * b_from_a``.
Quaternions are ``(w, x, y, z)`` as in COLMAP's ``images.txt``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfm.validation import as_matrix


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices: ``v : (..., 3)`` -> ``(..., 3, 3)`` with ``skew(v) @ u = v x u``."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: axis-angle ``w : (..., 3)`` (radians) -> rotations ``(..., 3, 3)``."""
    w = np.asarray(w, dtype=np.float64)
    theta2 = np.sum(w * w, axis=-1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta2 < 1e-12
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = skew(w)
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`so3_exp`: rotations ``(..., 3, 3)`` -> axis-angle ``(..., 3)`` with angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    return quaternion_to_axis_angle(rotation_to_quaternion(R))


def quaternion_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` (w, x, y, z) -> axis-angle ``(..., 3)``, angle in [0, pi]."""
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0, -q, q)
    vn = np.linalg.norm(q[..., 1:], axis=-1)
    angle = 2.0 * np.arctan2(vn, q[..., 0])
    small = vn < 1e-12
    scale = np.where(small, 2.0 / np.maximum(q[..., 0], 1e-300), angle / np.where(small, 1.0, vn))
    return q[..., 1:] * scale[..., None]


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` (w, x, y, z) with w >= 0.

    Uses the largest of the four diagonal-based candidates for numerical stability.
    """
    R = np.asarray(R, dtype=np.float64)
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = np.stack(
        [
            np.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - tr, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - tr, m[..., 1, 2] + m[..., 2, 1]], -1),
            np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - tr], -1),
        ],
        -2,
    )
    diag = np.stack([1 + tr, 1 + 2 * m[..., 0, 0] - tr, 1 + 2 * m[..., 1, 1] - tr, 1 + 2 * m[..., 2, 2] - tr], -1)
    k = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` (w, x, y, z), normalized here -> rotations ``(..., 3, 3)``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle of ``R_a @ R_b.T`` in degrees; ``(..., 3, 3)`` each -> ``(...)``."""
    d = np.asarray(R_a) @ np.swapaxes(np.asarray(R_b), -1, -2)
    return np.degrees(np.linalg.norm(so3_log(d), axis=-1))


def angle_between_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle between vectors ``(..., 3)`` in degrees (0 to 180), stable near 0 and 180."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, axis=-1)))


@dataclass(frozen=True)
class Rigid3:
    """A rigid transform ``b_from_a``: ``x_b = rotation @ x_a + translation``.

    Attributes
    ----------
    rotation : (3, 3) rotation matrix
    translation : (3,) translation in the units of frame ``b``
    """

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        R = as_matrix("rotation", self.rotation, (3, 3))
        t = as_matrix("translation", np.reshape(self.translation, -1), (3,))
        if abs(np.linalg.det(R) - 1.0) > 1e-6 or np.abs(R @ R.T - np.eye(3)).max() > 1e-6:
            raise ValueError("rotation: not a rotation matrix (R R^T != I or det R != 1)")
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "translation", t)

    @staticmethod
    def identity() -> "Rigid3":
        return Rigid3(np.eye(3), np.zeros(3))

    @staticmethod
    def from_axis_angle(w: np.ndarray, t: np.ndarray) -> "Rigid3":
        """From axis-angle ``w : (3,)`` radians and translation ``t : (3,)``."""
        return Rigid3(so3_exp(np.asarray(w, dtype=np.float64)), t)

    @staticmethod
    def from_quaternion(q: np.ndarray, t: np.ndarray) -> "Rigid3":
        """From quaternion ``q : (4,)`` (w, x, y, z) and translation ``t : (3,)``."""
        return Rigid3(quaternion_to_rotation(q), t)

    @staticmethod
    def from_center(R: np.ndarray, center: np.ndarray) -> "Rigid3":
        """``cam_from_world`` from its rotation and the camera centre in world coordinates."""
        R = np.asarray(R, dtype=np.float64)
        return Rigid3(R, -R @ np.asarray(center, dtype=np.float64))

    @property
    def quaternion(self) -> np.ndarray:
        """(4,) quaternion (w, x, y, z), w >= 0."""
        return rotation_to_quaternion(self.rotation)

    @property
    def center(self) -> np.ndarray:
        """(3,) origin of frame ``b`` expressed in frame ``a`` (the camera centre of a ``cam_from_world``)."""
        return -self.rotation.T @ self.translation

    @property
    def matrix(self) -> np.ndarray:
        """(3, 4) matrix ``[R | t]``."""
        return np.hstack([self.rotation, self.translation[:, None]])

    def inverse(self) -> "Rigid3":
        """``a_from_b``."""
        return Rigid3(self.rotation.T, -self.rotation.T @ self.translation)

    def __mul__(self, other: "Rigid3") -> "Rigid3":
        """``c_from_a = c_from_b * b_from_a``."""
        if not isinstance(other, Rigid3):
            return NotImplemented
        return Rigid3(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)

    def apply(self, x_a: np.ndarray) -> np.ndarray:
        """Map points ``x_a : (N, 3)`` (or ``(3,)``) to frame ``b``."""
        x = np.asarray(x_a, dtype=np.float64)
        return x @ self.rotation.T + self.translation

    def to_pycolmap(self):
        """As a ``pycolmap.Rigid3d`` (same convention, no shift needed)."""
        import pycolmap

        q = self.quaternion  # w x y z
        return pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), self.translation)

    @staticmethod
    def from_pycolmap(rigid) -> "Rigid3":
        """From a ``pycolmap.Rigid3d``."""
        return Rigid3(np.asarray(rigid.rotation.matrix(), dtype=np.float64), np.asarray(rigid.translation, dtype=np.float64))
