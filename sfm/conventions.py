"""The conventions of the whole engine, stated once.

Poses
    A pose is named ``b_from_a`` and maps a point from frame ``a`` to frame ``b``::

        x_b = R @ x_a + t

    Camera poses are ``cam_from_world`` (as in COLMAP). A relative pose between two
    cameras is ``cam2_from_cam1``. See :class:`sfm.geometry.rigid.Rigid3`.

Pixels
    A pixel coordinate is ``(x, y)`` = (column, row) with the *centre* of the top-left
    pixel at ``(0, 0)``; so the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.
    COLMAP puts that centre at ``(0.5, 0.5)``. We shift by :data:`COLMAP_PIXEL_OFFSET`
    only where COLMAP data enters or leaves the engine (``cameras.txt``, model files,
    pycolmap objects), with :func:`to_colmap_pixels` and :func:`from_colmap_pixels`.

Normalized image coordinates
    ``(x, y)`` on the plane ``z = 1`` of the camera frame, after undistortion; the
    camera looks along ``+z``, ``x`` to the right, ``y`` down.

Arrays
    float64; shapes are given in docstrings, e.g. ``x1 : (N, 2) pixels``.

Randomness
    Every random choice comes from a seeded :class:`numpy.random.Generator` passed
    in by the caller (see :func:`make_rng`): the same input gives the same output.
"""

from __future__ import annotations

import numpy as np

#: Add this to our pixel coordinates to get COLMAP's; subtract it on the way in.
COLMAP_PIXEL_OFFSET = 0.5


def to_colmap_pixels(xy: np.ndarray) -> np.ndarray:
    """Our pixels ``(..., 2)`` (top-left centre at 0) to COLMAP's (at 0.5)."""
    return np.asarray(xy, dtype=np.float64) + COLMAP_PIXEL_OFFSET


def from_colmap_pixels(xy: np.ndarray) -> np.ndarray:
    """COLMAP pixels ``(..., 2)`` (top-left centre at 0.5) to ours (at 0)."""
    return np.asarray(xy, dtype=np.float64) - COLMAP_PIXEL_OFFSET


def make_rng(seed: int | np.random.Generator | None) -> np.random.Generator:
    """A :class:`numpy.random.Generator` from a seed (``None`` means seed 0, never entropy)."""
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(0 if seed is None else seed)
