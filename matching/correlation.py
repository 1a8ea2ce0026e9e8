"""Correlation matching after Mayer (2008): rotation-normalized patches, correlation coefficient,
best match checked in both directions.

Patches are resampled in the frame of each point's orientation (the eigenvector of the structure
tensor from the Förstner operator), so patches of rotated images correspond pixel by pixel.
Patch ``(v, u)`` (row, column; ``u, v`` in ``[-r, r]``, ``r = (size - 1) / 2``) of a point at
``x`` with orientation ``theta`` samples the image at::

    x + scale * R(theta) @ (u, v),     R(theta) = [[cos, -sin], [sin, cos]]

An image rotated by ``phi`` (``x2 = R(phi) x1 + t``) has ``theta2 = theta1 + phi``, and the two
patches agree. A structure-tensor orientation is defined only modulo pi; with ``half_turn`` (the
default) a pair is also correlated with the second patch turned by 180 degrees (its flattened
vector reversed, exact, no resampling) and the better of both counts (``Matches.flipped``).

Frames: rotation normalization makes patches of rotated images agree, but the orientation of a
corner changes under foreshortening and is noisy where the structure tensor is nearly round; on
views with little rotation about the optical axis (a camera on a ring, a car, a hand-held sequence)
patches in the image axes then correlate better. :func:`match_all` and :func:`match_guided` take
optional axis-aligned descriptors (``axis1``, ``axis2``) as a further variant: the CCC of a pair
is the largest over the variants, and ``Matches.axis`` says where the axis-aligned one gave it.

The correlation coefficient (CCC) of two patches is the dot product of their zero-mean, unit-norm
flattened vectors ("descriptors"); all pairs of two images are ONE matrix product ``D1 @ D2.T``,
computed in row blocks that keep the memory below ``max_bytes``.

Selection (Mayer: "only the best match", checked in both directions): ``i`` and ``j`` match when
``j`` is the best partner of ``i`` among its candidates AND ``i`` the best partner of ``j`` among
its candidates, and the CCC reaches ``min_ccc`` (0.5: loose, LSM checks again with 0.8). So no point
is matched twice. An optional ratio test (Lowe) in both directions compares the descriptor
distances ``sqrt(2 (1 - CCC))`` of the best and second best candidate; it is off by default,
because Mayer found "best match only" better than "unambiguous only" on facades with repeated
structure (there are too few unambiguous matches).

Search along lines (:func:`match_positions`): when the epipolar geometry and a disparity prior are
known, the partner of a point of image 1 need not be a detected point of image 2 (under strong
foreshortening few corners repeat). Its axis-aligned patch is then correlated with patches of
image 2 sampled at candidate positions (e.g. every pixel of the epipolar line inside the disparity
window) through a predicted affine map (e.g. the least-squares-matching affinity of a neighbouring
match), which undoes most of the foreshortening; the best position is the candidate.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from sfm.validation import as_points, positive, same_length

#: default limit on the temporary correlation blocks, bytes
MAX_BYTES = 1 << 26


@dataclass(frozen=True)
class Matches:
    """Matches between two point sets (M matches).

    Attributes
    ----------
    i1 : (M,) indices into the points of image 1
    i2 : (M,) indices into the points of image 2
    ccc : (M,) correlation coefficients
    flipped : (M,) the match holds with patch 2 turned by 180 degrees (orientation + pi)
    axis : (M,) the CCC is that of the axis-aligned patches (``None``: all False)
    """

    i1: np.ndarray
    i2: np.ndarray
    ccc: np.ndarray
    flipped: np.ndarray
    axis: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.axis is None:
            object.__setattr__(self, "axis", np.zeros(len(self.i1), dtype=bool))


# --------------------------------------------------------------------------- patches


def _as_image(image) -> np.ndarray:
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or min(img.shape) < 2:
        raise ValueError(f"image: expected a grey image of shape (H, W), got {img.shape}")
    if not np.isfinite(img).all():
        raise ValueError("image: has NaN or infinite values")
    return img


def _as_size(size) -> int:
    if not isinstance(size, (int, np.integer)) or size < 3 or size % 2 == 0:
        raise ValueError(f"size: must be an odd integer >= 3 (pixels), got {size!r}")
    return int(size)


def _as_angles(name: str, a, n: int) -> np.ndarray:
    if a is None:
        return np.zeros(n)
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: has NaN or infinite values")
    return arr


def extract_patches(image: np.ndarray, xy: np.ndarray, orientation: np.ndarray | None = None, size: int = 15,
                    scale: float = 1.0, interpolation: str = "linear") -> tuple[np.ndarray, np.ndarray]:
    """Patches around points, resampled in the frame of each point's orientation.

    Parameters
    ----------
    image : (H, W) float grey image
    xy : (N, 2) pixels, patch centres
    orientation : (N,) radians, frame of each patch (``None``: 0, the image axes)
    size : odd patch side, samples
    scale : sample spacing, pixels
    interpolation : ``"linear"`` or ``"cubic"`` (``cv2.remap``; its 1/32-pixel quantization of the
        sample positions does not matter for correlation)

    Returns
    -------
    patches : (N, size, size) grey levels, ``patches[k, v + r, u + r]`` at ``xy + scale R(theta) (u, v)``
    valid : (N,) all samples lie inside the image (with the interpolation's margin)
    """
    img = _as_image(image)
    pts = as_points("xy", xy)
    theta = _as_angles("orientation", orientation, len(pts))
    s = _as_size(size)
    step = positive("scale", scale)
    flags = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC}
    if interpolation not in flags:
        raise ValueError(f"interpolation: must be 'linear' or 'cubic', got {interpolation!r}")
    r = (s - 1) // 2
    u = np.arange(-r, r + 1) * step
    uu, vv = np.meshgrid(u, u)  # [v, u]
    c, sn = np.cos(theta)[:, None], np.sin(theta)[:, None]
    map_x = (pts[:, :1] + c * uu.ravel() - sn * vv.ravel()).astype(np.float32)
    map_y = (pts[:, 1:] + sn * uu.ravel() + c * vv.ravel()).astype(np.float32)
    rows = 32000  # cv2.remap needs map sides below 32767
    out = np.empty((len(pts), s * s))
    for start in range(0, len(pts), rows):
        sl = slice(start, start + rows)
        out[sl] = cv2.remap(img, map_x[sl], map_y[sl], flags[interpolation], borderMode=cv2.BORDER_REPLICATE)
    margin = 0.0 if interpolation == "linear" else 1.0
    ext = r * step * (np.abs(np.cos(theta)) + np.abs(np.sin(theta)))  # half side of the bounding box
    h, w = img.shape
    valid = ((pts[:, 0] - ext >= margin) & (pts[:, 0] + ext <= w - 1 - margin)
             & (pts[:, 1] - ext >= margin) & (pts[:, 1] + ext <= h - 1 - margin))
    return out.reshape(-1, s, s), valid


def normalize_patches(patches: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Zero-mean, unit-norm flattened patches (descriptors): the CCC of two patches is their dot product.

    Parameters
    ----------
    patches : (N, s, s) grey levels
    valid : (N,) optional mask of usable patches

    Returns
    -------
    descriptors : (N, s*s), zero rows where not valid
    valid : (N,) the given mask and the patch is not constant
    """
    p = np.asarray(patches, dtype=np.float64)
    if p.ndim != 3 or p.shape[1] != p.shape[2]:
        raise ValueError(f"patches: expected shape (N, s, s), got {p.shape}")
    ok = np.ones(len(p), dtype=bool) if valid is None else np.asarray(valid, dtype=bool).copy()
    if ok.shape != (len(p),):
        raise ValueError(f"valid: expected shape ({len(p)},), got {ok.shape}")
    flat = p.reshape(len(p), -1)
    flat = flat - flat.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(flat, axis=1)
    ok &= np.isfinite(norm) & (norm > 1e-9 * np.sqrt(flat.shape[1]))
    desc = np.where(ok[:, None], flat / np.where(ok, norm, 1.0)[:, None], 0.0)
    return desc, ok


def initial_affine(orientation1: np.ndarray, orientation2: np.ndarray, flipped: np.ndarray | None = None,
                   scale1: float = 1.0, scale2: float = 1.0, axis: np.ndarray | None = None) -> np.ndarray:
    """Linear parts ``A`` image 1 -> image 2 implied by matched patch frames (the start for LSM).

    ``A = (scale2 / scale1) R(theta2 + pi * flipped - theta1)``, and ``(scale2 / scale1) I`` where
    the axis-aligned patches matched.

    Parameters
    ----------
    orientation1, orientation2 : (M,) radians, of the matched points
    flipped : (M,) from :class:`Matches` (``None``: all False)
    scale1, scale2 : sample spacings of the patches, pixels
    axis : (M,) from :class:`Matches` (``None``: all False)

    Returns
    -------
    (M, 2, 2)
    """
    t1 = np.asarray(orientation1, dtype=np.float64)
    t2 = _as_angles("orientation2", orientation2, len(t1))
    turn = np.zeros(len(t1), dtype=bool) if flipped is None else np.asarray(flipped, dtype=bool)
    if turn.shape != t1.shape:
        raise ValueError(f"flipped: expected shape {t1.shape}, got {turn.shape}")
    k = positive("scale2", scale2) / positive("scale1", scale1)
    a = t2 + np.pi * turn - t1
    if axis is not None:
        ax = np.asarray(axis, dtype=bool)
        if ax.shape != t1.shape:
            raise ValueError(f"axis: expected shape {t1.shape}, got {ax.shape}")
        a = np.where(ax, 0.0, a)
    c, s = np.cos(a), np.sin(a)
    return k * np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


# --------------------------------------------------------------------------- selection


def local_affine(x1: np.ndarray, x2: np.ndarray, k: int, min_spread_px: float = 0.0) -> np.ndarray:
    """(M, 2, 2) least-squares affine maps ``x2 - mean = A (x1 - mean)`` of each match's ``k`` nearest matches.

    The identity where there are fewer than 3 matches, the neighbourhood is degenerate, or its
    spread (the square root of the smallest eigenvalue of its scatter over ``k``) is not above
    ``min_spread_px`` pixels.
    """
    m = len(x1)
    A = np.tile(np.eye(2), (m, 1, 1))
    if m < 3:
        return A
    k = min(k, m)
    _, nn = cKDTree(x1).query(x1, k=k)
    d1 = x1[nn] - x1[nn].mean(axis=1, keepdims=True)
    d2 = x2[nn] - x2[nn].mean(axis=1, keepdims=True)
    S11 = np.einsum("nki,nkj->nij", d1, d1)
    S21 = np.einsum("nki,nkj->nij", d2, d1)
    det = S11[:, 0, 0] * S11[:, 1, 1] - S11[:, 0, 1] ** 2
    tr = S11[:, 0, 0] + S11[:, 1, 1]
    good = det > 1e-6 * np.maximum(tr, 1e-300) ** 2
    if min_spread_px > 0:
        good &= np.linalg.eigvalsh(S11)[:, 0] / k > min_spread_px**2
    A[good] = S21[good] @ np.linalg.inv(S11[good])
    return A


def _as_descriptors(name: str, d) -> np.ndarray:
    arr = np.asarray(d, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected shape (N, s*s), got {arr.shape}")
    return arr


def _as_mask(name: str, mask, n: int) -> np.ndarray:
    if mask is None:
        return np.ones(n, dtype=bool)
    arr = np.asarray(mask, dtype=bool)
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
    return arr


def _check_common(desc1: np.ndarray, desc2: np.ndarray, min_ccc: float, ratio: float | None, max_bytes: int) -> None:
    if desc1.shape[1] != desc2.shape[1]:
        raise ValueError(f"desc1, desc2: descriptor lengths differ ({desc1.shape[1]} vs {desc2.shape[1]})")
    if not -1.0 <= float(min_ccc) <= 1.0:
        raise ValueError(f"min_ccc: must be in [-1, 1], got {min_ccc!r}")
    if ratio is not None and not 0.0 < float(ratio) <= 1.0:
        raise ValueError(f"ratio: must be in (0, 1] or None, got {ratio!r}")
    if int(max_bytes) < 1:
        raise ValueError(f"max_bytes: must be >= 1, got {max_bytes!r}")


def _distinct(best: np.ndarray, second: np.ndarray, ratio: float | None) -> np.ndarray:
    """Ratio test on descriptor distances ``sqrt(2 (1 - c))``: ``d_best < ratio * d_second``."""
    if ratio is None:
        return np.ones(best.shape, dtype=bool)
    return (1.0 - best) < ratio * ratio * (1.0 - second)


def _top2_merge(best: np.ndarray, second: np.ndarray, arg: np.ndarray, b2: np.ndarray, s2: np.ndarray,
                a2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Top two of the union of two (best, second, argbest) summaries; ties keep the first."""
    take = b2 > best
    return np.where(take, b2, best), np.maximum(np.minimum(best, b2), np.maximum(second, s2)), np.where(take, a2, arg)


def _top2(C: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best value, second best value and argbest of ``C`` along ``axis`` (-inf where absent)."""
    arg = np.argmax(C, axis=axis)
    best = np.take_along_axis(C, np.expand_dims(arg, axis), axis).squeeze(axis)
    if C.shape[axis] < 2:
        return best, np.full(best.shape, -np.inf), arg
    second = -np.partition(-C, 1, axis=axis).take(1, axis=axis)
    return best, second, arg


def _axis_variant(name1: str, axis1, name2: str, axis2, d1: np.ndarray, d2: np.ndarray):
    """The validated axis-aligned descriptors (both or neither), or None."""
    if (axis1 is None) != (axis2 is None):
        raise ValueError(f"{name1}, {name2}: give both or neither")
    if axis1 is None:
        return None
    a1, a2 = _as_descriptors(name1, axis1), _as_descriptors(name2, axis2)
    if a1.shape != d1.shape or a2.shape[0] != d2.shape[0] or a2.shape[1] != a1.shape[1]:
        raise ValueError(f"{name1}, {name2}: expected shapes {d1.shape} and ({d2.shape[0]}, {a1.shape[1]}), "
                         f"got {a1.shape} and {a2.shape}")
    return a1, a2


def match_all(desc1: np.ndarray, desc2: np.ndarray, valid1: np.ndarray | None = None,
              valid2: np.ndarray | None = None, *, min_ccc: float = 0.5, half_turn: bool = True,
              ratio: float | None = None, max_bytes: int = MAX_BYTES, axis1: np.ndarray | None = None,
              axis2: np.ndarray | None = None) -> Matches:
    """All-against-all correlation matching (the top pyramid level): mutual best matches.

    Parameters
    ----------
    desc1 : (N1, s*s) descriptors of image 1 (:func:`normalize_patches`)
    desc2 : (N2, s*s) descriptors of image 2
    valid1, valid2 : (N1,), (N2,) masks of usable descriptors
    min_ccc : smallest accepted correlation coefficient
    half_turn : also correlate with patch 2 turned by 180 degrees (orientations modulo pi)
    ratio : ``None`` (default, off) or the largest accepted ratio of best to second best
        descriptor distance, applied in both directions
    max_bytes : memory limit of the blocks of the correlation matrix
    axis1, axis2 : optional (N1, t*t), (N2, t*t) descriptors of axis-aligned patches of the same
        points (zero rows where not valid); the CCC of a pair is then the larger of the two frames'

    Returns
    -------
    :class:`Matches`, sorted by ``i1``
    """
    d1, d2 = _as_descriptors("desc1", desc1), _as_descriptors("desc2", desc2)
    _check_common(d1, d2, min_ccc, ratio, max_bytes)
    axes = _axis_variant("axis1", axis1, "axis2", axis2, d1, d2)
    n1, n2 = len(d1), len(d2)
    ok1, ok2 = _as_mask("valid1", valid1, n1), _as_mask("valid2", valid2, n2)
    empty = Matches(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0), np.zeros(0, bool))
    if n1 == 0 or n2 == 0:
        return empty
    variants = [(d1, d2)] + ([(d1, d2[:, ::-1])] if half_turn else []) + ([axes] if axes is not None else [])
    rows = max(1, int(max_bytes) // (8 * n2 * (len(variants) + 1)))
    row_best, row_second = np.full(n1, -np.inf), np.full(n1, -np.inf)
    row_arg, row_variant = np.zeros(n1, np.intp), np.zeros(n1, np.intp)
    col_best, col_second, col_arg = np.full(n2, -np.inf), np.full(n2, -np.inf), np.zeros(n2, np.intp)
    for start in range(0, n1, rows):
        sl = slice(start, min(start + rows, n1))
        blocks = [a[sl] @ b.T for a, b in variants]
        C = blocks[0] if len(blocks) == 1 else np.maximum.reduce(blocks)
        C[~ok1[sl]] = -np.inf
        C[:, ~ok2] = -np.inf
        row_best[sl], row_second[sl], row_arg[sl] = _top2(C, axis=1)
        if len(blocks) > 1:
            r = np.arange(C.shape[0])
            row_variant[sl] = np.argmax(np.stack([b[r, row_arg[sl]] for b in blocks]), axis=0)
        b, s, a = _top2(C, axis=0)
        col_best, col_second, col_arg = _top2_merge(col_best, col_second, col_arg, b, s, a + start)
    i1 = np.flatnonzero((col_arg[row_arg] == np.arange(n1)) & (row_best >= min_ccc) & np.isfinite(row_best))
    i2 = row_arg[i1]
    keep = _distinct(row_best[i1], row_second[i1], ratio) & _distinct(col_best[i2], col_second[i2], ratio)
    i1, i2 = i1[keep], i2[keep]
    v = row_variant[i1]
    flip_index, axis_index = (1 if half_turn else -1), len(variants) - 1 if axes is not None else -1
    return Matches(i1=i1, i2=i2, ccc=row_best[i1], flipped=v == flip_index, axis=v == axis_index)


def _pair_ccc(d1: np.ndarray, d2: np.ndarray, i: np.ndarray, j: np.ndarray, half_turn: bool,
              max_bytes: int, axes: tuple[np.ndarray, np.ndarray] | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CCC (P,) of the candidate pairs ``(i, j)``, whether the half turn gave it (P,) and whether the
    axis-aligned patches gave it (P,)."""
    ccc, flip, axis = np.empty(len(i)), np.zeros(len(i), bool), np.zeros(len(i), bool)
    step = max(1, int(max_bytes) // (8 * d1.shape[1] * 3))
    for start in range(0, len(i), step):
        sl = slice(start, start + step)
        a, b = d1[i[sl]], d2[j[sl]]
        c = np.einsum("pk,pk->p", a, b)
        if half_turn:
            cf = np.einsum("pk,pk->p", a, b[:, ::-1])
            flip[sl] = cf > c
            c = np.maximum(c, cf)
        if axes is not None:
            ca = np.einsum("pk,pk->p", axes[0][i[sl]], axes[1][j[sl]])
            axis[sl] = ca > c
            flip[sl] &= ~axis[sl]
            c = np.maximum(c, ca)
        ccc[sl] = c
    return ccc, flip, axis


def _best_per_group(group: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For pairs grouped by ``group`` (P,): a mask of the best pair of each group (first on ties) and,
    per pair, the second best value of its group (-inf if alone)."""
    if len(c) == 0:
        return np.zeros(0, bool), np.zeros(0)
    order = np.lexsort((-c, group))
    g = group[order]
    first = np.r_[True, g[1:] != g[:-1]]
    best = np.zeros(len(c), bool)
    best[order[first]] = True
    has_second = np.r_[~first[1:], False] & first  # the next pair is in the same group
    starts = np.flatnonzero(first)
    second_val = np.full(len(starts), -np.inf)
    second_val[has_second[starts]] = c[order[starts[has_second[starts]] + 1]]
    group_of = np.cumsum(first) - 1  # group number of each sorted pair
    second = np.empty(len(c))
    second[order] = second_val[group_of]
    return best, second


def _candidate_pairs(xy2: np.ndarray, predicted: np.ndarray | None, radius: np.ndarray | None,
                     lines: np.ndarray | None, band: float | None, n1: int, max_bytes: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i, j) with ``|xy2[j] - predicted[i]| <= radius[i]`` and/or distance of ``xy2[j]`` to
    ``lines[i]`` ``<= band``."""
    if predicted is not None:
        near = cKDTree(xy2).query_ball_point(predicted, radius, return_sorted=False)
        counts = np.fromiter((len(n) for n in near), np.intp, len(near))
        i = np.repeat(np.arange(len(near), dtype=np.intp), counts)
        j = np.fromiter((k for n in near for k in n), np.intp, int(counts.sum()))
        if lines is not None:
            near = np.abs(np.einsum("pk,pk->p", lines[i, :2], xy2[j]) + lines[i, 2]) <= band
            i, j = i[near], j[near]
        return i, j
    out_i, out_j = [], []
    rows = max(1, int(max_bytes) // (8 * max(len(xy2), 1) * 2))
    for start in range(0, n1, rows):
        sl = slice(start, min(start + rows, n1))
        dist = np.abs(lines[sl, :2] @ xy2.T + lines[sl, 2:3])
        ii, jj = np.nonzero(dist <= band)
        out_i.append(ii + start)
        out_j.append(jj)
    return np.concatenate(out_i).astype(np.intp), np.concatenate(out_j).astype(np.intp)


def _as_lines(lines, n: int) -> np.ndarray:
    arr = np.asarray(lines, dtype=np.float64)
    if arr.shape != (n, 3):
        raise ValueError(f"lines: expected shape ({n}, 3), got {arr.shape}")
    norm = np.linalg.norm(arr[:, :2], axis=1)
    if not np.isfinite(arr).all() or (norm <= 0).any():
        raise ValueError("lines: need finite (a, b, c) with (a, b) != 0")
    return arr / norm[:, None]


def match_guided(desc1: np.ndarray, desc2: np.ndarray, xy2: np.ndarray, *, predicted: np.ndarray | None = None,
                 radius: float | np.ndarray | None = None, lines: np.ndarray | None = None, band: float | None = None,
                 valid1: np.ndarray | None = None, valid2: np.ndarray | None = None, min_ccc: float = 0.5,
                 half_turn: bool = True, ratio: float | None = None, max_bytes: int = MAX_BYTES,
                 axis1: np.ndarray | None = None, axis2: np.ndarray | None = None) -> Matches:
    """Guided correlation matching: only candidates near a prediction are correlated.

    A point ``j`` of image 2 is a candidate of point ``i`` of image 1 when it lies within ``radius``
    of ``predicted[i]`` (e.g. a trifocal transfer) and/or within ``band`` of the epipolar line
    ``lines[i]``; with both, both must hold. The selection is the mutual best among candidates,
    as in :func:`match_all`.

    Parameters
    ----------
    desc1 : (N1, s*s), desc2 : (N2, s*s) descriptors (:func:`normalize_patches`)
    xy2 : (N2, 2) pixels, the points of image 2
    predicted : (N1, 2) pixels, predicted positions in image 2, with ``radius`` (pixels, one for all
        points or (N1,) one per point)
    lines : (N1, 3) epipolar lines ``a x + b y + c = 0`` in image 2, with ``band`` (pixels)
    valid1, valid2, min_ccc, half_turn, ratio, max_bytes, axis1, axis2 : as in :func:`match_all`

    Returns
    -------
    :class:`Matches`, sorted by ``i1``
    """
    d1, d2 = _as_descriptors("desc1", desc1), _as_descriptors("desc2", desc2)
    _check_common(d1, d2, min_ccc, ratio, max_bytes)
    axes = _axis_variant("axis1", axis1, "axis2", axis2, d1, d2)
    n1, n2 = len(d1), len(d2)
    p2 = as_points("xy2", xy2)
    same_length(("desc2", "xy2"), d2, p2)
    if (predicted is None) != (radius is None):
        raise ValueError("predicted, radius: give both or neither")
    if (lines is None) != (band is None):
        raise ValueError("lines, band: give both or neither")
    if predicted is None and lines is None:
        raise ValueError("predicted/radius or lines/band: at least one guide is needed")
    pred = None
    if predicted is not None:
        pred = as_points("predicted", predicted)
        same_length(("desc1", "predicted"), d1, pred)
        rad = np.asarray(radius, dtype=np.float64)
        if rad.ndim == 0:
            radius = np.full(n1, positive("radius", float(rad)))
        elif rad.shape != (n1,) or not (np.isfinite(rad) & (rad > 0)).all():
            raise ValueError(f"radius: expected a positive number or ({n1},) positive values, got shape {rad.shape}")
        else:
            radius = rad
    lin = None
    if lines is not None:
        lin = _as_lines(lines, n1)
        band = positive("band", band)
    ok1, ok2 = _as_mask("valid1", valid1, n1), _as_mask("valid2", valid2, n2)
    if n1 == 0 or n2 == 0:
        return Matches(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0), np.zeros(0, bool))
    i, j = _candidate_pairs(p2, pred, radius, lin, band, n1, max_bytes)
    keep = ok1[i] & ok2[j]
    i, j = i[keep], j[keep]
    c, flip, axis = _pair_ccc(d1, d2, i, j, half_turn, max_bytes, axes)
    best_i, second_i = _best_per_group(i, c)
    best_j, second_j = _best_per_group(j, c)
    sel = best_i & best_j & (c >= min_ccc) & _distinct(c, second_i, ratio) & _distinct(c, second_j, ratio)
    order = np.argsort(i[sel], kind="stable")
    return Matches(i1=i[sel][order], i2=j[sel][order], ccc=c[sel][order], flipped=flip[sel][order],
                   axis=axis[sel][order])


# --------------------------------------------------------------------------- search at given positions


@dataclass(frozen=True)
class PositionMatches:
    """The best candidate position of each point of image 1 (N points).

    Attributes
    ----------
    xy2 : (N, 2) pixels, the best position in image 2 (meaningless where not ``found``)
    ccc : (N,) its correlation coefficient (-inf where no position was usable)
    found : (N,) the best CCC reaches ``min_ccc``
    """

    xy2: np.ndarray
    ccc: np.ndarray
    found: np.ndarray


def match_positions(desc1: np.ndarray, image2: np.ndarray, owner: np.ndarray, positions: np.ndarray,
                    affine: np.ndarray | None = None, *, size: int, min_ccc: float = 0.5,
                    valid1: np.ndarray | None = None, max_bytes: int = MAX_BYTES) -> PositionMatches:
    """Correlate each point of image 1 with patches of image 2 at candidate positions; keep the best.

    The patch of point ``i`` of image 1 is axis-aligned (``extract_patches(image1, xy1, None, size)``
    normalized); the patch of image 2 at candidate ``q`` of point ``i`` samples ``q + A_i (u, v)``
    (bilinear), so that with ``A_i`` the local affine map image 1 -> image 2 the two patches
    correspond pixel by pixel.

    Parameters
    ----------
    desc1 : (N, size*size) descriptors of the axis-aligned patches of image 1 (:func:`normalize_patches`)
    image2 : (H, W) float grey image
    owner : (M,) index of the point of image 1 each candidate position belongs to
    positions : (M, 2) pixels, candidate positions in image 2
    affine : (N, 2, 2) linear maps image 1 -> image 2 of the points (``None``: identity)
    size : odd patch side, pixels (the side of ``desc1``'s patches)
    min_ccc : smallest accepted correlation coefficient
    valid1 : (N,) usable points of image 1
    max_bytes : memory limit of the sampled patches

    Returns
    -------
    :class:`PositionMatches`; a candidate whose patch leaves image 2 or is constant is not used
    """
    img = _as_image(image2)
    s = _as_size(size)
    d1 = _as_descriptors("desc1", desc1)
    if d1.shape[1] != s * s:
        raise ValueError(f"desc1: expected {s * s} values per descriptor for size {s}, got {d1.shape[1]}")
    n = len(d1)
    pos = as_points("positions", positions)
    own = np.asarray(owner)
    if own.shape != (len(pos),) or (own.size and not np.issubdtype(own.dtype, np.integer)):
        raise ValueError(f"owner: expected ({len(pos)},) integers, got {own.shape} {own.dtype}")
    if own.size and (own.min() < 0 or own.max() >= n):
        raise ValueError(f"owner: indices must be in [0, {n}), got {own.min()}..{own.max()}")
    if affine is None:
        A = np.broadcast_to(np.eye(2), (n, 2, 2))
    else:
        A = np.asarray(affine, dtype=np.float64)
        if A.shape != (n, 2, 2) or not np.isfinite(A).all():
            raise ValueError(f"affine: expected finite values of shape ({n}, 2, 2), got {A.shape}")
    if not -1.0 <= float(min_ccc) <= 1.0:
        raise ValueError(f"min_ccc: must be in [-1, 1], got {min_ccc!r}")
    ok1 = _as_mask("valid1", valid1, n)
    best_c, best_x = np.full(n, -np.inf), np.zeros((n, 2))
    use = ok1[own] & np.isfinite(pos).all(axis=1)
    r = (s - 1) // 2
    h, w = img.shape
    ext = r * np.abs(A).sum(axis=2)  # (N, 2) half sides of the sampled patch's bounding box, x and y
    e = ext[own]
    use &= (pos[:, 0] - e[:, 0] >= 0) & (pos[:, 0] + e[:, 0] <= w - 1) & (pos[:, 1] - e[:, 1] >= 0) \
        & (pos[:, 1] + e[:, 1] <= h - 1)
    idx = np.flatnonzero(use)
    u = np.arange(-r, r + 1, dtype=np.float64)
    uu, vv = np.meshgrid(u, u)  # [v, u], as extract_patches
    off = (A @ np.stack([uu.ravel(), vv.ravel()])).astype(np.float32)  # (N, 2, s*s) offsets of each point's patch
    img32 = img.astype(np.float32)
    d32 = d1.astype(np.float32)
    nn = s * s
    rows = max(1, min(8192, int(max_bytes) // (4 * nn * 4)))
    for start in range(0, len(idx), rows):
        k = idx[start:start + rows]
        o = own[k]
        map_x = pos[k, :1].astype(np.float32) + off[o, 0]
        map_y = pos[k, 1:].astype(np.float32) + off[o, 1]
        patches = cv2.remap(img32, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        # desc1 rows are zero-mean: the patch's mean drops out of the dot product, only its norm needs it
        dot = np.einsum("pk,pk->p", patches, d32[o]).astype(np.float64)
        total = patches.sum(axis=1, dtype=np.float64)
        var = np.einsum("pk,pk->p", patches, patches).astype(np.float64) - total * total / nn
        good = var > 1e-10 * nn
        c = np.where(good, dot / np.sqrt(np.where(good, var, 1.0)), -np.inf)
        # best per owner within the block, then against the running best
        order = np.lexsort((-c, o))
        first = np.r_[True, o[order][1:] != o[order][:-1]]
        top = order[first]
        better = c[top] > best_c[o[top]]
        best_c[o[top[better]]] = c[top[better]]
        best_x[o[top[better]]] = pos[k[top[better]]]
    found = np.isfinite(best_c) & (best_c >= min_ccc)
    return PositionMatches(xy2=best_x, ccc=best_c, found=found)
