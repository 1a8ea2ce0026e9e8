"""The datum (gauge) of a bundle adjustment: which 7 degrees of freedom are held fixed.

Reprojections do not change under a similarity transform of the whole scene, so 7 parameters
(3 translations, 3 rotations, the scale) must be fixed. Two explicit choices:

``"two_cams"`` (first pose and the scale)
    COLMAP's ``BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD``, which ``pycolmap.bundle_adjustment``
    uses, reproduced exactly so that both solve the same problem: image ``a`` is the first
    image whose pose is held fixed by the caller, else image 0, and its whole pose is fixed;
    image ``b`` is the first other image with a free pose whose centre, seen from ``a``
    (``t_a - R_a R_b^T t_b``), is not at ``a``'s centre, and the translation coordinate
    ``t_b[d]`` of its ``cam_from_world`` is fixed, ``d`` the axis of the largest absolute
    coordinate of that centre. Nothing is added when two or more poses are held fixed by
    the caller, or no pose is refined.
``"seven_points"`` (seven datum parameters on points)
    Three well-spread points ``A``, ``B``, ``C`` among the most observed: all of ``A``
    (3 translations), all of ``B`` (2 rotations and the scale) and the coordinate of ``C``
    along the axis closest to the normal of the plane ``ABC`` (the rotation about ``AB``).
``"none"``
    Nothing added: the caller fixes enough poses or points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GAUGES = ("two_cams", "seven_points", "none")
#: Smallest coordinate of the second camera's centre in the first's frame (COLMAP's 1e-9).
_MIN_BASELINE = 1e-9
_AXES = "xyz"


@dataclass(frozen=True)
class Gauge:
    """The datum that was fixed, as stated in a result.

    Attributes
    ----------
    kind : one of :data:`GAUGES`
    description : the fixed parameters in words
    fixed_pose_params : (image, k) pairs fixed for the gauge, ``k`` in 0..5 indexing the
        pose increment ``(dw_x, dw_y, dw_z, dt_x, dt_y, dt_z)`` (parameters the caller held
        fixed are not listed)
    fixed_point_coords : (point, axis) pairs fixed for the gauge, axis 0..2
    """

    kind: str
    description: str
    fixed_pose_params: tuple[tuple[int, int], ...] = ()
    fixed_point_coords: tuple[tuple[int, int], ...] = ()


def two_cams_gauge(R: np.ndarray, t: np.ndarray, pose_fixed: np.ndarray) -> Gauge:
    """COLMAP's TWO_CAMS_FROM_WORLD gauge.

    Parameters
    ----------
    R : (V, 3, 3) rotations ``cam_from_world``
    t : (V, 3) translations
    pose_fixed : (V,) bool, poses the caller holds fixed

    Returns
    -------
    The gauge; ValueError if no second image has a centre distinct from the first's.
    """
    fixed = np.flatnonzero(pose_fixed)
    if len(fixed) >= 2 or len(fixed) == len(pose_fixed):
        return Gauge("two_cams", f"none added: the caller holds {len(fixed)} pose(s) fixed")
    a = int(fixed[0]) if len(fixed) else 0
    for b in range(len(R)):
        if b == a or pose_fixed[b]:
            continue
        centre_in_a = t[a] - R[a] @ R[b].T @ t[b]
        d = int(np.argmax(np.abs(centre_in_a)))
        if abs(centre_in_a[d]) > _MIN_BASELINE:
            params = [] if pose_fixed[a] else [(a, k) for k in range(6)]
            params.append((b, 3 + d))
            head = f"pose of image {a} held fixed by the caller" if pose_fixed[a] else f"pose of image {a} fixed"
            return Gauge("two_cams", f"{head}; translation t_{_AXES[d]} of image {b} fixed", tuple(params))
    raise ValueError("gauge: two_cams needs a second image whose centre differs from the first's; use gauge='seven_points' or fix poses")


def seven_points_gauge(points: np.ndarray, n_obs: np.ndarray, eligible: np.ndarray) -> Gauge:
    """Seven datum parameters on three well-spread, well-observed points.

    Parameters
    ----------
    points : (P, 3) points
    n_obs : (P,) observations per point
    eligible : (P,) bool, points that may carry the datum (free, observed)

    Returns
    -------
    The gauge; ValueError if there are no three non-collinear eligible points.
    """
    idx = np.flatnonzero(eligible)
    if len(idx) < 3:
        raise ValueError(f"gauge: seven_points needs 3 free observed points, got {len(idx)}")
    best = idx[n_obs[idx] >= np.median(n_obs[idx])]
    X = points[best]
    a = best[int(np.argmax(np.linalg.norm(X - X.mean(axis=0), axis=1)))]
    b = best[int(np.argmax(np.linalg.norm(X - points[a], axis=1)))]
    axis = points[b] - points[a]
    if not np.linalg.norm(axis) > 0:
        raise ValueError("gauge: seven_points found no two distinct points")
    normals = np.cross(axis, X - points[a])
    c_local = int(np.argmax(np.linalg.norm(normals, axis=1)))
    c = best[c_local]
    normal = normals[c_local]
    if not np.linalg.norm(normal) > 1e-12 * np.linalg.norm(axis) ** 2:
        raise ValueError("gauge: seven_points found no three non-collinear points")
    d = int(np.argmax(np.abs(normal)))
    coords = tuple([(int(a), k) for k in range(3)] + [(int(b), k) for k in range(3)] + [(int(c), d)])
    return Gauge("seven_points", f"points {a} and {b} fixed, coordinate {_AXES[d]} of point {c} fixed", (), coords)
