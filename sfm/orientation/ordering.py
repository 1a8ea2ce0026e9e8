"""The order of a sequence from the overlap of its images.

Mayer's orientation links the triplets ``(i, i+1, i+2)`` of an *ordered* sequence. File names
often give that order (a video, a drive, a walk along a facade), but not always: the images
of an object taken on a ring may be numbered in another order, or the ring may start in the
middle. This module finds the order from the images themselves:

1. **Overlap of every pair, cheaply** (:func:`overlap_scores`). On one coarse pyramid level
   (the finest whose geometric-mean side is at most ``level_size`` pixels, a few hundred
   pixels: the coarse levels of the features that the pair matching prepares anyway) the
   strongest ``max_points`` Förstner points of each image are correlated all against all
   (patches rotation-normalized and in the image axes, the better of the two; mutual best
   matches with a CCC of at least ``min_ccc``; :func:`matching.correlation.match_all`), and
   the matches are verified by an essential matrix in RANSAC (five-point, MSAC, local
   optimization; ``max_error_px`` on the level, ``max_trials`` samples at most). The score
   of the pair is the number of inliers. A pair whose matches (or, failing that, whose
   inliers) hardly move (median displacement below ``duplicate_px``) is one view taken twice:
   it has no baseline, its pair cannot be oriented, and its score is 0 (it is reported among
   ``duplicates``; the Middlebury temple ring has one, its first and eleventh image).
   Random matches of two images that do not overlap give a handful of chance inliers (about
   8 to 12 with the defaults); overlapping pairs give more, the more the closer the views.
2. **Order** (:func:`best_path`): the path through all images that minimizes the sum of
   ``1 / (1 + score)`` over its neighbours, which favours paths without weak links (a
   sequence breaks at its weakest link). It is a travelling-salesman path: a greedy path from
   every start image, improved by 2-opt and Or-opt moves (segments of 1 to 3 images moved
   or turned) until no move helps; the best path wins. Deterministic (ties go to the lower
   index), exact enough for the few dozen images of a ring.
3. **Ring** (:func:`as_ring`): an order whose last and first images overlap as well as its
   other neighbours (the score of the closing pair at least ``ring_fraction`` times the
   median score of the neighbours, and above ``min_inliers``) is a closed ring. It is then
   cut at its weakest link, so that the strongest links are all inside the sequence, and the
   caller may also match the pairs across the cut (:func:`ring_pairs`).
4. **Choice** (:func:`choose_order`) of ``"name"`` (file names), ``"overlap"`` (the best path)
   or ``"auto"``: with at most ``max_images`` images (the all-pairs scoring costs about
   ``n^2 / 2`` coarse pairs, about 30 ms each on one core: 3 s for 16 images, 40 s for 51) the
   overlap path is taken when the name order costs more than ``1 + auto_margin`` times as
   much, else the name order is kept (cut at its weakest link when it is a ring). The
   margin keeps the natural order of a video or a drive, which the coarse scores can only
   confirm, and of weakly textured scenes where many true neighbours score near the chance
   level; an order that the file names get badly wrong (links across the ring) costs far
   more than the margin. On the Middlebury rings: the temple's name order costs 1.75 times
   the overlap path (which is the ring), so ``"auto"`` takes the path; on the dino (dark
   background, little texture) several true neighbours score at the chance level and the
   best path is wrong in places, but only 1.6 % cheaper than the name order, which is the
   ring and is kept. ``"overlap"`` takes the path whatever it costs.

Example::

    result = choose_order(features, cameras, names, "auto", OrderOptions())
    result.order        # image indices in sequence order
    result.report       # JSON-ready: the mode, the order chosen, the scores, the seconds
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from matching.correlation import match_all
from matching.pairs import ImageFeatures
from sfm.estimators.ransac import RansacOptions, ransac
from sfm.estimators.relative_pose import EssentialEstimator
from sfm.geometry.camera import Camera
from sfm.validation import check_fields_at_least, in_range, positive

log = logging.getLogger("sfm")

#: The orders :func:`choose_order` knows.
ORDER_MODES = ("name", "overlap", "auto")


def check_mode(mode: str) -> str:
    """``mode`` when it is one of :data:`ORDER_MODES`, else ValueError."""
    if mode not in ORDER_MODES:
        raise ValueError(f"order: must be one of {ORDER_MODES}, got {mode!r}")
    return mode


@dataclass(frozen=True)
class OrderOptions:
    """Options of :func:`choose_order` (lengths in pixels of the scoring level unless said otherwise).

    Attributes
    ----------
    max_images : ``"auto"`` scores the overlap only up to this many images (else: the name order)
    auto_margin : ``"auto"`` takes the overlap path when the name order costs more than
        ``1 + auto_margin`` times as much
    level_size : the scoring level is the finest level whose geometric-mean side is at most
        this, level-0 pixels of the largest image (the coarsest level when none is)
    max_points : the strongest this many Förstner points of each image are correlated
    patch_size : odd side of the correlation patches
    min_ccc : smallest correlation coefficient of a candidate match
    max_error_px : RANSAC inlier threshold on the Sampson error
    max_trials : RANSAC samples at most
    min_inliers : a pair with fewer inliers scores 0
    duplicate_px : a pair whose inliers move by less than this (median) is one view taken twice
        and scores 0
    ring_fraction : an order is a ring when its closing pair scores at least this times the
        median score of its neighbours
    seed : base seed; pair ``(i, j)`` draws from ``default_rng([seed, i, j])``
    """

    max_images: int = 40
    auto_margin: float = 0.25
    level_size: float = 400.0
    max_points: int = 300
    patch_size: int = 15
    min_ccc: float = 0.5
    max_error_px: float = 1.0
    max_trials: int = 200
    min_inliers: int = 8
    duplicate_px: float = 1.0
    ring_fraction: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields_at_least(self, 2, "max_images")
        check_fields_at_least(self, 5, "max_points", "min_inliers")
        check_fields_at_least(self, 1, "max_trials")
        check_fields_at_least(self, 0, "seed")
        if int(self.patch_size) != self.patch_size or self.patch_size < 3 or self.patch_size % 2 == 0:
            raise ValueError(f"patch_size: must be an odd integer >= 3, got {self.patch_size!r}")
        in_range("auto_margin", self.auto_margin, 0.0, np.inf)
        positive("level_size", self.level_size)
        in_range("min_ccc", self.min_ccc, -1.0, 1.0)
        positive("max_error_px", self.max_error_px)
        in_range("duplicate_px", self.duplicate_px, 0.0, np.inf)
        in_range("ring_fraction", self.ring_fraction, 0.0, np.inf)


# ----------------------------------------------------------------------------- scores


@dataclass(frozen=True, eq=False)
class OverlapFeatures:
    """What the scoring needs of one image (small and picklable).

    Attributes
    ----------
    xy : (N, 2) pixels of the scoring level, the strongest points
    oriented, axis : (N, s*s) descriptors of rotation-normalized and axis-aligned patches
    valid : (N,) both patches are usable
    camera : the camera of the scoring level
    """

    xy: np.ndarray
    oriented: np.ndarray
    axis: np.ndarray
    valid: np.ndarray
    camera: Camera


def scoring_level(features: Sequence[ImageFeatures], level_size: float) -> int:
    """The finest pyramid level common to all images whose geometric-mean side is at most
    ``level_size`` level-0 pixels of the largest image (the coarsest common level when none is)."""
    levels = min(len(f.pyramid) for f in features)
    side = max(float(np.sqrt(f.shape[0] * f.shape[1])) for f in features)
    for level in range(levels):
        if side * 0.5**level <= level_size:
            return level
    return levels - 1


def overlap_features(features: ImageFeatures, camera: Camera, level: int, options: OrderOptions) -> OverlapFeatures:
    """The strongest ``max_points`` points of ``level`` with their two descriptors."""
    pts = features.points[level]
    k = min(len(pts), options.max_points)  # points are strongest first
    xy = np.asarray(pts.xy[:k], np.float64).reshape(-1, 2)
    if k == 0:  # no points (a blank image): nothing to match
        empty = np.zeros((0, options.patch_size**2))
        return OverlapFeatures(xy, empty, empty.copy(), np.zeros(0, bool), camera.scaled(0.5**level))
    oriented, v1 = features.descriptors(level, options.patch_size, "oriented")  # cached: the pairs reuse them
    axis, v2 = features.descriptors(level, options.patch_size, "axis")
    return OverlapFeatures(xy, oriented[:k], axis[:k], (v1 & v2)[:k], camera.scaled(0.5**level))


@dataclass(frozen=True)
class PairOverlap:
    """The overlap of one pair: candidate matches, essential-matrix inliers, their median
    displacement (pixels of the scoring level), whether it is a duplicate view, the score."""

    candidates: int
    inliers: int
    shift_px: float
    duplicate: bool
    score: int


def pair_overlap(f1: OverlapFeatures, f2: OverlapFeatures, options: OrderOptions,
                 rng: np.random.Generator) -> PairOverlap:
    """Correlation matches of two images verified by an essential matrix (see the module docstring)."""
    m = match_all(f1.oriented, f2.oriented, f1.valid, f2.valid, min_ccc=options.min_ccc, half_turn=True,
                  axis1=f1.axis, axis2=f2.axis)
    x1, x2 = f1.xy[m.i1], f2.xy[m.i2]
    n1, n2 = f1.camera.cam_from_img(x1), f2.camera.cam_from_img(x2)
    ok = np.isfinite(n1).all(axis=1) & np.isfinite(n2).all(axis=1)
    x1, x2, n1, n2 = x1[ok], x2[ok], n1[ok], n2[ok]
    if len(x1) < options.min_inliers:
        return PairOverlap(len(m.i1), 0, float("nan"), False, 0)
    moved = np.linalg.norm(x2 - x1, axis=1)
    if np.median(moved) < options.duplicate_px:  # most matches in place: no RANSAC needed (nor possible)
        still = int(np.sum(moved < options.duplicate_px))
        return PairOverlap(len(m.i1), still, float(np.median(moved)), True, 0)
    est = EssentialEstimator(n1, n2, f1.camera.focal, f2.camera.focal)
    ropt = RansacOptions(max_error=options.max_error_px, max_trials=options.max_trials,
                         min_trials=min(100, options.max_trials), min_inliers=options.min_inliers)
    res = ransac(est, ropt, rng)
    inliers = int(res.num_inliers) if res.success else 0
    if inliers < options.min_inliers:
        return PairOverlap(len(m.i1), inliers, float("nan"), False, 0)
    inl = res.inlier_mask
    shift = float(np.median(np.linalg.norm(x2[inl] - x1[inl], axis=1)))
    duplicate = shift < options.duplicate_px
    return PairOverlap(len(m.i1), inliers, shift, duplicate, 0 if duplicate else inliers)


def _score_task(task: tuple) -> list[tuple[int, int, PairOverlap]]:
    """Score a batch of pairs (a top-level function, so that process pools can pickle it)."""
    pairs, feats, options = task
    return [(i, j, pair_overlap(feats[i], feats[j], options, np.random.default_rng([options.seed, i, j])))
            for i, j in pairs]


@dataclass(frozen=True, eq=False)
class OverlapScores:
    """The overlap of all pairs (:func:`overlap_scores`).

    Attributes
    ----------
    score : (n, n) symmetric scores (0 on the diagonal)
    pairs : ``(i, j) -> PairOverlap`` for ``i < j``
    level : the scoring level
    seconds : wall time
    """

    score: np.ndarray
    pairs: dict
    level: int
    seconds: float

    @property
    def duplicates(self) -> list[tuple[int, int]]:
        """The pairs judged to be one view taken twice."""
        return [k for k, p in self.pairs.items() if p.duplicate]


def overlap_scores(features: Sequence[ImageFeatures], cameras: Sequence[Camera], options: OrderOptions | None = None,
                   executor: Executor | None = None) -> OverlapScores:
    """Score the overlap of every pair of images (see the module docstring).

    Parameters
    ----------
    features : per image, from :func:`matching.pairs.prepare_image`
    cameras : their level-0 cameras
    options : :class:`OrderOptions`
    executor : scores batches of pairs concurrently (None: serially); the result is the same

    Returns
    -------
    OverlapScores
    """
    options = OrderOptions() if options is None else options
    if len(features) != len(cameras):
        raise ValueError(f"cameras: expected one per image ({len(features)}), got {len(cameras)}")
    t0 = time.perf_counter()
    n = len(features)
    level = scoring_level(features, options.level_size)
    feats = [overlap_features(f, c, level, options) for f, c in zip(features, cameras)]
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    if executor is None or len(pairs) < 2:
        results = _score_task((pairs, feats, options))
    else:
        # batches of whole rows, each carrying only the features it needs
        batches: list[list[tuple[int, int]]] = [[] for _ in range(min(len(pairs), 4 * max(1, n // 8)))]
        for k, i in enumerate(range(n)):
            batches[k % len(batches)].extend((i, j) for j in range(i + 1, n))
        tasks = []
        for batch in batches:
            if batch:
                need = sorted({v for p in batch for v in p})
                tasks.append((batch, {v: feats[v] for v in need}, options))
        results = [r for part in executor.map(_score_task, tasks) for r in part]
    score = np.zeros((n, n))
    table = {}
    for i, j, p in sorted(results, key=lambda r: (r[0], r[1])):
        score[i, j] = score[j, i] = p.score
        table[(i, j)] = p
    return OverlapScores(score, table, level, time.perf_counter() - t0)


# ----------------------------------------------------------------------------- order


def link_costs(score: np.ndarray) -> np.ndarray:
    """The cost ``1 / (1 + score)`` of making two images neighbours."""
    return 1.0 / (1.0 + np.asarray(score, np.float64))


def path_cost(order: Sequence[int], cost: np.ndarray) -> float:
    """The sum of the costs of the neighbours of ``order``."""
    o = np.asarray(order, np.intp)
    return float(cost[o[:-1], o[1:]].sum()) if len(o) > 1 else 0.0


def _two_opt(order: list[int], W: np.ndarray) -> bool:
    """One best-improvement 2-opt move of the open path (reverses ``order[i..j]``); True if improved."""
    n = len(order)
    o = np.asarray(order)
    best, move = -1e-12, None
    for i in range(n - 1):
        j = np.arange(i + 1, n)
        left = W[o[i - 1], o[i]] if i > 0 else 0.0
        right = np.where(j + 1 < n, W[o[j], o[np.minimum(j + 1, n - 1)]], 0.0)
        new_left = W[o[i - 1], o[j]] if i > 0 else np.zeros(len(j))
        new_right = np.where(j + 1 < n, W[o[i], o[np.minimum(j + 1, n - 1)]], 0.0)
        gain = left + right - new_left - new_right
        k = int(np.argmax(gain))
        if gain[k] > best + 1e-12:
            best, move = gain[k], (i, int(j[k]))
    if move is None:
        return False
    i, j = move
    order[i:j + 1] = order[i:j + 1][::-1]
    return True


def _or_opt(order: list[int], W: np.ndarray) -> bool:
    """The first improving Or-opt move: a segment of 1 to 3 images moved elsewhere, possibly turned."""
    n = len(order)
    for length in (1, 2, 3)[:max(0, n - 2)]:  # leave at least two images to insert between
        for i in range(n - length + 1):
            seg = order[i:i + length]
            rest = order[:i] + order[i + length:]
            # what taking the segment out saves
            before = ((W[order[i - 1], seg[0]] if i > 0 else 0.0)
                      + (W[seg[-1], order[i + length]] if i + length < n else 0.0))
            joined = W[order[i - 1], order[i + length]] if 0 < i and i + length < n else 0.0
            saved = before - joined
            r = np.asarray(rest)
            m = len(r)
            k = np.arange(m + 1)  # insert before rest[k]
            prev = np.where(k > 0, r[np.maximum(k - 1, 0)], -1)
            nxt = np.where(k < m, r[np.minimum(k, m - 1)], -1)
            broken = np.where((k > 0) & (k < m), W[np.maximum(prev, 0), np.maximum(nxt, 0)], 0.0)
            best, cand = 1e-12, None
            for s in (seg, seg[::-1]):
                added = (np.where(prev >= 0, W[np.maximum(prev, 0), s[0]], 0.0)
                         + np.where(nxt >= 0, W[s[-1], np.maximum(nxt, 0)], 0.0) - broken)
                gain = saved - added
                gain[i] = -np.inf if s is seg else gain[i]  # the segment back in place, unturned
                j = int(np.argmax(gain))
                if gain[j] > best:
                    best, cand = gain[j], rest[:j] + list(s) + rest[j:]
            if cand is not None:
                order[:] = cand
                return True
    return False


def best_path(cost: np.ndarray) -> list[int]:
    """The open path through all nodes of least total cost (greedy from every start, 2-opt, Or-opt).

    Parameters
    ----------
    cost : (n, n) symmetric costs of neighbours

    Returns
    -------
    The order (node indices); of two paths of equal cost the one found first (lower start) wins,
    and the path is turned so that its first node is lower than its last.
    """
    W = np.asarray(cost, np.float64)
    n = len(W)
    if n <= 2:
        return list(range(n))
    best, best_cost = None, np.inf
    for start in range(n):
        order, left = [start], [v for v in range(n) if v != start]
        while left:
            nxt = min(left, key=lambda v: (W[order[-1], v], v))
            order.append(nxt)
            left.remove(nxt)
        while _two_opt(order, W) or _or_opt(order, W):
            pass
        c = path_cost(order, W)
        if c < best_cost - 1e-12:
            best, best_cost = order, c
    return best if best[0] < best[-1] else best[::-1]


def as_ring(order: Sequence[int], score: np.ndarray, options: OrderOptions) -> tuple[list[int], bool]:
    """``order`` cut at its weakest link when it is a closed ring (see the module docstring).

    Returns the order (turned so that it does not start at a higher index than its first
    image had, unless the cut moves) and whether it is a ring.
    """
    order = list(order)
    n = len(order)
    if n < 4:
        return order, False
    links = np.array([score[order[k], order[(k + 1) % n]] for k in range(n)])  # links[-1]: the closing pair
    closing = links[-1]
    if not (closing >= options.min_inliers and closing >= options.ring_fraction * float(np.median(links[:-1]))):
        return order, False
    cut = int(np.argmin(links))  # first weakest link; the ring is opened after order[cut]
    if links[cut] >= closing:
        return order, True
    ring = order[cut + 1:] + order[:cut + 1]
    return ring, True


def ring_pairs(n: int, neighbours: int) -> list[tuple[int, int]]:
    """The pairs ``(i, j)``, ``i < j``, of a ring of ``n`` images that are at most ``neighbours``
    apart across the cut between image ``n - 1`` and image 0 (e.g. ``(0, n-1), (0, n-2), (1, n-1)``)."""
    out = set()
    for i in range(n):
        for d in range(1, neighbours + 1):
            j = i + d
            if j >= n and (j - n) < i:
                out.add((j - n, i))
    return sorted(out)


# ----------------------------------------------------------------------------- choice


@dataclass(frozen=True)
class OrderDecision:
    """The order chosen from the scores (:func:`order_from_scores`).

    Attributes
    ----------
    order : node indices in sequence order
    ring : the order is a closed ring, cut at its weakest link
    chosen : ``"name"`` (the given order, perhaps cut elsewhere as a ring) or ``"overlap"``
    why : the reason, for the report
    cost : the path costs of the name order, of the overlap path and of the order chosen
    overlap_order, overlap_ring : the overlap path (as a ring cut at its weakest link when it is one)
    name_ring : the name order is a ring
    """

    order: list
    ring: bool
    chosen: str
    why: str
    cost: dict
    overlap_order: list
    overlap_ring: bool
    name_ring: bool


def order_from_scores(score: np.ndarray, mode: str = "auto", options: OrderOptions | None = None) -> OrderDecision:
    """The order of ``n`` images from their overlap scores (see the module docstring).

    Parameters
    ----------
    score : (n, n) symmetric overlap scores (:attr:`OverlapScores.score`), images in name order
    mode : ``"overlap"`` (the best path) or ``"auto"`` (the best path only when the name
        order costs more than ``1 + auto_margin`` times as much); ``"name"`` keeps the name
        order, cut at its weakest link when it is a ring

    Returns
    -------
    OrderDecision
    """
    options = OrderOptions() if options is None else options
    check_mode(mode)
    score = np.asarray(score, np.float64)
    if score.ndim != 2 or score.shape[0] != score.shape[1]:
        raise ValueError(f"score: expected a square matrix, got shape {score.shape}")
    n = len(score)
    cost = link_costs(score)
    path, path_ring = as_ring(best_path(cost), score, options)
    named, name_ring = as_ring(list(range(n)), score, options)
    c_path, c_name = path_cost(path, cost), path_cost(named, cost)
    ratio = c_name / c_path if c_path > 0 else 1.0
    if mode == "overlap":
        chosen, order, ring, why = "overlap", path, path_ring, "requested"
    elif mode == "name":
        chosen, order, ring, why = "name", named, name_ring, "requested"
    elif ratio <= 1.0 + options.auto_margin:
        chosen, order, ring = "name", named, name_ring
        why = f"the name order costs {ratio:.3f} times the overlap path, at most 1 + auto_margin"
    else:
        chosen, order, ring = "overlap", path, path_ring
        why = f"the name order costs {ratio:.3f} times the overlap path, more than 1 + auto_margin"
    costs = {"name": round(c_name, 4), "overlap": round(c_path, 4), "chosen": round(path_cost(order, cost), 4)}
    return OrderDecision(order, ring, chosen, why, costs, path, path_ring, name_ring)


@dataclass(frozen=True, eq=False)
class OrderResult:
    """Outcome of :func:`choose_order`.

    Attributes
    ----------
    order : image indices (into the name order) in sequence order
    ring : the order is a closed ring, cut at its weakest link (its closing pairs overlap)
    chosen : ``"name"`` or ``"overlap"``
    scores : the overlap scores (None when not computed)
    report : JSON-ready: mode, chosen, why, the order by name, ring, the scoring level, the
        costs of the name order and of the overlap path, the scores of the pairs (inliers,
        candidates), the duplicates, the seconds
    """

    order: list[int]
    ring: bool
    chosen: str
    scores: OverlapScores | None
    report: dict


def choose_order(features: Sequence[ImageFeatures], cameras: Sequence[Camera], names: Sequence[str],
                 mode: str = "auto", options: OrderOptions | None = None,
                 executor: Executor | None = None) -> OrderResult:
    """The sequence order of the images (see the module docstring).

    Parameters
    ----------
    features : per image in name order, from :func:`matching.pairs.prepare_image`
    cameras : their level-0 cameras
    names : their file names (for the report)
    mode : ``"name"``, ``"overlap"`` or ``"auto"`` (see the module docstring)
    options : :class:`OrderOptions`
    executor : for :func:`overlap_scores`

    Returns
    -------
    OrderResult
    """
    options = OrderOptions() if options is None else options
    check_mode(mode)
    n = len(features)
    if len(names) != n or len(cameras) != n:
        raise ValueError(f"names, cameras: expected one per image ({n}), got {len(names)} and {len(cameras)}")
    t0 = time.perf_counter()
    name_order = list(range(n))
    report: dict = {"mode": mode, "images": n}
    if mode == "name" or n < 3 or (mode == "auto" and n > options.max_images):
        why = ("requested" if mode == "name" else f"{n} images, fewer than 3" if n < 3
               else f"{n} images, more than max_images {options.max_images}: the all-pairs scoring is not done")
        report.update(chosen="name", why=why, order=list(names), ring=False, seconds=round(time.perf_counter() - t0, 3))
        return OrderResult(name_order, False, "name", None, report)

    scores = overlap_scores(features, cameras, options, executor)
    decision = order_from_scores(scores.score, mode, options)
    order, ring, chosen = decision.order, decision.ring, decision.chosen
    path = decision.overlap_order
    links = [int(scores.score[a, b]) for a, b in zip(order[:-1], order[1:])]
    report.update(
        chosen=chosen, why=decision.why, order=[names[v] for v in order], ring=ring, level=scores.level,
        cost=decision.cost, overlap_order=[names[v] for v in path], overlap_ring=decision.overlap_ring,
        name_ring=decision.name_ring,
        neighbour_scores=links, closing_score=int(scores.score[order[-1], order[0]]),
        duplicates=[[names[i], names[j]] for i, j in scores.duplicates],
        scores={f"{names[i]}|{names[j]}": [p.score, p.inliers, p.candidates] for (i, j), p in scores.pairs.items()},
        seconds_scores=round(scores.seconds, 3), seconds=round(time.perf_counter() - t0, 3))
    log.info("order: %s (%s)%s, neighbour scores %s", chosen, decision.why, ", a ring" if ring else "", links)
    return OrderResult(order, ring, chosen, scores, report)
