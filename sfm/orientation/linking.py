"""Hierarchical linking of oriented blocks over two common images, after Mayer (2008).

Blocks of a sequence that share (at least) two images are linked pairwise: triplets
``(i..i+2)`` and ``(i+1..i+3)`` give a quadruple, quadruples sharing two images give a
sextuple, then ten-tuples, eighteen-tuples... (double the number minus the overlap of two).
:func:`link_blocks` pairs neighbouring blocks level by level, ``(0, 1), (2, 3), ...``, so the
links of one level are independent (and run through an executor when one is given).

One link, :func:`link_two` (block ``B`` into block ``A``'s datum):

1. **Similarity from the common cameras.** Each common camera ``c`` gives the rotation
   ``A_from_B = R_A(c)^T R_B(c)``; their chordal mean is the rotation, the ratio of the
   spreads of the common centres (for two cameras: of their baselines) the scale, the means
   of the centres the translation: two cameras fix all 7 degrees of freedom. The link is
   *inconsistent* when a camera's rotation deviates from the mean by more than
   ``max_rotation_deviation_deg`` or a transformed centre misses by more than
   ``max_center_error`` of the centres' spread.
2. **Common points.** Points of ``A`` and ``B`` observed at the same keypoint of a common
   image (one to one; points that share nodes with several points, or that have different
   keypoints in a common image, are dropped). Their relative misfit
   ``|X_A - S(X_B)| / |X_A - centroid of the common centres|`` must be at most
   ``max_point_error`` and ``point_error_sigmas`` robust standard deviations; on the
   consistent ones the similarity is refined (weighted Umeyama, weights ``1 / distance^2``),
   twice. The refined similarity must stay within the same rotation bound and within
   ``max_scale_deviation`` of the camera-based scale.
3. **Merge.** ``B``'s poses and points are transformed; common points keep ``A``'s
   coordinates and gain ``B``'s observations, ``B``'s other points are added, inconsistent
   common points of ``B`` are dropped; common cameras keep ``A``'s poses.
4. **Bundle adjustment** of the merged block (:func:`sfm.orientation.block.adjust_block`;
   robust rounds to :data:`LINK_ROBUST_TOLERANCE`, then least squares); it fails the link
   when it fails or when its sigma_0 exceeds ``max_sigma0_ratio`` times the larger sigma_0
   of the two blocks.

A failed link is reported with its reason, and the two blocks stay separate: their boundary
is never tried again, and the sequence continues as separate blocks.
"""

from __future__ import annotations

import time
from concurrent.futures import Executor
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from sfm.evaluation import Similarity
from sfm.geometry.rigid import rotation_angle_deg
from sfm.orientation.block import AdjustOptions, Block, adjust_block, blas_limit, in_front, make_block, select_observations
from sfm.orientation.tracks import shared_points
from sfm.validation import as_points, check_fields_at_least, positive, same_length

_MAD_SCALE = 1.4826
#: Rounds of classification and refit of the similarity on the common points.
_REFINE_ROUNDS = 2
#: Common images two blocks need at least.
MIN_COMMON_IMAGES = 2
#: Function tolerance of the robust rounds of the bundle adjustment after a link. A robust
#: loss converges only linearly: at the solver's 1e-8 each of the four robust rounds ran into
#: its limit of 50 solves on real sets (about 205 solves per link), polishing states that only
#: serve to classify the observations; at 1e-4 a link takes 40 to 85 solves and the final
#: models are the same within their precision.
LINK_ROBUST_TOLERANCE = 1e-4


@dataclass(frozen=True)
class LinkOptions:
    """Options of :func:`link_two` and :func:`link_blocks`.

    Attributes
    ----------
    min_common_points : fewer consistent common points than this fail a link
    max_rotation_deviation_deg : largest deviation between the rotations given by the common
        cameras, and between the camera-based and the refined similarity, degrees
    max_center_error : largest misfit of a common camera centre after the camera-based
        similarity, in units of the spread of the common centres (RMS distance from their
        mean: half the baseline for two)
    max_scale_deviation : largest relative change of the scale by the refinement on points
    max_point_error : largest relative misfit of a consistent common point
    point_error_sigmas : ... and at most this many robust standard deviations of the misfits
    max_sigma0_ratio : the merged block's sigma_0 may exceed the larger of the two blocks'
        by at most this factor
    adjust : the bundle adjustment after each link; by default its robust rounds, which only
        decide the outliers, stop at a relative cost decrease of :data:`LINK_ROBUST_TOLERANCE`
        (the last round of least squares keeps the solver's tolerance); an ``AdjustOptions``
        given here keeps its own ``robust_function_tolerance``
    blas_threads : BLAS threads during :func:`link_blocks` (None: leave as they are)
    """

    min_common_points: int = 10
    max_rotation_deviation_deg: float = 2.0
    max_center_error: float = 0.1
    max_scale_deviation: float = 0.1
    max_point_error: float = 0.1
    point_error_sigmas: float = 4.0
    max_sigma0_ratio: float = 2.0
    adjust: AdjustOptions = field(default_factory=lambda: AdjustOptions(robust_function_tolerance=LINK_ROBUST_TOLERANCE))
    blas_threads: int | None = 1

    def __post_init__(self) -> None:
        if not isinstance(self.adjust, AdjustOptions):
            raise ValueError(f"adjust: expected AdjustOptions, got {type(self.adjust).__name__}")
        check_fields_at_least(self, 3, "min_common_points")
        for name in ("max_rotation_deviation_deg", "max_center_error", "max_scale_deviation", "max_point_error",
                     "point_error_sigmas", "max_sigma0_ratio"):
            positive(name, getattr(self, name))


@dataclass(frozen=True, eq=False)
class LinkResult:
    """Outcome of :func:`link_two`: the merged block, or the reason the link failed."""

    success: bool
    reason: str
    block: Block | None
    report: dict


@dataclass(frozen=True, eq=False)
class Linking:
    """Outcome of :func:`link_blocks`.

    Attributes
    ----------
    blocks : the linked blocks, in sequence order (one when every link succeeded)
    links : JSON-ready report of every link tried, level by level, with its reason when it failed
    boundaries : JSON-ready list of the boundaries between consecutive final blocks and why
        they were not linked
    """

    blocks: list[Block]
    links: list[dict]
    boundaries: list[dict]


# ----------------------------------------------------------------------------- similarity


def weighted_similarity(src: np.ndarray, dst: np.ndarray, weights: np.ndarray) -> Similarity:
    """Weighted least-squares similarity ``dst ~ s R src + t`` (Umeyama with weights).

    Parameters
    ----------
    src, dst : (N, 3) corresponding points, N >= 3
    weights : (N,) non-negative weights, not all zero
    """
    src = as_points("src", src, 3, 3)
    dst = as_points("dst", dst, 3, 3)
    weights = np.asarray(weights, np.float64)
    same_length(("src", "dst", "weights"), src, dst, weights)
    if weights.ndim != 1 or not (np.isfinite(weights).all() and (weights >= 0).all() and weights.sum() > 0):
        raise ValueError("weights: expected (N,) finite non-negative weights, not all zero")
    w = weights / weights.sum()
    mu_s, mu_d = w @ src, w @ dst
    a, b = src - mu_s, dst - mu_d
    cov = (b * w[:, None]).T @ a
    U, S, Vt = np.linalg.svd(cov)
    D = np.array([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = (U * D) @ Vt
    s = float(np.sum(S * D) / (w @ np.sum(a * a, axis=1)))
    return Similarity(s, R, mu_d - s * R @ mu_s)


def _mean_rotation(rotations: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of rotations ``(K, 3, 3)``: the rotation nearest to their sum."""
    U, _, Vt = np.linalg.svd(rotations.sum(axis=0))
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def camera_similarity(A: Block, B: Block, common: np.ndarray) -> tuple[Similarity, dict]:
    """``A_from_B`` from the poses of the common images (see the module docstring).

    Returns the similarity and ``{"rotation_deviation_deg", "center_error"}``.
    """
    RA = np.stack([A.pose(c).rotation for c in common])
    RB = np.stack([B.pose(c).rotation for c in common])
    per_camera = np.swapaxes(RA, 1, 2) @ RB
    R = _mean_rotation(per_camera)
    CA = np.stack([A.pose(c).center for c in common])
    CB = np.stack([B.pose(c).center for c in common])
    spread_a = float(np.sqrt(np.mean(np.sum((CA - CA.mean(axis=0)) ** 2, axis=1))))
    spread_b = float(np.sqrt(np.mean(np.sum((CB - CB.mean(axis=0)) ** 2, axis=1))))
    if not (spread_a > 0 and spread_b > 0):
        return Similarity(float("nan"), R, np.full(3, np.nan)), {"rotation_deviation_deg": float("inf"),
                                                                 "center_error": float("inf"), "scale": float("nan")}
    s = spread_a / spread_b
    sim = Similarity(s, R, CA.mean(axis=0) - s * R @ CB.mean(axis=0))
    info = {"rotation_deviation_deg": float(np.max(rotation_angle_deg(per_camera, R[None]))),
            "center_error": float(np.max(np.linalg.norm(sim.apply(CB) - CA, axis=1)) / spread_a), "scale": s}
    return sim, info


def _misfit(sim: Similarity, XA: np.ndarray, XB: np.ndarray, centroid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Relative misfits ``|X_A - S(X_B)| / |X_A - centroid|`` and the distances."""
    dist = np.maximum(np.linalg.norm(XA - centroid, axis=1), 1e-12)
    return np.linalg.norm(sim.apply(XB) - XA, axis=1) / dist, dist


def _consistent(rel: np.ndarray, options: LinkOptions) -> np.ndarray:
    sigma = _MAD_SCALE * float(np.median(rel)) if len(rel) else 0.0
    return rel <= min(options.max_point_error, max(options.point_error_sigmas * sigma, 1e-12))


# ----------------------------------------------------------------------------- common points


def common_points(A: Block, B: Block, common: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Points of A and B observed at the same keypoints of the common images, one to one.

    Returns ``pa, pb (S,)`` and counts ``{"candidates", "ambiguous", "conflicting"}``: a pair
    conflicts when both points are observed in a common image at different keypoints.
    """
    ka, kb = A.node_keys, B.node_keys
    in_a = np.isin(A.obs_image, common)
    in_b = np.isin(B.obs_image, common)
    pa, pb, ambiguous = shared_points(ka[in_a], A.obs_point[in_a], kb[in_b], B.obs_point[in_b])
    conflict = np.zeros(len(pa), bool)
    for c in common:
        kp_a = np.full(A.n_points, -1, np.int64)
        kp_b = np.full(B.n_points, -1, np.int64)
        sel_a, sel_b = A.obs_image == c, B.obs_image == c
        kp_a[A.obs_point[sel_a]] = A.obs_keypoint[sel_a]
        kp_b[B.obs_point[sel_b]] = B.obs_keypoint[sel_b]
        conflict |= (kp_a[pa] >= 0) & (kp_b[pb] >= 0) & (kp_a[pa] != kp_b[pb])
    counts = {"candidates": int(len(pa)), "ambiguous": ambiguous, "conflicting": int(conflict.sum())}
    return pa[~conflict], pb[~conflict], counts


def _merge(A: Block, B: Block, sim: Similarity, pa: np.ndarray, pb: np.ndarray) -> tuple[Block, int]:
    """A and B (transformed by ``sim``) as one block, B's points ``pb`` merged into A's ``pa``.

    B's other points that share a node with A (inconsistent or ambiguous common points) are
    dropped; returns the block and their number.
    """
    b_only = ~np.isin(B.images, A.images)
    images = np.concatenate([A.images, B.images[b_only]])
    cameras = A.cameras + tuple(c for c, k in zip(B.cameras, b_only) if k)
    poses = A.poses + tuple(sim.transform_pose(p) for p, k in zip(B.poses, b_only) if k)
    # B's points: merged into A's, new, or dropped
    target = np.full(B.n_points, -1, np.int64)
    target[pb] = pa
    new = np.ones(B.n_points, bool)
    new[B.obs_point[np.isin(B.node_keys, A.node_keys)]] = False
    dropped = int((~new).sum()) - len(pb)
    new[pb] = False
    target[new] = A.n_points + np.arange(int(new.sum()))
    points = np.vstack([A.points, sim.apply(B.points[new])])
    take = target[B.obs_point] >= 0
    dup = np.isin(B.node_keys[take], A.node_keys)  # nodes A observes already keep A's observation
    idx = np.flatnonzero(take)[~dup]
    obs_cov = None
    if A.obs_cov is not None or B.obs_cov is not None:
        ca = np.full((A.n_observations, 2, 2), np.nan) if A.obs_cov is None else A.obs_cov
        cb = np.full((B.n_observations, 2, 2), np.nan) if B.obs_cov is None else B.obs_cov
        obs_cov = np.concatenate([ca, cb[idx]])
    block = make_block(images, cameras, poses, points,
                       np.concatenate([A.obs_point, target[B.obs_point[idx]]]),
                       np.concatenate([A.obs_image, B.obs_image[idx]]),
                       np.concatenate([A.obs_keypoint, B.obs_keypoint[idx]]),
                       np.concatenate([A.obs_pixel, B.obs_pixel[idx]]), obs_cov)
    return block, dropped


# ----------------------------------------------------------------------------- one link


def _fail(reason: str, report: dict, t0: float) -> LinkResult:
    report.update(success=False, reason=reason, seconds=round(time.perf_counter() - t0, 4))
    return LinkResult(False, reason, None, report)


def link_two(A: Block, B: Block, options: LinkOptions | None = None) -> LinkResult:
    """Link block ``B`` into block ``A`` over their common images (see the module docstring).

    Parameters
    ----------
    A, B : blocks sharing at least two images; ``A`` starts earlier (``A.images[0] < B.images[0]``)
    options : :class:`LinkOptions`

    Returns
    -------
    LinkResult with the merged block in A's datum renormalized (world = camera of its first
    image, unit = its first baseline), or the reason of the failure: too few common images or
    points, an inconsistent similarity, a failed bundle adjustment or a rise of sigma_0.
    """
    options = LinkOptions() if options is None else options
    for name, blk in (("A", A), ("B", B)):
        if not isinstance(blk, Block):
            raise ValueError(f"{name}: expected a Block, got {type(blk).__name__}")
    if not A.images[0] < B.images[0]:
        raise ValueError(f"B: must start after A (A starts at image {A.images[0]}, B at {B.images[0]})")
    t0 = time.perf_counter()
    common = np.intersect1d(A.images, B.images)
    report: dict = {"images_a": A.images.tolist(), "images_b": B.images.tolist(), "common_images": common.tolist()}
    if len(common) < MIN_COMMON_IMAGES:
        return _fail(f"{len(common)} common image(s), need {MIN_COMMON_IMAGES}", report, t0)

    sim0, info = camera_similarity(A, B, common)
    report["camera_similarity"] = info
    if not (info["rotation_deviation_deg"] <= options.max_rotation_deviation_deg
            and info["center_error"] <= options.max_center_error):
        return _fail(f"inconsistent similarity from the common cameras: rotations deviate by "
                     f"{info['rotation_deviation_deg']:.3f} deg (at most {options.max_rotation_deviation_deg}), "
                     f"centres miss by {info['center_error']:.4f} of their spread (at most {options.max_center_error})",
                     report, t0)

    pa, pb, counts = common_points(A, B, common)
    report["common_points"] = counts
    if len(pa) < options.min_common_points:
        return _fail(f"too few common points: {len(pa)}, need {options.min_common_points}", report, t0)
    centroid = np.mean([A.pose(c).center for c in common], axis=0)
    XA, XB = A.points[pa], B.points[pb]
    sim = sim0
    for _ in range(_REFINE_ROUNDS):
        rel, dist = _misfit(sim, XA, XB, centroid)
        ok = _consistent(rel, options)
        if ok.sum() < options.min_common_points:
            return _fail(f"too few consistent common points: {int(ok.sum())} of {len(pa)}, "
                         f"need {options.min_common_points}", report, t0)
        sim = weighted_similarity(XB[ok], XA[ok], 1.0 / dist[ok] ** 2)
    rel, _ = _misfit(sim, XA, XB, centroid)
    ok = _consistent(rel, options)
    turn = float(rotation_angle_deg(sim.rotation, sim0.rotation))
    scale_change = sim.scale / sim0.scale - 1.0
    report["similarity"] = {"scale": sim.scale, "rotation_change_deg": turn, "scale_change": scale_change,
                            "consistent_points": int(ok.sum()), "median_misfit": float(np.median(rel))}
    if not (turn <= options.max_rotation_deviation_deg and abs(scale_change) <= options.max_scale_deviation):
        return _fail(f"inconsistent similarity: the common points turn it by {turn:.3f} deg (at most "
                     f"{options.max_rotation_deviation_deg}) and change its scale by {scale_change:+.4f} "
                     f"(at most {options.max_scale_deviation})", report, t0)
    if ok.sum() < options.min_common_points:
        return _fail(f"too few consistent common points: {int(ok.sum())} of {len(pa)}, "
                     f"need {options.min_common_points}", report, t0)

    merged, dropped = _merge(A, B, sim, pa[ok], pb[ok])
    report["merge"] = {"merged_points": int(ok.sum()), "dropped_points_b": dropped,
                       "new_points": int(merged.n_points - A.n_points)}
    front = in_front(merged)
    merged, _ = select_observations(merged, front)
    report["merge"]["behind_removed"] = int((~front).sum())
    adjusted = adjust_block(merged, options.adjust)
    report["bundle"] = adjusted.report
    if not adjusted.success:
        return _fail(adjusted.reason, report, t0)
    finite = [v for v in (A.sigma0, B.sigma0) if np.isfinite(v)]
    before = max(finite) if finite else float("nan")
    if finite and not adjusted.block.sigma0 <= options.max_sigma0_ratio * before:
        return _fail(f"sigma0 rose from {before:.4f} to {adjusted.block.sigma0:.4f} "
                     f"(more than {options.max_sigma0_ratio} times)", report, t0)
    report.update(success=True, reason="", points=adjusted.block.n_points, sigma0=adjusted.block.sigma0,
                  seconds=round(time.perf_counter() - t0, 4))
    block = replace(adjusted.block, report={"kind": "linked", "link": report, "parts": [A.report, B.report]})
    return LinkResult(True, "", block, report)


def _link_task(A: Block, B: Block, options: LinkOptions) -> LinkResult:
    """One link in a worker (a top-level function, so that process pools can pickle it)."""
    with blas_limit(options.blas_threads):
        return link_two(A, B, options)


# ----------------------------------------------------------------------------- hierarchy


def _pairing(broken: list[bool]) -> list[int]:
    """Left indices of the neighbours linked on this level: greedily (0, 1), (2, 3), ... over unbroken boundaries."""
    out, i = [], 0
    while i < len(broken):
        if broken[i]:
            i += 1
        else:
            out.append(i)
            i += 2
    return out


def link_blocks(blocks: Sequence[Block], options: LinkOptions | None = None,
                executor: Executor | None = None) -> Linking:
    """Link the blocks of a sequence hierarchically (see the module docstring).

    Parameters
    ----------
    blocks : blocks in sequence order (each starting after the previous one), e.g. the
        triplets ``(i..i+2)``; neighbours sharing fewer than two images are never linked
    options : :class:`LinkOptions`
    executor : runs the independent links of a level (None: serially)

    Returns
    -------
    Linking; never fails as a whole: a failed link leaves its two blocks separate.
    """
    options = LinkOptions() if options is None else options
    items = list(blocks)
    for k, blk in enumerate(items):
        if not isinstance(blk, Block):
            raise ValueError(f"blocks: entry {k} is not a Block, got {type(blk).__name__}")
        if k and not items[k - 1].images[0] < blk.images[0]:
            raise ValueError(f"blocks: entry {k} does not start after entry {k - 1}")
    why: list[str] = []
    for left, right in zip(items[:-1], items[1:]):
        n_common = len(np.intersect1d(left.images, right.images))
        why.append("" if n_common >= MIN_COMMON_IMAGES else f"{n_common} common image(s), need {MIN_COMMON_IMAGES}")
    links: list[dict] = []
    level = 0
    with blas_limit(options.blas_threads):
        while True:
            pairs = _pairing([bool(w) for w in why])
            if not pairs:
                break
            level += 1
            if executor is None:
                results = [link_two(items[i], items[i + 1], options) for i in pairs]
            else:
                results = list(executor.map(_link_task, [items[i] for i in pairs], [items[i + 1] for i in pairs],
                                            [options] * len(pairs)))
            outcome = dict(zip(pairs, results))
            new_items: list[Block] = []
            new_why: list[str] = []
            i = 0
            while i < len(items):
                if i > 0:
                    new_why.append(why[i - 1])
                result = outcome.get(i)
                if result is not None:
                    links.append({"level": level, **result.report})
                if result is not None and result.success:
                    new_items.append(result.block)
                    i += 2
                else:
                    if result is not None:
                        why[i] = f"link failed: {result.reason}"
                    new_items.append(items[i])
                    i += 1
            items, why = new_items, new_why
    boundaries = [{"images_a": left.images.tolist(), "images_b": right.images.tolist(), "reason": w}
                  for left, right, w in zip(items[:-1], items[1:], why)]
    return Linking(items, links, boundaries)
