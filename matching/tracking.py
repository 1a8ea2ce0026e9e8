"""Tracking matches from a coarse pyramid level down to the original images by repeated LSM.

A match found on level ``l`` (points ``x1`` in image 1, ``x2`` in image 2, affine linear part
``A``) is refined by least-squares matching on level ``l`` and then on every finer level down to 0:
positions are carried to the next finer level by the pyramid convention, ``A`` is kept (its linear
part does not change with the scale of both images), and LSM runs again with the template centred
at the carried ``x1``. A track whose LSM fails (not converged, ``ccc < ccc_min`` or
``sigma > max_sigma``, in pixels of that level) is dropped and the level is recorded.

Pyramid conventions (``TrackOptions.convention``), pixel centres at integers on every level:

* ``"area"`` (default, the project's convention): level ``l`` pixel ``i`` covers pixels
  ``2i, 2i + 1`` of level ``l - 1``, so ``x_{l-1} = (x_l + 0.5) * 2 - 0.5``; right for 2x2 block
  averaging.
* ``"pyrdown"``: ``cv2.pyrDown`` blurs and keeps the even pixels, so level ``l`` pixel ``i`` sits
  on pixel ``2i`` of level ``l - 1``: ``x_{l-1} = 2 x_l``.

Either keeps x1 and x2 consistent (both are carried alike, LSM re-converges), but only the matching
convention puts the template where the detector found the point.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Literal, Sequence

import numpy as np

from matching.lsm import LsmOptions, LsmResult, least_squares_match
from sfm.validation import as_points, same_length

CONVENTIONS = ("area", "pyrdown")


@dataclass(frozen=True)
class TrackOptions:
    """Options of :func:`track_to_level0`.

    Attributes
    ----------
    lsm : :class:`matching.lsm.LsmOptions` used on every level (thresholds in pixels of that level)
    convention : ``"area"`` or ``"pyrdown"``, how positions go to the next finer level (module docstring)
    """

    lsm: LsmOptions = field(default_factory=LsmOptions)
    convention: Literal["area", "pyrdown"] = "area"

    def __post_init__(self) -> None:
        if not isinstance(self.lsm, LsmOptions):
            raise ValueError(f"lsm: expected LsmOptions, got {type(self.lsm).__name__}")
        if self.convention not in CONVENTIONS:
            raise ValueError(f"convention: must be one of {CONVENTIONS}, got {self.convention!r}")


@dataclass(frozen=True)
class TrackResult:
    """Tracks at level 0 (N tracks; NaN where a track was dropped).

    Attributes
    ----------
    x1 : (N, 2) pixels, level-0 template centres in image 1 (the carried input points, for all tracks)
    x2 : (N, 2) pixels, level-0 positions in image 2
    A : (N, 2, 2) linear part of the affine image 1 -> image 2
    cov : (N, 2, 2) pixels^2, covariance of ``x2`` at level 0
    sigma : (N,) pixels, ``sqrt(largest eigenvalue of cov)``
    ccc : (N,) correlation coefficient at level 0
    success : (N,) the track passed LSM on every level
    level_failed : (N,) level on which LSM failed, -1 for successful tracks
    """

    x1: np.ndarray
    x2: np.ndarray
    A: np.ndarray
    cov: np.ndarray
    sigma: np.ndarray
    ccc: np.ndarray
    success: np.ndarray
    level_failed: np.ndarray


def to_finer_level(xy: np.ndarray, levels: int = 1, convention: str = "area") -> np.ndarray:
    """Positions ``xy : (N, 2)`` on level ``l`` carried to level ``l - levels`` (pixels)."""
    if convention not in CONVENTIONS:
        raise ValueError(f"convention: must be one of {CONVENTIONS}, got {convention!r}")
    if not isinstance(levels, (int, np.integer)) or levels < 0:
        raise ValueError(f"levels: must be an integer >= 0, got {levels!r}")
    f = 2.0**levels
    out = np.asarray(xy, dtype=np.float64) * f
    return out + 0.5 * (f - 1.0) if convention == "area" else out


def _as_pyramid(name: str, pyramid, level: int) -> list[np.ndarray]:
    if not isinstance(pyramid, Sequence) or len(pyramid) <= level:
        raise ValueError(f"{name}: expected a list of at least {level + 1} images (levels 0..{level})")
    out = []
    for k, img in enumerate(pyramid[: level + 1]):
        arr = np.asarray(img, dtype=np.float64)
        if arr.ndim != 2:
            raise ValueError(f"{name}[{k}]: expected a grey image of shape (H, W), got {arr.shape}")
        out.append(arr)
    return out


def track_to_level0(pyramid1: Sequence[np.ndarray], pyramid2: Sequence[np.ndarray], x1_l: np.ndarray,
                    x2_l: np.ndarray, A_l: np.ndarray | None, level: int,
                    options: TrackOptions | None = None) -> TrackResult:
    """Refine matches of pyramid level ``level`` by LSM on that level and every finer one.

    Parameters
    ----------
    pyramid1, pyramid2 : lists of (H_l, W_l) float grey images, level 0 = original
    x1_l, x2_l : (N, 2) pixels on ``level``, matched points of image 1 and 2
    A_l : (N, 2, 2) linear parts of the affine image 1 -> image 2 (``None``: identity)
    level : the pyramid level of the input points (>= 0)
    options : :class:`TrackOptions`

    Returns
    -------
    :class:`TrackResult` at level 0
    """
    opt = options or TrackOptions()
    if not isinstance(opt, TrackOptions):
        raise ValueError(f"options: expected TrackOptions, got {type(opt).__name__}")
    if not isinstance(level, (int, np.integer)) or level < 0:
        raise ValueError(f"level: must be an integer >= 0, got {level!r}")
    pyr1, pyr2 = _as_pyramid("pyramid1", pyramid1, level), _as_pyramid("pyramid2", pyramid2, level)
    x1, x2 = as_points("x1_l", x1_l), as_points("x2_l", x2_l).copy()
    same_length(("x1_l", "x2_l"), x1, x2)
    n = len(x1)
    A = np.broadcast_to(np.eye(2), (n, 2, 2)).copy() if A_l is None else np.array(A_l, dtype=np.float64)
    if A.shape != (n, 2, 2):
        raise ValueError(f"A_l: expected shape ({n}, 2, 2), got {A.shape}")

    level_failed = np.full(n, -1, dtype=np.intp)
    active = np.arange(n)
    for lev in range(level, -1, -1):
        if lev < level:
            x1 = to_finer_level(x1, 1, opt.convention)
            x2[active] = to_finer_level(x2[active], 1, opt.convention)
        if active.size == 0:
            continue
        last = least_squares_match(pyr1[lev], pyr2[lev], x1[active], x2[active], A[active], opt.lsm)
        x2[active], A[active] = last.x2, last.A
        ok = last.success
        level_failed[active[~ok]] = lev
        active, last = active[ok], _keep(last, ok)

    x2_out = np.full((n, 2), np.nan)
    cov, sigma, ccc = np.full((n, 2, 2), np.nan), np.full(n, np.nan), np.full(n, np.nan)
    if active.size:
        x2_out[active], cov[active], sigma[active], ccc[active] = x2[active], last.cov, last.sigma, last.ccc
    A_out = np.where((level_failed < 0)[:, None, None], A, np.nan)
    return TrackResult(x1=x1, x2=x2_out, A=A_out, cov=cov, sigma=sigma, ccc=ccc, success=level_failed < 0,
                       level_failed=level_failed)


def _keep(result: LsmResult, mask: np.ndarray) -> LsmResult:
    """The LSM result restricted to the rows ``mask``."""
    return LsmResult(**{f.name: getattr(result, f.name)[mask] for f in fields(result)})
