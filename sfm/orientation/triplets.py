"""Orientation of calibrated image triplets after Mayer (2008), and of a lone pair.

A triplet ``(a, b, c)`` of an ordered sequence (``(i, i+1, i+2)``) is oriented as follows:

1. **Two pairs.** The relative orientations ``b_from_a`` and ``c_from_a`` by the five-point
   algorithm in RANSAC with GRIC (:func:`sfm.geometry.two_view.estimate_two_view`, or the
   pair's own :class:`~sfm.geometry.two_view.TwoViewResult` when given), camera ``a`` fixed
   at the identity. A pair that GRIC judges planar or rotation-only, or that fails, fails
   the triplet with the decision and its GRIC scores.
2. **Tracks.** Keypoints of ``a`` matched in both pairs (inliers, one to one) are the
   *common points*; the pair ``b-c``, when given, confirms or contradicts them and completes
   points matched in one of the pairs only (:func:`sfm.orientation.tracks.triplet_tracks`).
3. **Relative scale** (:func:`estimate_scale`). Each pair's common points are triangulated
   separately in ``a``'s frame with unit baselines; each point gives the length of the
   baseline ``a-c`` in units of ``a-b`` as the ratio of its distances from ``a``'s centre,
   ``|X_ab| / |X_ac|``. The ratios are combined in the log domain, each weighted by its
   precision: a distance triangulated under the angle ``alpha`` has a relative standard
   deviation of about ``sigma_ray / sin(alpha)`` (``sigma_ray`` the angular noise of a ray),
   so ``log ratio`` has the variance ``sigma_ray^2 (1 / sin^2 alpha_ab + 1 / sin^2 alpha_ac)``.
   The weighted median starts it; ratios whose normalized residual exceeds
   ``scale_outlier_sigmas`` robust standard deviations (MAD of the normalized residuals) are
   outliers; the weighted mean of the others is the estimate, with its standard error. Under
   forward motion most common points are seen under small angles: they count, with their small
   weights, instead of being left out (only points under less than ``scale_min_angle_deg`` in
   either pair, whose distances are essentially unknown, are).
4. **Three-ray check.** Every three-view point is intersected from its three rays
   (:func:`sfm.geometry.triangulation.triangulate_multiview`) and rejected when the
   intersection is not valid (behind a camera, degenerate), when its largest reprojection
   error exceeds ``max_reproj_px`` or its triangulation angle is below ``min_angle_deg``
   (independent of the scale estimate's ``scale_min_angle_deg``).
5. **Bundle adjustment.** Robust sparse bundle adjustment of the three poses and the points
   (:func:`sfm.orientation.block.adjust_block`; the keypoints' covariances, e.g. from LSM,
   as weights).

**Chained fallback** (``chain_fallback``). Under wide baselines the pair ``(a, c)`` is the first
to fail (on the Middlebury rings, 23 degrees between neighbours, most pairs ``(i, i+2)`` do not
orient). Camera ``c`` then comes from the pair ``(b, c)`` chained to ``(a, b)``: the same steps
rooted at ``b``. Its common points are keypoints of ``b`` matched in both pairs; but ``b`` is the
second image of ``(a, b)`` (LSM positions) and the first of ``(b, c)`` (Förstner points), the two
pairs select their points independently, and under such baselines the LSM position of a corner
lies up to 1-2 px from the Förstner point of the same corner, so only a few percent of the
matches share a keypoint of ``b``. Mutual nearest keypoints within ``chain_tolerance_px`` are
therefore joined (:func:`snap_keypoints`; on the temple ring this doubles the common points).
Where the pair ``(a, b)`` was also matched the other way round (``b`` as image 1, see
:func:`sfm.orientation.inputs.from_pair_matches`), its Förstner points of ``b`` are keypoints
of both pairs (:func:`sfm.reconstruct.reverse_pairs`; on the rings two to three times the
common points of the snapping alone).
Where ``(a, c)`` has no pose at all, ``chain_min_points`` common points suffice (they only carry
the scale of ``b-c``), and the chained triplet (with ``two_view_points="all"`` every triplet)
keeps the points of its pairs ``(a, b)`` and ``(b, c)`` seen in two images as well: they hold its
relative orientations in the bundle adjustment, and its links to the neighbouring triplets find
their common points among them.

Gauge of the result: world = camera frame of ``a``, unit = distance between the centres of
``a`` and ``b`` (1 before and after the bundle adjustment; see :mod:`sfm.orientation.block`).

Triplets are independent: :func:`orient_triplets` runs them through any
:class:`concurrent.futures.Executor`, each with its own generator seeded from the base seed
and its images, so that the results do not depend on the executor or the number of workers.
"""

from __future__ import annotations

import time
from concurrent.futures import Executor
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3
from sfm.geometry.triangulation import triangulate_multiview, triangulate_two_view
from sfm.geometry.two_view import TwoViewOptions, TwoViewResult, estimate_two_view
from sfm.orientation.block import AdjustOptions, Block, adjust_block, blas_limit, make_block
from sfm.orientation.inputs import Keypoints, PairCorrespondences, SequenceMatches
from sfm.orientation.linking import LINK_ROBUST_TOLERANCE
from sfm.orientation.tracks import one_to_one, triplet_tracks
from sfm.validation import check_fields_at_least, positive

#: Which triplets keep their two-view points (:attr:`TripletOptions.two_view_points`).
TWO_VIEW_POINTS = ("none", "chained", "all")
#: Consistency factor of the median absolute deviation for a Gaussian.
_MAD_SCALE = 1.4826


@dataclass(frozen=True)
class TripletOptions:
    """Options of :func:`orient_triplet` and :func:`orient_pair`.

    Attributes
    ----------
    two_view : relative orientation of each pair (``max_error_px`` should be about 3 times the
        noise of the matches; the default 1 px suits LSM matches)
    min_common_points : fewer common points (keypoints of ``a`` matched in both pairs) with a
        usable scale ratio (the inliers of the scale estimate) than this fail the triplet
    scale_min_angle_deg : a common point counts in the scale estimate when it is triangulated
        under at least this angle in both pairs, degrees (its weight falls with the angle)
    scale_outlier_sigmas : ratios farther than this many robust standard deviations (of the
        precision-normalized residuals) from the weighted median are outliers of the scale
    max_reproj_px : the three-ray check rejects a point whose largest reprojection error
        exceeds this, pixels (also the two-view check of :func:`orient_pair`)
    min_angle_deg : ... or whose triangulation angle is below this, degrees
    min_points : fewer points than this after the check or after the bundle adjustment fail it
    adjust : the robust bundle adjustment; its robust rounds stop at the links' looser function
        tolerance (:data:`sfm.orientation.linking.LINK_ROBUST_TOLERANCE`; they only decide the
        outliers, the last round of least squares keeps the solver's): on lund_door's ten
        triplets 6.7 s of CPU instead of 18.3 s, the triplets' camera centres within 4e-4 of
        their baseline of those at the strict tolerance
    chain_fallback : where the pair (a, c) has no pose or gives no consistent triplet, orient
        camera c from the pair (b, c) chained to (a, b) instead (wide baselines, where the pair
        of every second image is the first to fail)
    chain_tolerance_px : in a chained triplet, a keypoint of b matched in (a, b) (where b is the
        second image, an LSM position) and one matched in (b, c) (a Förstner point of b) are one
        point when they are mutual nearest neighbours within this distance, pixels (0: only
        identical keypoints): the two pairs select their points independently, and under a wide
        baseline the LSM position of a corner lies up to 1-2 px from the Förstner point of the
        same corner, so that few keypoints are identical (see :func:`snap_keypoints`)
    chain_min_points : a chained triplet whose pair (a, c) has no pose at all (the wide-baseline
        case the fallback is for) needs this many common points with a usable scale ratio and this
        many points after the three-ray check and the bundle adjustment (instead of
        ``min_common_points`` and ``min_points``): both of its pairs are oriented on their own
        (by at least 20 inliers each in :mod:`matching.pairs`), its three-view points only carry
        the scale of b-c and check it. Where (a, c) has a pose but gives no consistent triplet,
        the chained one needs as many points as any triplet
    two_view_points : which triplets also keep the points of their pairs (a, b) and (b, c) seen
        in two of their images (triangulated and checked as in the three-ray check): ``"all"``,
        ``"chained"`` (only those of the chained fallback) or ``"none"`` (three-view points only,
        Mayer). They hold the relative orientations in the bundle adjustment, and the links to the
        neighbouring triplets find their common points among them (the pair (b, c) is in the next
        triplet too), where the few three-view points of a weakly textured or wide-baseline
        triplet would rarely be common
    seed : base seed; triplet ``(a, b, c)`` draws from ``default_rng([seed, a, b, c])``
    blas_threads : BLAS threads during :func:`orient_triplets` (None: leave as they are)
    """

    two_view: TwoViewOptions = field(default_factory=TwoViewOptions)
    min_common_points: int = 20
    scale_min_angle_deg: float = 0.1
    scale_outlier_sigmas: float = 3.0
    max_reproj_px: float = 3.0
    min_angle_deg: float = 1.0
    min_points: int = 20
    adjust: AdjustOptions = field(default_factory=lambda: AdjustOptions(robust_function_tolerance=LINK_ROBUST_TOLERANCE))
    chain_fallback: bool = True
    chain_tolerance_px: float = 1.5
    chain_min_points: int = 10
    two_view_points: str = "chained"
    seed: int = 0
    blas_threads: int | None = 1

    def __post_init__(self) -> None:
        if not isinstance(self.two_view, TwoViewOptions):
            raise ValueError(f"two_view: expected TwoViewOptions, got {type(self.two_view).__name__}")
        if not isinstance(self.adjust, AdjustOptions):
            raise ValueError(f"adjust: expected AdjustOptions, got {type(self.adjust).__name__}")
        check_fields_at_least(self, 1, "min_common_points", "min_points", "chain_min_points")
        check_fields_at_least(self, 0, "chain_tolerance_px")
        check_fields_at_least(self, 0, "seed", "min_angle_deg", "scale_min_angle_deg")
        positive("max_reproj_px", self.max_reproj_px)
        positive("scale_outlier_sigmas", self.scale_outlier_sigmas)
        if not isinstance(self.chain_fallback, bool):
            raise ValueError(f"chain_fallback: expected a bool, got {self.chain_fallback!r}")
        if self.two_view_points not in TWO_VIEW_POINTS:
            raise ValueError(f"two_view_points: must be one of {TWO_VIEW_POINTS}, got {self.two_view_points!r}")


@dataclass(frozen=True, eq=False)
class TripletInput:
    """Everything one triplet ``a < b < c`` needs (picklable, for process pools).

    Attributes
    ----------
    images : (a, b, c) global image indices
    cameras : their cameras
    keypoints : their keypoint tables
    pair_ab, pair_ac : the correspondences of (a, b) and (a, c), or None when not matched
    pair_bc : the correspondences of (b, c), or None
    """

    images: tuple[int, int, int]
    cameras: tuple[Camera, Camera, Camera]
    keypoints: tuple[Keypoints, Keypoints, Keypoints]
    pair_ab: PairCorrespondences | None
    pair_ac: PairCorrespondences | None
    pair_bc: PairCorrespondences | None = None

    def __post_init__(self) -> None:
        images = tuple(int(v) for v in self.images)
        if len(images) != 3 or not images[0] < images[1] < images[2]:
            raise ValueError(f"images: expected three increasing indices (a, b, c), got {self.images!r}")
        if len(self.cameras) != 3 or not all(isinstance(c, Camera) for c in self.cameras):
            raise ValueError("cameras: expected three Camera objects")
        if len(self.keypoints) != 3 or not all(isinstance(k, Keypoints) for k in self.keypoints):
            raise ValueError("keypoints: expected three Keypoints tables")
        a, b, c = images
        for name, expected in (("pair_ab", (a, b)), ("pair_ac", (a, c)), ("pair_bc", (b, c))):
            pair = getattr(self, name)
            if pair is not None and (not isinstance(pair, PairCorrespondences) or pair.images != expected):
                raise ValueError(f"{name}: expected the PairCorrespondences of images {expected} or None")
        object.__setattr__(self, "images", images)
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "keypoints", tuple(self.keypoints))


@dataclass(frozen=True, eq=False)
class TripletModel:
    """The outcome of :func:`orient_triplet` (or :func:`orient_pair`, with two images).

    Attributes
    ----------
    images : the global images, (a, b, c) or (a, b)
    success : the triplet was oriented
    reason : why it failed ("" on success)
    block : the oriented :class:`~sfm.orientation.block.Block` (poses, points with their
        observations, sigma0, covariances on request), None on failure
    baseline_ratio : length of the baseline a-c in units of a-b from the precision-weighted
        distance ratios (:func:`estimate_scale`, before the bundle adjustment); NaN when not estimated
    report : JSON-ready record of every decision: both pairs' two-view reports (GRIC scores),
        the track counts, the scale-ratio statistics, the points rejected by the three-ray
        check and why, the bundle adjustment (iterations, sigma0, outliers removed) and timings
    """

    images: tuple[int, ...]
    success: bool
    reason: str
    block: Block | None
    baseline_ratio: float
    report: dict


def triplet_inputs(matches: SequenceMatches) -> list[TripletInput]:
    """The triplets ``(i, i+1, i+2)`` of an ordered sequence, in order."""
    if not isinstance(matches, SequenceMatches):
        raise ValueError(f"matches: expected SequenceMatches, got {type(matches).__name__}")
    out = []
    for i in range(matches.n_images - 2):
        idx = (i, i + 1, i + 2)
        out.append(TripletInput(idx, tuple(matches.cameras[v] for v in idx), tuple(matches.keypoints[v] for v in idx),
                                matches.pair(i, i + 1), matches.pair(i, i + 2), matches.pair(i + 1, i + 2)))
    return out


def triplet_rng(seed: int, images: Sequence[int]) -> np.random.Generator:
    """The generator of the model of ``images``: seeded by the base seed and the images only."""
    return np.random.default_rng([int(seed), *(int(v) for v in images)])


# ----------------------------------------------------------------------------- pieces


@dataclass(frozen=True)
class _Oriented:
    """A pair's relative pose, its one-to-one inlier keypoint pairs (M, 2) and its report."""

    pose: Rigid3 | None
    keypoints: np.ndarray
    report: dict
    reason: str = ""


def _orient_pair(pair: PairCorrespondences | None, cam_i: Camera, cam_j: Camera, options: TripletOptions,
                 rng: np.random.Generator) -> _Oriented:
    """Relative orientation of one pair (given or estimated) and its inlier keypoint pairs."""
    if pair is None:
        return _Oriented(None, np.zeros((0, 2), np.int64), {}, "no correspondences given")
    tv: TwoViewResult | None = pair.two_view
    report: dict = {"correspondences": len(pair), "given": tv is not None}
    if tv is None:
        needed = max(5, options.two_view.min_inliers)
        if len(pair) < needed:
            return _Oriented(None, np.zeros((0, 2), np.int64), report, f"{len(pair)} correspondences, need {needed}")
        tv = estimate_two_view(pair.x_i, pair.x_j, cam_i, cam_j, options.two_view, rng)
    report["two_view"] = tv.report()
    if tv.decision != "essential" or tv.cam2_from_cam1 is None:
        scores = ", ".join(f"{k} {v:.1f}" for k, v in tv.gric.items())
        return _Oriented(None, np.zeros((0, 2), np.int64), report,
                         f"{tv.decision}: {tv.message}" + (f" (GRIC {scores})" if scores else ""))
    inliers = tv.inlier_mask if len(tv.inlier_mask) == len(pair) else np.ones(len(pair), bool)
    k = np.stack([pair.k_i[inliers], pair.k_j[inliers]], axis=1)
    unique = one_to_one(k[:, 0], k[:, 1])
    report.update(inliers=int(inliers.sum()), ambiguous=int((~unique).sum()))
    return _Oriented(tv.cam2_from_cam1, k[unique], report)


def _normalized(camera: Camera, keypoints: Keypoints, ids: np.ndarray) -> np.ndarray:
    """(M, 2) normalized coordinates of keypoints ``ids`` (NaN rows where they cannot be undistorted)."""
    if len(ids) == 0:
        return np.zeros((0, 2))
    return camera.cam_from_img(keypoints.xy[ids])


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """The weighted median of ``values (N,)`` with positive ``weights (N,)`` (lower one on a tie)."""
    order = np.argsort(values, kind="stable")
    cum = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cum, 0.5 * cum[-1])])


@dataclass(frozen=True)
class ScaleEstimate:
    """The relative scale of a triplet from its common points (:func:`estimate_scale`).

    Attributes
    ----------
    ratio : length of the baseline a-c in units of a-b (NaN when not estimated)
    usable : (M,) the point's two triangulations are valid, under angles of at least the gate
    inlier : (M,) usable and consistent with the estimate (the points the estimate is made of)
    point_ratio : (M,) each point's ratio ``|X_ab| / |X_ac|`` (NaN where not usable)
    report : JSON-ready: counts, the estimate and its relative standard error (from the scatter
        of the points, given the two relative orientations, whose own errors come on top), the
        unweighted median of the usable ratios, the robust spread of the normalized residuals
        (the angular noise of a ray, radians), quantiles of the ratios and the median angles
    """

    ratio: float
    usable: np.ndarray
    inlier: np.ndarray
    point_ratio: np.ndarray
    report: dict


def estimate_scale(xa: np.ndarray, xb: np.ndarray, xc: np.ndarray, b_from_a: Rigid3, c_from_a: Rigid3,
                   min_angle_deg: float = 0.1, outlier_sigmas: float = 3.0) -> ScaleEstimate:
    """The length of the baseline a-c in units of a-b, from common points weighted by their precision.

    Parameters
    ----------
    xa, xb, xc : (M, 2) normalized coordinates of the common points in a, b, c
    b_from_a, c_from_a : unit-baseline relative poses
    min_angle_deg : points triangulated under a smaller angle in either pair are not used
    outlier_sigmas : outlier threshold on the normalized residuals, robust standard deviations

    Returns
    -------
    ScaleEstimate (see the module docstring for the estimator). The log ratio of point ``i``
    has the standard deviation ``sigma_ray * sqrt(1 / sin^2 alpha_ab + 1 / sin^2 alpha_ac)``;
    ``sigma_ray`` is estimated as the MAD of ``(log ratio - weighted median) / sqrt(...)``.
    """
    m = len(xa)
    finite = np.isfinite(xa).all(axis=1) & np.isfinite(xb).all(axis=1) & np.isfinite(xc).all(axis=1)
    point_ratio = np.full(m, np.nan)
    usable = np.zeros(m, bool)
    inlier = np.zeros(m, bool)
    report: dict = {"common": int(m), "usable": 0, "inliers": 0}
    if not finite.any():
        return ScaleEstimate(float("nan"), usable, inlier, point_ratio, report)
    idx = np.flatnonzero(finite)
    t_ab = triangulate_two_view(xa[idx], xb[idx], b_from_a)
    t_ac = triangulate_two_view(xa[idx], xc[idx], c_from_a)
    ok = t_ab.valid & t_ac.valid & (t_ab.angle_deg >= min_angle_deg) & (t_ac.angle_deg >= min_angle_deg)
    ok &= (t_ab.angle_deg > 0) & (t_ac.angle_deg > 0)
    idx = idx[ok]
    if len(idx) == 0:
        return ScaleEstimate(float("nan"), usable, inlier, point_ratio, report)
    d_ab = np.linalg.norm(t_ab.points[ok], axis=1)
    d_ac = np.linalg.norm(t_ac.points[ok], axis=1)
    usable[idx] = True
    point_ratio[idx] = d_ab / d_ac
    log_ratio = np.log(d_ab / d_ac)
    # relative variance of each log ratio in units of the (unknown) angular noise of a ray
    var = 1.0 / np.sin(np.radians(t_ab.angle_deg[ok])) ** 2 + 1.0 / np.sin(np.radians(t_ac.angle_deg[ok])) ** 2
    w = 1.0 / var
    start = _weighted_median(log_ratio, w)
    normalized = (log_ratio - start) * np.sqrt(w)
    sigma_ray = _MAD_SCALE * float(np.median(np.abs(normalized)))
    good = np.abs(normalized) <= outlier_sigmas * max(sigma_ray, 1e-12)
    estimate = float(np.sum(w[good] * log_ratio[good]) / np.sum(w[good]))
    # the noise again from the inliers about the estimate (the standard error's scale)
    resid = (log_ratio[good] - estimate) * np.sqrt(w[good])
    dof = max(int(good.sum()) - 1, 1)
    sigma_in = float(np.sqrt(np.sum(resid ** 2) / dof))
    inlier[idx[good]] = True
    ratio = float(np.exp(estimate))
    usable_ratios = d_ab / d_ac
    report.update(usable=int(len(idx)), inliers=int(good.sum()), estimate=ratio,
                  relative_std=float(sigma_in / np.sqrt(np.sum(w[good]))),
                  median=float(np.median(usable_ratios)), ray_noise_rad=sigma_ray,
                  q10=float(np.quantile(usable_ratios, 0.1)), q90=float(np.quantile(usable_ratios, 0.9)),
                  angle_ab_median_deg=float(np.median(t_ab.angle_deg[ok])),
                  angle_ac_median_deg=float(np.median(t_ac.angle_deg[ok])))
    return ScaleEstimate(ratio, usable, inlier, point_ratio, report)


def three_ray_check(xn: np.ndarray, poses: Sequence[Rigid3], cameras: Sequence[Camera], max_reproj_px: float,
                    min_angle_deg: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """Intersect the rays of points seen in every view and check the intersections.

    Parameters
    ----------
    xn : (T, V, 2) normalized coordinates of T points in all V views (NaN rows: not usable)
    poses : V poses ``cam_from_world``
    cameras : V cameras (for the reprojection error in pixels)
    max_reproj_px : largest accepted reprojection error in any view, pixels
    min_angle_deg : smallest accepted triangulation angle, degrees

    Returns
    -------
    points : (T, 3) intersections (NaN where not computed)
    accepted : (T,) bool
    rejected : {"not_valid", "reprojection", "angle"} counts; the first failed test counts
    """
    n = len(xn)
    points = np.full((n, 3), np.nan)
    finite = np.isfinite(xn).all(axis=(1, 2))
    valid = np.zeros(n, bool)
    reproj = np.full(n, np.inf)
    angle = np.zeros(n)
    if finite.any():
        tri = triangulate_multiview(xn[finite], np.ones(xn[finite].shape[:2], bool), list(poses),
                                    min_views=xn.shape[1], cameras=list(cameras))
        points[finite] = tri.points
        valid[finite] = tri.valid
        reproj[finite] = np.where(tri.valid, np.nanmax(np.where(tri.valid[:, None], tri.reproj_error_px, 0.0), axis=1),
                                  np.inf)
        angle[finite] = tri.angle_deg
    not_valid = ~valid
    bad_reproj = valid & (reproj > max_reproj_px)
    bad_angle = valid & ~bad_reproj & (angle < min_angle_deg)
    accepted = valid & ~bad_reproj & ~bad_angle
    return points, accepted, {"not_valid": int(not_valid.sum()), "reprojection": int(bad_reproj.sum()),
                              "angle": int(bad_angle.sum())}


def _observation_arrays(images: Sequence[int], keypoints: Sequence[Keypoints], tracks: np.ndarray):
    """Observations of points ``tracks (T, V)`` (keypoint ids per view): point, image, keypoint, pixel, cov."""
    t, v = tracks.shape
    point = np.repeat(np.arange(t), v)
    view = np.tile(np.arange(v), t)
    keypoint = tracks.reshape(-1)
    pixel = np.zeros((t * v, 2))
    has_cov = any(k.cov is not None for k in keypoints)
    cov = np.full((t * v, 2, 2), np.nan) if has_cov else None
    for k in range(v):
        sel = view == k
        pixel[sel] = keypoints[k].xy[keypoint[sel]]
        if has_cov and keypoints[k].cov is not None:
            cov[sel] = keypoints[k].cov[keypoint[sel]]
    return point, np.asarray(images, np.int64)[view], keypoint, pixel, cov


def _with_two_view_points(triplet: TripletInput, poses: Sequence[Rigid3], tracks: np.ndarray, points: np.ndarray,
                          obs: tuple, *pairs: tuple, options: TripletOptions) -> tuple[np.ndarray, tuple, dict]:
    """The points and observations of a triplet's three-view ``tracks (T, 3)`` with the two-view
    points of ``pairs`` added: each ``((u, v), keys (M, 2))`` gives the inlier keypoint pairs of
    views ``u, v``; those of keypoints not in any track yet are triangulated from their two rays
    and checked as in :func:`three_ray_check`. Returns points, observation arrays and counts."""
    used = [set(tracks[:, k].tolist()) for k in range(3)]
    all_points, parts, counts = [points], [obs], {}
    offset = len(points)
    for (u, v), keys in pairs:
        keys = np.asarray(keys, np.int64).reshape(-1, 2)
        fresh = np.array([ka not in used[u] and kb not in used[v] for ka, kb in keys], bool) if len(keys) else \
            np.zeros(0, bool)
        keys = keys[fresh]
        xn = np.stack([_normalized(triplet.cameras[u], triplet.keypoints[u], keys[:, 0]),
                       _normalized(triplet.cameras[v], triplet.keypoints[v], keys[:, 1])], axis=1).reshape(-1, 2, 2)
        pts, ok, _ = three_ray_check(xn, (poses[u], poses[v]), (triplet.cameras[u], triplet.cameras[v]),
                                     options.max_reproj_px, options.min_angle_deg)
        keys = keys[ok]
        counts[f"{triplet.images[u]}-{triplet.images[v]}"] = {"candidates": int(len(ok)), "accepted": int(ok.sum())}
        if not len(keys):
            continue
        used[u].update(keys[:, 0].tolist())
        used[v].update(keys[:, 1].tolist())
        point, image, keypoint, pixel, cov = _observation_arrays((triplet.images[u], triplet.images[v]),
                                                                 (triplet.keypoints[u], triplet.keypoints[v]), keys)
        if obs[4] is not None and cov is None:
            cov = np.full((len(point), 2, 2), np.nan)
        parts.append((point + offset, image, keypoint, pixel, cov))
        all_points.append(pts[ok])
        offset += len(keys)
    has_cov = any(p[4] is not None for p in parts)
    merged = tuple(np.concatenate([p[k] for p in parts]) for k in range(4))
    cov = (np.concatenate([p[4] if p[4] is not None else np.full((len(p[0]), 2, 2), np.nan) for p in parts])
           if has_cov else None)
    return np.vstack(all_points), (*merged, cov), counts


def _failed(images, reason: str, report: dict, t0: float, ratio: float = float("nan")) -> TripletModel:
    report.update(success=False, reason=reason, seconds=round(time.perf_counter() - t0, 4))
    return TripletModel(tuple(images), False, reason, None, ratio, report)


# ----------------------------------------------------------------------------- triplet


def orient_triplet(triplet: TripletInput, options: TripletOptions | None = None,
                   rng: np.random.Generator | None = None) -> TripletModel:
    """Orient one calibrated triplet (see the module docstring).

    Parameters
    ----------
    triplet : the triplet's cameras, keypoints and pair correspondences
    options : :class:`TripletOptions`
    rng : generator of the RANSACs (default :func:`triplet_rng` of ``options.seed``)

    Returns
    -------
    TripletModel; a triplet that cannot be oriented has ``success`` False and the reason
    (a pair planar or rotation-only by GRIC, too few common points, too few points after
    the three-ray check, a failed bundle adjustment), never an exception.
    """
    options = TripletOptions() if options is None else options
    if not isinstance(triplet, TripletInput):
        raise ValueError(f"triplet: expected TripletInput, got {type(triplet).__name__}")
    rng = triplet_rng(options.seed, triplet.images) if rng is None else rng
    t0 = time.perf_counter()
    a, b, c = triplet.images
    cam_a, cam_b, cam_c = triplet.cameras
    kp_a, kp_b, kp_c = triplet.keypoints
    report: dict = {"images": [a, b, c]}

    ab = _orient_pair(triplet.pair_ab, cam_a, cam_b, options, rng)
    report["pair_ab"] = ab.report
    if ab.pose is None:
        return _failed(triplet.images, f"pair ({a}, {b}): {ab.reason}", report, t0)
    ac = _orient_pair(triplet.pair_ac, cam_a, cam_c, options, rng)
    report["pair_ac"] = ac.report
    report["seconds_two_view"] = round(time.perf_counter() - t0, 4)

    # Camera 3 from the pair (a, c) as Mayer does; where that pair has no pose or gives no
    # consistent triplet, from the pair (b, c) chained to (a, b): the same construction rooted
    # at camera b (pairs b-a and b-c, the scale of b-c from the common points). The reason
    # reported is that of the first attempt that failed.
    reasons = [] if ac.pose is not None else [f"pair ({a}, {c}): {ac.reason}"]
    model = None
    if ac.pose is not None:
        model = _solve_triplet(triplet, ab, ac.keypoints, ac.pose, _one_to_one_keys(triplet.pair_bc), "ac", options,
                               report, t0)
        if model.success:
            return model
        report["failed_via_ac"] = model.reason
        reasons.append(model.reason)
    if options.chain_fallback and triplet.pair_bc is not None:
        bc = _orient_pair(triplet.pair_bc, cam_b, cam_c, options, rng)
        report["pair_bc"] = bc.report
        if bc.pose is None:
            reasons.append(f"pair ({b}, {c}): {bc.reason}")
        else:
            model = _solve_triplet(triplet, ab, bc.keypoints, bc.pose, _one_to_one_keys(triplet.pair_ac), "bc",
                                   options, report, t0, relaxed=ac.pose is None)
            if model.success:
                return model
            report["failed_via_bc"] = model.reason
            reasons.append(model.reason)
    return _failed(triplet.images, reasons[0], report, t0, float("nan") if model is None else model.baseline_ratio)


def mutual_nearest(p: np.ndarray, q: np.ndarray, tolerance_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of pixels ``p (M, 2)``, ``q (F, 2)`` (finite) that are each other's nearest neighbour and
    at most ``tolerance_px`` apart: indices into ``p`` and into ``q`` (one to one; none when either is
    empty or the tolerance is not positive)."""
    none = np.zeros(0, np.intp)
    if tolerance_px <= 0 or len(p) == 0 or len(q) == 0:
        return none, none.copy()
    d_p, nn_p = cKDTree(q).query(p)  # p -> nearest q
    _, nn_q = cKDTree(p).query(q)  # q -> nearest p
    ip = np.flatnonzero((nn_q[nn_p] == np.arange(len(p))) & (d_p <= tolerance_px))
    return ip, nn_p[ip]


def snap_keypoints(moving: np.ndarray, fixed: np.ndarray, xy: np.ndarray,
                   tolerance_px: float) -> tuple[np.ndarray, int]:
    """Keypoints ``moving (M,)`` of one image replaced by keypoints of ``fixed (F,)`` of the same image
    where the two are mutual nearest neighbours (by their pixels ``xy (K, 2)``) within
    ``tolerance_px``; one to one. Returns the new ids (M,) and how many changed."""
    moving = np.asarray(moving, np.int64)
    fixed = np.unique(np.asarray(fixed, np.int64))
    if len(moving) == 0 or len(fixed) == 0:
        return moving.copy(), 0
    pm, pf = xy[moving], xy[fixed]
    mi, fi = np.flatnonzero(np.isfinite(pm).all(axis=1)), np.flatnonzero(np.isfinite(pf).all(axis=1))
    im, jf = mutual_nearest(pm[mi], pf[fi], tolerance_px)
    out = moving.copy()
    out[mi[im]] = fixed[fi[jf]]
    return out, int((out != moving).sum())


def _one_to_one_keys(pair: PairCorrespondences | None) -> np.ndarray | None:
    """The (M, 2) keypoint pairs of ``pair`` that are one-to-one (:func:`one_to_one`), or None."""
    if pair is None:
        return None
    keep = one_to_one(pair.k_i, pair.k_j)
    return np.stack([pair.k_i[keep], pair.k_j[keep]], axis=1)


def _solve_triplet(triplet: TripletInput, ab: _Oriented, third_keys: np.ndarray, third_pose: Rigid3,
                   other_keys: np.ndarray | None, via: str, options: TripletOptions, report: dict,
                   t0: float, relaxed: bool = False) -> TripletModel:
    """Tracks, scale, three-ray check and bundle adjustment of a triplet whose camera c comes from
    the pair (a, c) (``via="ac"``: ``third_pose = c_from_a``) or (b, c) (``via="bc"``: ``c_from_b``);
    ``third_keys`` are that pair's inlier keypoint pairs, ``other_keys`` those of the remaining
    pair (the one that confirms or contradicts the tracks), or None; ``relaxed``: the chained
    triplet needs ``chain_min_points`` only (the pair (a, c) has no pose)."""
    a, b, c = triplet.images
    cam_a, cam_b, cam_c = triplet.cameras
    kp_a, kp_b, kp_c = triplet.keypoints
    report["camera_c_from"] = f"pair ({a}, {c})" if via == "ac" else f"pair ({b}, {c}) chained to ({a}, {b})"
    min_common, min_points = options.min_common_points, options.min_points
    if via == "ac":
        tracks = triplet_tracks(ab.keypoints, third_keys, other_keys)
        kp = tracks.keypoints
    else:  # rooted at b: pairs b-a and b-c, confirmed by a-c; columns back to (a, b, c)
        if relaxed:
            min_common = min_points = min(options.chain_min_points, options.min_common_points, options.min_points)
        b_keys, snapped = snap_keypoints(ab.keypoints[:, 1], third_keys[:, 0], kp_b.xy, options.chain_tolerance_px)
        tracks = triplet_tracks(np.stack([b_keys, ab.keypoints[:, 0]], axis=1), third_keys, other_keys)
        kp = tracks.keypoints[:, [1, 0, 2]]
        report["snapped_keypoints_b"] = snapped
    report["tracks"] = tracks.counts

    t1 = time.perf_counter()
    xn = np.stack([_normalized(cam_a, kp_a, kp[:, 0]), _normalized(cam_b, kp_b, kp[:, 1]),
                   _normalized(cam_c, kp_c, kp[:, 2])], axis=1).reshape(-1, 3, 2)
    d = tracks.direct
    if via == "ac":
        scale = estimate_scale(xn[d, 0], xn[d, 1], xn[d, 2], ab.pose, third_pose,
                               options.scale_min_angle_deg, options.scale_outlier_sigmas)
    else:
        scale = estimate_scale(xn[d, 1], xn[d, 0], xn[d, 2], ab.pose.inverse(), third_pose,
                               options.scale_min_angle_deg, options.scale_outlier_sigmas)
    report["baseline_ratio"] = scale.report
    if scale.inlier.sum() < min_common:
        counts = tracks.counts
        first = a if via == "ac" else b
        return _failed(triplet.images, f"too few common points: {int(scale.inlier.sum())} with a usable scale ratio "
                                       f"({counts['direct']} matched in both pairs of image {first}, "
                                       f"{counts['conflicts']} of them contradicted by the third pair, "
                                       f"{int(scale.usable.sum())} triangulated "
                                       f"under at least {options.scale_min_angle_deg} deg in both), "
                                       f"need {min_common}", report, t0)
    s = scale.ratio
    scaled = Rigid3(third_pose.rotation, s * third_pose.translation)
    c_from_a = scaled if via == "ac" else scaled * ab.pose
    poses = (Rigid3.identity(), ab.pose, c_from_a)
    if via == "bc":  # the ratio estimated is b-c over a-b; report a-c over a-b
        s = float(np.linalg.norm(c_from_a.center) / np.linalg.norm(ab.pose.center))
    report["seconds_scale"] = round(time.perf_counter() - t1, 4)

    t1 = time.perf_counter()
    points, accepted, rejected = three_ray_check(xn, poses, triplet.cameras, options.max_reproj_px,
                                                 options.min_angle_deg)
    report["three_ray_check"] = {"checked": len(kp), "accepted": int(accepted.sum()), "rejected": rejected}
    report["seconds_three_ray_check"] = round(time.perf_counter() - t1, 4)
    if accepted.sum() < min_points:
        return _failed(triplet.images, f"too few points after the three-ray check: {int(accepted.sum())} of "
                                       f"{len(kp)}, need {min_points}", report, t0, s)

    obs = _observation_arrays(triplet.images, triplet.keypoints, kp[accepted])
    points = points[accepted]
    if options.two_view_points == "all" or (via == "bc" and options.two_view_points == "chained"):
        if via == "bc":  # pairs (a, b), its b snapped, and (b, c)
            pairs = [((0, 1), np.stack([ab.keypoints[:, 0], b_keys], axis=1)), ((1, 2), third_keys)]
        else:  # pairs (a, b) and, when given, (b, c)
            pairs = [((0, 1), ab.keypoints)] + ([((1, 2), other_keys)] if other_keys is not None else [])
        points, obs, added = _with_two_view_points(triplet, poses, kp[accepted], points, obs, *pairs, options=options)
        report["two_view_points"] = added
    block = make_block(triplet.images, triplet.cameras, poses, points, *obs)
    adjusted = adjust_block(block, options.adjust)
    report["bundle"] = adjusted.report
    if not adjusted.success:
        return _failed(triplet.images, adjusted.reason, report, t0, s)
    if adjusted.block.n_points < min_points:
        return _failed(triplet.images, f"too few points after the bundle adjustment: {adjusted.block.n_points}, "
                                       f"need {min_points}", report, t0, s)
    centers = adjusted.block.centers()
    report["baseline_ratio_adjusted"] = float(np.linalg.norm(centers[2] - centers[0])
                                              / np.linalg.norm(centers[1] - centers[0]))
    report.update(success=True, reason="", points=adjusted.block.n_points, sigma0=adjusted.block.sigma0,
                  seconds=round(time.perf_counter() - t0, 4))
    final = replace(adjusted.block, report={"kind": "triplet", "triplet": report})
    return TripletModel(triplet.images, True, "", final, s, report)


def _orient_triplet_task(triplet: TripletInput, options: TripletOptions) -> TripletModel:
    """One triplet in a worker (a top-level function, so that process pools can pickle it)."""
    with blas_limit(options.blas_threads):
        return orient_triplet(triplet, options)


def orient_triplets(triplets: Sequence[TripletInput], options: TripletOptions | None = None,
                    executor: Executor | None = None) -> list[TripletModel]:
    """Orient independent triplets, serially or through an executor.

    Parameters
    ----------
    triplets : the triplets
    options : :class:`TripletOptions`
    executor : a :class:`concurrent.futures.ThreadPoolExecutor` or ``ProcessPoolExecutor``
        (None: serially in this thread)

    Returns
    -------
    The models in the order of ``triplets``; each triplet's generator is seeded from
    ``options.seed`` and its images only, so the result is the same bit for bit for any
    executor and number of workers.
    """
    options = TripletOptions() if options is None else options
    triplets = list(triplets)
    for k, t in enumerate(triplets):
        if not isinstance(t, TripletInput):
            raise ValueError(f"triplets: entry {k} is not a TripletInput, got {type(t).__name__}")
    with blas_limit(options.blas_threads):
        if executor is None:
            return [orient_triplet(t, options) for t in triplets]
        return list(executor.map(_orient_triplet_task, triplets, [options] * len(triplets)))


# ----------------------------------------------------------------------------- pair


def orient_pair(pair: PairCorrespondences, cameras: Sequence[Camera], keypoints: Sequence[Keypoints],
                options: TripletOptions | None = None, rng: np.random.Generator | None = None) -> TripletModel:
    """A two-view model of a pair alone (a sequence of two images).

    The pair is oriented as in a triplet, its inliers triangulated from their two rays and
    checked (valid, reprojection error at most ``max_reproj_px``, angle at least
    ``min_angle_deg``), then bundle adjusted.

    Parameters
    ----------
    pair : the correspondences of images ``i < j``
    cameras, keypoints : of images ``i`` and ``j``
    options : :class:`TripletOptions`
    rng : generator of the RANSAC (default :func:`triplet_rng` of ``options.seed``)

    Returns
    -------
    TripletModel with two images (``baseline_ratio`` NaN).
    """
    options = TripletOptions() if options is None else options
    if not isinstance(pair, PairCorrespondences):
        raise ValueError(f"pair: expected PairCorrespondences, got {type(pair).__name__}")
    if len(cameras) != 2 or len(keypoints) != 2:
        raise ValueError("cameras, keypoints: expected two of each, for images i and j")
    rng = triplet_rng(options.seed, pair.images) if rng is None else rng
    t0 = time.perf_counter()
    report: dict = {"images": list(pair.images)}
    oriented = _orient_pair(pair, cameras[0], cameras[1], options, rng)
    report["pair"] = oriented.report
    if oriented.pose is None:
        return _failed(pair.images, f"pair {pair.images}: {oriented.reason}", report, t0)
    kp = oriented.keypoints
    xn = np.stack([_normalized(cameras[0], keypoints[0], kp[:, 0]), _normalized(cameras[1], keypoints[1], kp[:, 1])],
                  axis=1).reshape(-1, 2, 2)
    poses = (Rigid3.identity(), oriented.pose)
    points, accepted, rejected = three_ray_check(xn, poses, cameras, options.max_reproj_px, options.min_angle_deg)
    report["two_ray_check"] = {"checked": len(kp), "accepted": int(accepted.sum()), "rejected": rejected}
    if accepted.sum() < options.min_points:
        return _failed(pair.images, f"too few points after the two-ray check: {int(accepted.sum())}, "
                                    f"need {options.min_points}", report, t0)
    obs = _observation_arrays(pair.images, keypoints, kp[accepted])
    adjusted = adjust_block(make_block(pair.images, tuple(cameras), poses, points[accepted], *obs), options.adjust)
    report["bundle"] = adjusted.report
    if not adjusted.success:
        return _failed(pair.images, adjusted.reason, report, t0)
    report.update(success=True, reason="", points=adjusted.block.n_points, sigma0=adjusted.block.sigma0,
                  seconds=round(time.perf_counter() - t0, 4))
    final = replace(adjusted.block, report={"kind": "pair", "pair": report})
    return TripletModel(pair.images, True, "", final, float("nan"), report)
