"""What the orientation sees: keypoints per image and correspondences per image pair.

The orientation core works on an abstract input, so that it runs on synthetic scenes
without images and on the matches of :mod:`matching.pairs` alike:

- per image a :class:`Keypoints` table: the 2-D observations of that image, the keypoint
  id of an observation being its row; its pixel and optional 2x2 covariance are the ones
  every multi-view step (triangulation, bundle adjustment) uses for that keypoint;
- per image pair ``(i, j)``, ``i < j``, a :class:`PairCorrespondences`: keypoint ids
  ``k_i`` in image ``i`` matched to ``k_j`` in image ``j``, with the pixels *this pair*
  measured (used for the pair's relative orientation), the optional covariances of the
  second point, and the pair's :class:`~sfm.geometry.two_view.TwoViewResult` when it was
  already estimated;
- a :class:`SequenceMatches` collects the cameras, keypoints and pairs of an ordered sequence.

Keypoint identity from :class:`matching.pairs.PairMatches` (:func:`from_pair_matches`)
    In a pair ``(i, j)`` the points of image ``i`` (image 1) are Förstner points, identified
    by ``(level, index1)`` and tracked to level 0 with the template centred on them, so the
    same Förstner point has the same level-0 pixel in every pair it is image 1 of. The
    points of image ``j`` (image 2) are least-squares-matching positions, not Förstner
    points, and differ slightly from pair to pair. So all observations of one image, from
    every pair it is in (as image 1 or image 2), are merged into keypoints as follows:
    two observations are the same keypoint when they have the same ``(level, index1)``
    (image-1 role) or lie within ``tolerance_px`` of each other (any role), transitively
    (connected components). The keypoint's pixel is that of its first observation in a
    fixed order: image-1 observations first (pairs by partner image, then match order),
    then image-2 observations (pairs by partner image, then match order); its covariance is
    that observation's LSM covariance (unknown, NaN, for an image-1 observation: the
    bundle adjustment fills it in, see :mod:`sfm.orientation.block`). Two matches of one
    pair that fall on the same keypoint are ambiguous and are dropped by the orientation.
    A pair ``(i, j)`` may also be given matched the other way round (image ``j`` as image 1,
    ``reverse``): its Förstner points of ``j`` are keyed like those of every pair ``j`` is image
    1 of, its LSM positions in ``i`` merge by position, and its correspondences join those of
    ``(i, j)`` where both of their keypoints are new to that pair.

Synthetic sequences (:func:`sequence_from_scene`)
    Keypoint ``k`` of image ``v`` is the ``k``-th point (by point index) visible in ``v``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Mapping, Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from sfm.geometry.camera import Camera
from sfm.geometry.two_view import TwoViewResult
from sfm.synthetic import SyntheticScene
from sfm.validation import as_points, positive, same_length

#: Relative tolerance on the symmetry of a keypoint covariance.
_SYMMETRY_RTOL = 1e-9


def as_index_array(name: str, a, length: int | None = None) -> np.ndarray:
    """``a`` as a 1-D int64 array of non-negative integers (of ``length`` when given)."""
    arr = np.asarray(a)
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array of integers, got shape {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name}: expected integers, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    if length is not None and len(arr) != length:
        raise ValueError(f"{name}: expected {length} entries, got {len(arr)}")
    if arr.size and arr.min() < 0:
        raise ValueError(f"{name}: indices must be >= 0, got {int(arr.min())}")
    return arr


def check_covariances(name: str, cov, n: int, allow_unknown: bool) -> np.ndarray | None:
    """``cov`` as ``(n, 2, 2)`` symmetric positive-definite matrices (all-NaN ones = unknown when allowed)."""
    if cov is None:
        return None
    c = np.array(cov, dtype=np.float64)
    if c.shape != (n, 2, 2):
        raise ValueError(f"{name}: expected shape ({n}, 2, 2), got {c.shape}")
    nan = np.isnan(c)
    unknown = nan.all(axis=(1, 2))
    partial = nan.any(axis=(1, 2)) & ~unknown
    if partial.any() or (unknown.any() and not allow_unknown) or np.isinf(c).any():
        bad = np.flatnonzero(partial | (unknown & (not allow_unknown)) | np.isinf(c).any(axis=(1, 2)))
        raise ValueError(f"{name}: {len(bad)} matrix(es) have NaN or infinite values (first at row {int(bad[0])})")
    k = ~unknown
    scale = np.abs(c[k]).max(axis=(1, 2)) if k.any() else np.zeros(0)
    asym = np.abs(c[k, 0, 1] - c[k, 1, 0]) > _SYMMETRY_RTOL * np.maximum(scale, 1e-300)
    det = c[k, 0, 0] * c[k, 1, 1] - c[k, 0, 1] * c[k, 1, 0]
    bad = asym | (c[k, 0, 0] <= 0) | (det <= 0)
    if bad.any():
        row = int(np.flatnonzero(k)[np.flatnonzero(bad)[0]])
        raise ValueError(f"{name}: matrix at row {row} is not symmetric positive definite")
    c[k] = 0.5 * (c[k] + np.swapaxes(c[k], 1, 2))
    c.flags.writeable = False
    return c


@dataclass(frozen=True, eq=False)
class Keypoints:
    """The 2-D observations of one image; a keypoint's id is its row.

    Attributes
    ----------
    xy : (K, 2) pixels (top-left pixel centre at (0, 0))
    cov : (K, 2, 2) covariances in pixels squared, all-NaN matrices where unknown; or None
    """

    xy: np.ndarray
    cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        xy = as_points("xy", self.xy, 2)
        xy.flags.writeable = False
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "cov", check_covariances("cov", self.cov, len(xy), allow_unknown=True))

    def __len__(self) -> int:
        return len(self.xy)


@dataclass(frozen=True, eq=False)
class PairCorrespondences:
    """Correspondences of an image pair ``(i, j)`` by keypoint ids, with the pair's own measurements.

    Attributes
    ----------
    i, j : image indices, ``i < j``; image ``i`` is the first image of the pair
    k_i, k_j : (M,) keypoint ids in images ``i`` and ``j``
    x_i, x_j : (M, 2) pixels as measured by this pair (they estimate its relative orientation)
    cov_j : (M, 2, 2) covariances of ``x_j`` (pixels squared, e.g. from LSM), or None
    two_view : the pair's relative orientation if already estimated; its pose and decision
        are used as they are, and its ``inlier_mask`` selects the inliers when it has ``M``
        entries (otherwise all ``M`` correspondences are its inliers, as for
        :class:`matching.pairs.PairMatches`)
    """

    i: int
    j: int
    k_i: np.ndarray
    k_j: np.ndarray
    x_i: np.ndarray
    x_j: np.ndarray
    cov_j: np.ndarray | None = None
    two_view: TwoViewResult | None = None

    def __post_init__(self) -> None:
        for name in ("i", "j"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{name}: must be an integer >= 0, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.i >= self.j:
            raise ValueError(f"j: must be greater than i, got i = {self.i}, j = {self.j}")
        k_i = as_index_array("k_i", self.k_i)
        k_j = as_index_array("k_j", self.k_j)
        x_i = as_points("x_i", self.x_i, 2)
        x_j = as_points("x_j", self.x_j, 2)
        same_length(("k_i", "k_j", "x_i", "x_j"), k_i, k_j, x_i, x_j)
        for arr in (k_i, k_j, x_i, x_j):
            arr.flags.writeable = False
        object.__setattr__(self, "k_i", k_i)
        object.__setattr__(self, "k_j", k_j)
        object.__setattr__(self, "x_i", x_i)
        object.__setattr__(self, "x_j", x_j)
        object.__setattr__(self, "cov_j", check_covariances("cov_j", self.cov_j, len(k_i), allow_unknown=False))
        if self.two_view is not None and not isinstance(self.two_view, TwoViewResult):
            raise ValueError(f"two_view: expected a TwoViewResult or None, got {type(self.two_view).__name__}")

    def __len__(self) -> int:
        return len(self.k_i)

    @property
    def images(self) -> tuple[int, int]:
        return self.i, self.j


@dataclass(frozen=True, eq=False)
class SequenceMatches:
    """The cameras, keypoints and pair correspondences of an ordered image sequence.

    Attributes
    ----------
    cameras : V cameras, one per image
    keypoints : V :class:`Keypoints`, one per image
    pairs : ``(i, j) -> PairCorrespondences`` of images ``i < j``
    """

    cameras: tuple[Camera, ...]
    keypoints: tuple[Keypoints, ...]
    pairs: Mapping[tuple[int, int], PairCorrespondences]

    def __post_init__(self) -> None:
        cameras, keypoints = tuple(self.cameras), tuple(self.keypoints)
        if len(cameras) < 2:
            raise ValueError(f"cameras: a sequence needs at least 2 images, got {len(cameras)}")
        if len(keypoints) != len(cameras):
            raise ValueError(f"keypoints: expected one Keypoints per camera ({len(cameras)}), got {len(keypoints)}")
        for v, (cam, kp) in enumerate(zip(cameras, keypoints)):
            if not isinstance(cam, Camera):
                raise ValueError(f"cameras: entry {v} is not a Camera, got {type(cam).__name__}")
            if not isinstance(kp, Keypoints):
                raise ValueError(f"keypoints: entry {v} is not a Keypoints, got {type(kp).__name__}")
        pairs = dict(sorted(dict(self.pairs).items()))
        for key, pair in pairs.items():
            if not isinstance(pair, PairCorrespondences):
                raise ValueError(f"pairs: value for {key!r} is not a PairCorrespondences, got {type(pair).__name__}")
            if tuple(key) != pair.images:
                raise ValueError(f"pairs: key {key!r} differs from the pair's images {pair.images}")
            if pair.j >= len(cameras):
                raise ValueError(f"pairs: pair {key} refers to image {pair.j}, there are {len(cameras)}")
            for side, image in (("k_i", pair.i), ("k_j", pair.j)):
                ids = getattr(pair, side)
                if len(ids) and ids.max() >= len(keypoints[image]):
                    raise ValueError(f"pairs: pair {key} {side} refers to keypoint {int(ids.max())} of image {image}, "
                                     f"which has {len(keypoints[image])}")
        object.__setattr__(self, "cameras", cameras)
        object.__setattr__(self, "keypoints", keypoints)
        object.__setattr__(self, "pairs", pairs)

    @property
    def n_images(self) -> int:
        return len(self.cameras)

    def pair(self, i: int, j: int) -> PairCorrespondences | None:
        """The correspondences of images ``i < j``, or None when the pair is not given."""
        return self.pairs.get((i, j))


# ----------------------------------------------------------------------------- synthetic


def sequence_from_scene(scene: SyntheticScene, offsets: Sequence[int] = (1, 2)) -> SequenceMatches:
    """The matches of a synthetic scene as an ordered sequence (noise and outliers included).

    Parameters
    ----------
    scene : from :func:`sfm.synthetic.make_scene`
    offsets : the pairs ``(v, v + o)`` for each ``o`` are given (``(1, 2)``: what triplets need)

    Returns
    -------
    SequenceMatches in which keypoint ``k`` of image ``v`` is the ``k``-th point visible in
    ``v`` (by point index), all points visible in both images of a pair are its
    correspondences, without covariances or two-view results.
    """
    if not isinstance(scene, SyntheticScene):
        raise ValueError(f"scene: must be a SyntheticScene, got {type(scene).__name__}")
    n = scene.n_views
    rank = np.cumsum(scene.visible, axis=0) - 1  # (P, V) keypoint id of each visible point
    keypoints = tuple(Keypoints(scene.observations[scene.visible[:, v], v]) for v in range(n))
    pairs = {}
    for offset in sorted(set(int(o) for o in offsets)):
        if offset < 1:
            raise ValueError(f"offsets: must be >= 1, got {offset}")
        for i in range(n - offset):
            j = i + offset
            ids = np.flatnonzero(scene.visible[:, i] & scene.visible[:, j])
            pairs[(i, j)] = PairCorrespondences(i, j, rank[ids, i], rank[ids, j], scene.observations[ids, i],
                                                scene.observations[ids, j])
    return SequenceMatches(tuple([scene.camera] * n), keypoints, pairs)


# ----------------------------------------------------------------------------- PairMatches


def _merge_observations(xy: np.ndarray, key: np.ndarray, tolerance_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Keypoint labels of observations ``xy (M, 2)`` with identity keys ``key (M,)`` (-1: none).

    Observations with the same key >= 0, or within ``tolerance_px`` of each other, are one
    keypoint (transitively). Labels number the keypoints in the order of their first
    observation; returns ``labels (M,)`` and ``first (K,)``, the first observation of each.
    """
    m = len(xy)
    if m == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    close = cKDTree(xy).query_pairs(tolerance_px, output_type="ndarray").reshape(-1, 2)
    keyed = np.flatnonzero(key >= 0)
    _, first_of_key, inverse = np.unique(key[keyed], return_index=True, return_inverse=True)
    same = np.stack([keyed, keyed[first_of_key][inverse]], axis=1)
    edges = np.vstack([close, same])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(m, m))
    _, component = connected_components(graph, directed=False)
    _, first, inverse = np.unique(component, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    relabel = np.empty_like(order)
    relabel[order] = np.arange(len(order))
    return relabel[inverse].astype(np.int64), first[order].astype(np.int64)


def _observations_of_image(v: int, items: list,
                           reverse_items: list = ()) -> list[tuple[tuple[int, int, int], np.ndarray, np.ndarray, np.ndarray]]:
    """The observations of image ``v`` in the pairs ``items`` (sorted ``((i, j), PairMatches)``) and
    the pairs matched the other way round ``reverse_items`` (image ``j`` as image 1), in merge order.

    Returns one ``(name, xy (M, 2), cov (M, 2, 2), key (M,))`` per pair and side, ``name``
    ``(i, j, side)``: side 0 (``v`` is image 1: Förstner points keyed by level and index,
    no covariance) for all such pairs first, then side 2 (``v`` is image 1 of a reverse pair,
    keyed alike), then side 1 (``v`` is image 2: LSM positions with their covariances, no key),
    then side 3 (``v`` is image 2 of a reverse pair).
    """
    parts = []
    roles = ((items, 0, lambda i, j: i), (reverse_items, 2, lambda i, j: j))
    for pairs, side, first in roles:
        for (i, j), pm in pairs:
            if first(i, j) == v:
                unknown = np.full((len(pm), 2, 2), np.nan)
                key = np.asarray(pm.level, np.int64) * 2**40 + np.asarray(pm.index1, np.int64)
                parts.append(((i, j, side), np.asarray(pm.x1).reshape(-1, 2), unknown, key))
    roles = ((items, 1, lambda i, j: j), (reverse_items, 3, lambda i, j: i))
    for pairs, side, second in roles:
        for (i, j), pm in pairs:
            if second(i, j) == v:
                cov = np.asarray(pm.cov2, np.float64).reshape(-1, 2, 2)
                parts.append(((i, j, side), np.asarray(pm.x2).reshape(-1, 2), cov, np.full(len(pm), -1, np.int64)))
    return parts


def _with_reverse(k_i: np.ndarray, k_j: np.ndarray, rk_i: np.ndarray, rk_j: np.ndarray) -> np.ndarray:
    """(R,) bool: the reverse correspondences ``rk_i -> rk_j`` that add a point to the forward ones
    ``k_i -> k_j``: each keypoint once among them, and neither keypoint in a forward correspondence
    (a point matched both ways is kept as the forward pair measured it)."""
    fresh = ~np.isin(rk_i, k_i) & ~np.isin(rk_j, k_j)
    _, inv_i, cnt_i = np.unique(rk_i, return_inverse=True, return_counts=True)
    _, inv_j, cnt_j = np.unique(rk_j, return_inverse=True, return_counts=True)
    return fresh & (cnt_i[inv_i] == 1) & (cnt_j[inv_j] == 1)


def from_pair_matches(matches: Mapping[tuple[int, int], object], cameras: Sequence[Camera],
                      tolerance_px: float = 0.5,
                      reverse: Mapping[tuple[int, int], object] | None = None) -> SequenceMatches:
    """The matches of :func:`matching.pairs.match_pair` as a :class:`SequenceMatches`.

    Parameters
    ----------
    matches : ``(i, j) -> PairMatches`` of images ``i < j`` (image ``i`` was image 1)
    cameras : the level-0 camera of every image of the sequence
    tolerance_px : observations of one image closer than this are one keypoint, pixels
        (see the module docstring for the whole merge rule)
    reverse : ``(i, j) -> PairMatches`` of images ``i < j`` matched the other way round (image
        ``j`` was image 1; e.g. seeded by the pair ``(i, j)`` of ``matches``). Its observations
        merge into the keypoints like the others (its Förstner points of ``j`` keyed as those of
        the pairs ``j`` is image 1 of); its correspondences join those of the pair ``(i, j)``
        where both of their keypoints are new to that pair (the others are points the pair has
        already matched). A chained triplet rooted at ``j`` (:mod:`sfm.orientation.triplets`) then
        finds the Förstner points of ``j`` in both of its pairs. The LSM covariance of such a
        correspondence was measured in image ``i`` (its LSM position there); it stands as the
        ``cov_j`` of the Förstner point of ``j``, the covariance of the match's displacement in
        the other image's pixels (the frames differ by the local affine map, close to the
        identity between neighbouring views).

    Returns
    -------
    SequenceMatches whose pairs keep each PairMatches' own pixels, LSM covariances and
    final :class:`~sfm.geometry.two_view.TwoViewResult`.
    """
    from matching.pairs import PairMatches  # here: the orientation core itself does not need the matching chain

    positive("tolerance_px", tolerance_px)
    cameras = tuple(cameras)
    n = len(cameras)
    items = sorted(dict(matches).items())
    reverse_items = sorted(dict(reverse or {}).items())
    for what, entries in (("matches", items), ("reverse", reverse_items)):
        for (i, j), pm in entries:
            if not isinstance(pm, PairMatches):
                raise ValueError(f"{what}: value for {(i, j)!r} is not a PairMatches, got {type(pm).__name__}")
            if not (0 <= i < j < n):
                raise ValueError(f"{what}: key {(i, j)!r} must be images i < j of the {n} cameras")
    labels: dict[tuple[int, int, int], np.ndarray] = {}
    keypoints = []
    for v in range(n):
        parts = _observations_of_image(v, items, reverse_items)
        xy = np.vstack([p[1] for p in parts]) if parts else np.zeros((0, 2))
        cov = np.concatenate([p[2] for p in parts]) if parts else np.zeros((0, 2, 2))
        key = np.concatenate([p[3] for p in parts]) if parts else np.zeros(0, np.int64)
        label, first = _merge_observations(xy, key, tolerance_px)
        keypoints.append(Keypoints(xy[first], cov[first]))
        bounds = np.cumsum([0] + [len(p[1]) for p in parts])
        for (name, *_), lo, hi in zip(parts, bounds[:-1], bounds[1:]):
            labels[name] = label[lo:hi]
    pairs = {(i, j): PairCorrespondences(i, j, labels[(i, j, 0)], labels[(i, j, 1)], pm.x1, pm.x2,
                                         pm.cov2 if len(pm) else None, pm.two_view)
             for (i, j), pm in items}
    for (i, j), rpm in reverse_items:
        if not len(rpm):
            continue
        rk_i, rk_j = labels[(i, j, 3)], labels[(i, j, 2)]
        pair = pairs.get((i, j))
        if pair is None or not len(pair):  # the reverse pair alone (its own orientation, inverted)
            tv = rpm.two_view
            pairs[(i, j)] = PairCorrespondences(i, j, rk_i, rk_j, rpm.x2, rpm.x1, rpm.cov2, _inverted(tv))
            continue
        add = _with_reverse(pair.k_i, pair.k_j, rk_i, rk_j)
        cov = pair.cov_j if pair.cov_j is not None else np.full((len(pair), 2, 2), np.nan)
        pairs[(i, j)] = PairCorrespondences(
            i, j, np.concatenate([pair.k_i, rk_i[add]]), np.concatenate([pair.k_j, rk_j[add]]),
            np.vstack([pair.x_i, rpm.x2[add]]), np.vstack([pair.x_j, rpm.x1[add]]),
            np.concatenate([cov, np.asarray(rpm.cov2)[add]]) if pair.cov_j is not None else None, pair.two_view)
    return SequenceMatches(cameras, tuple(keypoints), pairs)


def _inverted(tv: TwoViewResult | None) -> TwoViewResult | None:
    """The two-view result of a pair matched the other way round, for the pair as ``(i, j)``: the
    inverse pose (unit translation), the transposed essential matrix; None without a pose."""
    if tv is None or tv.cam2_from_cam1 is None:
        return None
    pose = tv.cam2_from_cam1.inverse()
    essential = None if tv.essential_pose is None else tv.essential_pose.inverse()
    return replace(tv, cam2_from_cam1=pose, essential_pose=essential, E=None if tv.E is None else tv.E.T,
                   H=None if tv.H is None else np.linalg.inv(tv.H))
