"""Adding an image to an oriented block by resection against the block's points.

An image that the triplets and the linking left out (``orient_sequence``'s
``unoriented_images``) can still be oriented when its pairs with images of a block have
correspondences: :func:`resect_image` orients it against the block's points and adds it.

1. **2D-3D correspondences.** For every pair ``(u, v)`` (or ``(v, u)``) of the
   :class:`~sfm.orientation.inputs.SequenceMatches` between image ``v`` and an image ``u`` of the
   block, the inlier correspondences (the pair's two-view inlier mask when it has one entry per
   correspondence, as :func:`sfm.orientation.densify.block_edges`; one to one) link node
   ``(v, k_v)`` to node ``(u, k_u)``. Where the block observes ``(u, k_u)`` (a point ``p``),
   ``v``'s keypoint is an observation of ``p``. Its pixel is carried from the block's pixel of
   ``(u, k_u)`` by the pair's local affine map (``x_v + A (x_block - x_u)``, ``A`` from the
   pair's ``affine_neighbours`` nearest matches, as the transfer of
   :mod:`sfm.orientation.densify`), so that it is the same physical point the block observes.
   A keypoint of ``v`` linked to several points, or a point linked to several keypoints of
   ``v``, is ambiguous and dropped.
2. **Pose.** :func:`sfm.estimators.absolute_pose.estimate_absolute_pose` (P3P in MSAC with local
   optimisation, then least squares on the inliers). The image is added when it succeeds with
   at least ``min_inliers`` inliers that are at least ``min_inlier_ratio`` of the 2D-3D
   correspondences (that many inliers are the pose's ``min_inliers``, so that its RANSAC stops
   early on hopeless data); the inliers become ``v``'s observations of those points.
3. **New points.** Correspondences of ``v``'s other keypoints (none of their links reaches a
   block point) with nodes the block does not observe are tracks ``(v, k_v)`` plus one node in
   each partner image (a node of a partner linked to several keypoints of ``v`` is dropped).
   They are triangulated with the poses held fixed (:func:`sfm.orientation.densify.
   triangulate_tracks`) and checked as the densification checks its tracks: for ``rounds``
   rounds the worst observation beyond ``max_reproj_px`` (or behind its camera) is removed and
   the point triangulated again; a point is kept when ``v`` still observes it, it has at least
   2 observations, all within ``max_reproj_px`` and in front, and its largest ray angle is at
   least ``min_angle_deg``. ``v``'s pixel of a track is carried from the first pair's keypoint
   of the partner image as in 1.; the partners' pixels are their keypoints' (as the block's).
4. **Bundle adjustment** of the enlarged block (:func:`sfm.orientation.block.adjust_block`,
   robust, outliers removed). Its datum follows the block's rule: when ``v`` becomes the first
   or second image, the world frame or the unit changes with it (``report["datum_changed"]``).

Covariances of ``v``'s observations: the pair's LSM covariance where ``v`` is the pair's second
image (``cov_j``), unknown (NaN) where it is the first (a Förstner point), as everywhere else.

It never raises on bad data: a failure returns ``None`` and the report says why.

Pairs matched for the resection only (the image against block images that are not its neighbours
in the sequence, the block's image as image 1, :func:`matching.pairs.match_pair`) join the
sequence's matches with :func:`with_pair_matches`, which gives their points the keypoint ids the
block already uses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from matching.correlation import local_affine
from sfm.estimators.absolute_pose import AbsolutePoseOptions, estimate_absolute_pose
from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3
from sfm.orientation.block import AdjustOptions, Block, adjust_block, make_block
from sfm.orientation.densify import max_ray_angle_deg, triangulate_tracks
from sfm.orientation.inputs import Keypoints, PairCorrespondences, SequenceMatches
from sfm.orientation.tracks import lookup, node_keys, occurs_once, one_to_one
from sfm.validation import check_fields_at_least, in_range, positive


@dataclass(frozen=True)
class ResectionOptions:
    """Options of :func:`resect_image`.

    Attributes
    ----------
    pose : the robust absolute pose (its ``max_error_px`` is the inlier threshold, pixels)
    min_inliers : the image is added only with at least this many pose inliers
    min_inlier_ratio : ... that are at least this fraction of the 2D-3D correspondences
    max_reproj_px : largest reprojection error of an observation of a new point, pixels
    min_angle_deg : smallest largest ray angle of a new point, degrees
    rounds : rounds of removing the worst observation of a new point beyond ``max_reproj_px``
    affine_neighbours : matches of a pair that give its local affine map for the transfer
    adjust : the bundle adjustment of the enlarged block
    """

    pose: AbsolutePoseOptions = field(default_factory=AbsolutePoseOptions)
    min_inliers: int = 20
    min_inlier_ratio: float = 0.25
    max_reproj_px: float = 3.0
    min_angle_deg: float = 0.5
    rounds: int = 3
    affine_neighbours: int = 8
    adjust: AdjustOptions = field(default_factory=AdjustOptions)

    def __post_init__(self) -> None:
        if not isinstance(self.pose, AbsolutePoseOptions):
            raise ValueError(f"pose: expected AbsolutePoseOptions, got {type(self.pose).__name__}")
        if not isinstance(self.adjust, AdjustOptions):
            raise ValueError(f"adjust: expected AdjustOptions, got {type(self.adjust).__name__}")
        for name in ("min_inliers", "rounds", "affine_neighbours"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name}: must be an integer, got {value!r}")
        check_fields_at_least(self, 4, "min_inliers")
        check_fields_at_least(self, 1, "rounds")
        check_fields_at_least(self, 3, "affine_neighbours")
        in_range("min_inlier_ratio", self.min_inlier_ratio, 0.0, 1.0)
        positive("max_reproj_px", self.max_reproj_px)
        check_fields_at_least(self, 0, "min_angle_deg")


@dataclass(frozen=True)
class ImageLinks:
    """The inlier correspondences of image ``v`` with the images of a block, one row each.

    Attributes
    ----------
    u : (L,) the partner image (in the block)
    k_u, k_v : (L,) keypoint ids in ``u`` and ``v``
    x_u : (L, 2) the partner's pixel: the block's observation where it has one, else the keypoint's
    x_v : (L, 2) ``v``'s pixel carried to ``x_u`` by the pair's local affine map
    cov_v : (L, 2, 2) covariance of ``x_v`` (pixels squared, NaN when unknown)
    point : (L,) the block point observed at ``(u, k_u)``, -1 where none
    pairs : partner image -> correspondences used
    """

    u: np.ndarray
    k_u: np.ndarray
    k_v: np.ndarray
    x_u: np.ndarray
    x_v: np.ndarray
    cov_v: np.ndarray
    point: np.ndarray
    pairs: dict


def image_links(block: Block, v: int, matches: SequenceMatches, affine_neighbours: int = 8) -> ImageLinks:
    """The correspondences of image ``v`` with the block's images (see the module docstring, 1.)."""
    images = set(block.images.tolist())
    obs_of = np.arange(block.n_observations)
    keys = block.node_keys
    parts, pairs = [], {}
    for (i, j), pair in matches.pairs.items():
        if v not in (i, j) or len(pair) == 0:
            continue
        u = j if i == v else i
        if u not in images:
            continue
        tv = pair.two_view
        inl = tv.inlier_mask if tv is not None and len(tv.inlier_mask) == len(pair) else np.ones(len(pair), bool)
        sel = np.flatnonzero(inl)
        sel = sel[one_to_one(pair.k_i[sel], pair.k_j[sel])]
        if len(sel) == 0:
            continue
        if i == v:  # v is the pair's first image: its Foerstner points, no covariance
            k_v, x_v, k_u, x_u = pair.k_i[sel], pair.x_i[sel], pair.k_j[sel], pair.x_j[sel]
            cov = np.full((len(sel), 2, 2), np.nan)
        else:
            k_u, x_u, k_v, x_v = pair.k_i[sel], pair.x_i[sel], pair.k_j[sel], pair.x_j[sel]
            cov = pair.cov_j[sel] if pair.cov_j is not None else np.full((len(sel), 2, 2), np.nan)
        obs = lookup(keys, obs_of, node_keys(u, k_u))
        seen = obs >= 0
        ref = np.array(matches.keypoints[u].xy[k_u])
        ref[seen] = block.obs_pixel[obs[seen]]
        A = local_affine(x_u, x_v, affine_neighbours)
        carried = x_v + np.einsum("nij,nj->ni", A, ref - x_u)
        point = np.where(seen, block.obs_point[np.maximum(obs, 0)], -1)
        parts.append((np.full(len(sel), u, np.int64), k_u, k_v, ref, carried, cov, point))
        pairs[int(u)] = int(len(sel))
    if not parts:
        z = np.zeros(0, np.int64)
        return ImageLinks(z, z, z, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2, 2)), z, pairs)
    return ImageLinks(*(np.concatenate(c) for c in zip(*parts)), pairs=pairs)


def _keypoint_ids(keypoints: Keypoints, xy: np.ndarray, cov: np.ndarray | None, tolerance_px: float
                  ) -> tuple[np.ndarray, Keypoints]:
    """Keypoint ids of the observations ``xy (M, 2)`` of one image: the nearest keypoint within
    ``tolerance_px``, else a new keypoint (appended, with its row of ``cov (M, 2, 2)`` or NaN)."""
    n = len(keypoints)
    ids = np.full(len(xy), -1, np.int64)
    if n and len(xy):
        dist, nearest = cKDTree(keypoints.xy).query(xy)
        hit = dist <= tolerance_px
        ids[hit] = nearest[hit]
    new = np.flatnonzero(ids < 0)
    if len(new) == 0:
        return ids, keypoints
    ids[new] = n + np.arange(len(new))
    old_cov = keypoints.cov if keypoints.cov is not None else np.full((n, 2, 2), np.nan)
    new_cov = cov[new] if cov is not None else np.full((len(new), 2, 2), np.nan)
    all_cov = np.concatenate([old_cov, new_cov])
    return ids, Keypoints(np.vstack([keypoints.xy, xy[new]]),
                          None if keypoints.cov is None and cov is None else all_cov)


def with_pair_matches(matches: SequenceMatches, v: int, pairs: Sequence[tuple[int, object]],
                      tolerance_px: float = 0.5) -> SequenceMatches:
    """The sequence's matches with pairs of image ``v`` added, keyed to the existing keypoints.

    Parameters
    ----------
    matches : the sequence's matches (:func:`sfm.orientation.inputs.from_pair_matches`), whose
        keypoint ids the block uses
    v : the image to resect
    pairs : ``[(u, PairMatches), ...]``, each pair matched with image ``u`` as image 1 and ``v`` as
        image 2 (:func:`matching.pairs.match_pair`)
    tolerance_px : an observation within this of a keypoint of its image is that keypoint (the
        rule of :func:`~sfm.orientation.inputs.from_pair_matches`; ``u``'s Förstner points have
        the level-0 pixel of every pair ``u`` is image 1 of); others become new keypoints

    Returns
    -------
    SequenceMatches with the pairs ``(min(u, v), max(u, v))``: for ``u < v`` with the pair's
    two-view result, for ``u > v`` turned round (``x_i`` in ``v``) without it, and with the LSM
    covariances as ``cov_j`` either way (as a reverse pair of ``from_pair_matches``). Where the
    sequence already has the pair, its inliers stay and the new correspondences whose keypoints
    are both new to it join them (without a two-view result).
    """
    from matching.pairs import PairMatches  # here: resection itself does not need the matching chain

    positive("tolerance_px", tolerance_px)
    if not isinstance(matches, SequenceMatches):
        raise ValueError(f"matches: expected SequenceMatches, got {type(matches).__name__}")
    n = matches.n_images
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v < n:
        raise ValueError(f"v: must be an image index in [0, {n - 1}], got {v!r}")
    keypoints = list(matches.keypoints)
    out = dict(matches.pairs)
    for entry in pairs:
        u, pm = entry
        if isinstance(u, bool) or not isinstance(u, (int, np.integer)) or not 0 <= u < n or u == v:
            raise ValueError(f"pairs: partner {u!r} must be an image index in [0, {n - 1}] other than {v}")
        if not isinstance(pm, PairMatches):
            raise ValueError(f"pairs: the matches of partner {u} are not a PairMatches, got {type(pm).__name__}")
        if len(pm) == 0:
            continue
        u = int(u)
        x1, x2 = np.asarray(pm.x1, np.float64).reshape(-1, 2), np.asarray(pm.x2, np.float64).reshape(-1, 2)
        cov2 = np.asarray(pm.cov2, np.float64).reshape(-1, 2, 2)
        k_u, keypoints[u] = _keypoint_ids(keypoints[u], x1, None, tolerance_px)
        k_v, keypoints[v] = _keypoint_ids(keypoints[v], x2, cov2, tolerance_px)
        if u < v:
            pc = PairCorrespondences(u, v, k_u, k_v, x1, x2, cov2, pm.two_view)
        else:
            pc = PairCorrespondences(v, u, k_v, k_u, x2, x1, cov2, None)
        old = out.get(pc.images)
        if old is not None and len(old):
            tv = old.two_view
            keep = tv.inlier_mask if tv is not None and len(tv.inlier_mask) == len(old) else np.ones(len(old), bool)
            add = ~np.isin(pc.k_i, old.k_i[keep]) & ~np.isin(pc.k_j, old.k_j[keep])
            old_cov = old.cov_j[keep] if old.cov_j is not None else np.full((int(keep.sum()), 2, 2), np.nan)
            cov = np.concatenate([old_cov, pc.cov_j[add]])
            pc = PairCorrespondences(pc.i, pc.j, np.concatenate([old.k_i[keep], pc.k_i[add]]),
                                     np.concatenate([old.k_j[keep], pc.k_j[add]]),
                                     np.vstack([old.x_i[keep], pc.x_i[add]]), np.vstack([old.x_j[keep], pc.x_j[add]]),
                                     cov if not np.isnan(cov).any() else None)
        out[pc.images] = pc
    return SequenceMatches(matches.cameras, tuple(keypoints), out)


def _first_unique(rows: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, int]:
    """The first row of each distinct link ``(a, b)`` among ``rows``, where ``a`` and ``b`` each
    occur in one distinct link only; and the number of distinct links dropped as ambiguous."""
    if len(rows) == 0:
        return rows, 0
    links, first = np.unique(np.stack([a[rows], b[rows]], axis=1), axis=0, return_index=True)
    single = occurs_once(links[:, 0]) & occurs_once(links[:, 1])
    return np.sort(rows[first[single]]), int((~single).sum())


def _pixel_errors(cameras: Sequence[Camera], view: np.ndarray, Xc: np.ndarray, pixel: np.ndarray) -> np.ndarray:
    """(N,) reprojection errors in pixels (inf behind the camera) through each view's camera."""
    err = np.full(len(view), np.inf)
    groups: dict[Camera, list[int]] = {}
    for k, cam in enumerate(cameras):
        groups.setdefault(cam, []).append(k)
    for cam, ks in groups.items():
        sel = np.isin(view, ks)
        if sel.any():
            e = np.linalg.norm(cam.img_from_cam(Xc[sel]) - pixel[sel], axis=1)
            err[sel] = np.where(np.isfinite(e), e, np.inf)
    return err


def _new_points(block: Block, v: int, camera: Camera, pose: Rigid3, links: ImageLinks, rows: np.ndarray,
                matches: SequenceMatches, options: ResectionOptions) -> tuple[dict | None, dict]:
    """Points of ``v``'s keypoints without a block point (module docstring, 3.).

    Returns the observations ``{point (N,), image, keypoint, pixel (N, 2), cov (N, 2, 2)}`` of the
    kept points (``point`` numbered from 0) with the points ``X (T, 3)``, or None; and counts.
    """
    counts: dict = {"candidates": 0}
    # a partner node linked to several keypoints of v is ambiguous
    node_u = node_keys(links.u[rows], links.k_u[rows])
    distinct = np.unique(np.stack([node_u, links.k_v[rows]], axis=1), axis=0)
    ambiguous = np.isin(node_u, distinct[~occurs_once(distinct[:, 0]), 0])
    counts["ambiguous_rows"] = int(ambiguous.sum())
    rows = rows[~ambiguous]
    if len(rows) == 0:
        return None, counts
    track_of_kv, track = np.unique(links.k_v[rows], return_inverse=True)
    n_tracks = len(track_of_kv)
    counts["candidates"] = n_tracks
    # observations: v's (the first row of each track), then the partners'
    _, first = np.unique(track, return_index=True)
    obs_track = np.concatenate([np.arange(n_tracks), track])
    obs_image = np.concatenate([np.full(n_tracks, v, np.int64), links.u[rows]])
    obs_kp = np.concatenate([track_of_kv, links.k_u[rows]])
    pixel = np.vstack([links.x_v[rows[first]], links.x_u[rows]])
    cov = np.full((len(obs_track), 2, 2), np.nan)
    cov[:n_tracks] = links.cov_v[rows[first]]
    for u in np.unique(links.u[rows]):
        kp = matches.keypoints[int(u)]
        if kp.cov is not None:
            sel = np.flatnonzero(obs_image[n_tracks:] == u) + n_tracks
            cov[sel] = kp.cov[obs_kp[sel]]
    cams = tuple(block.cameras) + (camera,)
    poses = tuple(block.poses) + (pose,)
    view = np.where(obs_image == v, block.n_images, np.searchsorted(block.images, obs_image))
    xn = np.full((len(view), 2), np.nan)
    for k, cam in enumerate(cams):
        sel = view == k
        if sel.any():
            xn[sel] = cam.cam_from_img(pixel[sel])
    R = np.stack([p.rotation for p in poses])[view]
    t = np.stack([p.translation for p in poses])[view]
    centers = np.array([p.center for p in poses])[view]
    active = np.isfinite(xn).all(axis=1)
    removed = {"reprojection": 0, "behind": 0}

    def check():
        X, ok = triangulate_tracks(obs_track[active], xn[active], R[active], t[active], n_tracks)
        idx = np.flatnonzero(active)
        Xc = np.einsum("nij,nj->ni", R[idx], np.nan_to_num(X[obs_track[idx]])) + t[idx]
        err = _pixel_errors(cams, view[idx], Xc, pixel[idx])
        err[~ok[obs_track[idx]]] = np.nan
        return idx, err, X, ok

    for _ in range(options.rounds):
        idx, err, X, ok = check()
        e = np.where(np.isnan(err), -1.0, err)
        order = np.lexsort((-e, obs_track[idx]))
        head = np.ones(len(order), bool)
        head[1:] = obs_track[idx][order][1:] != obs_track[idx][order][:-1]
        worst = order[head]
        drop = worst[e[worst] > options.max_reproj_px]
        if not len(drop):
            break
        removed["behind"] += int(np.isinf(e[drop]).sum())
        removed["reprojection"] += int(np.isfinite(e[drop]).sum())
        active[idx[drop]] = False
    idx, err, X, ok = check()
    bad_obs = ~(err <= options.max_reproj_px)  # beyond, behind or not triangulated
    keep = ok.copy()
    np.logical_and.at(keep, obs_track[idx], ~bad_obs)
    n_obs = np.bincount(obs_track[idx], minlength=n_tracks)
    has_v = np.zeros(n_tracks, bool)
    has_v[obs_track[idx][view[idx] == block.n_images]] = True
    counts["rejected"] = {"reprojection_or_behind": int((~keep & ok).sum()), "not_valid": int((~ok).sum()),
                          "lost_v": int((keep & ~has_v).sum())}
    keep &= has_v & (n_obs >= 2)
    angle = np.zeros(n_tracks)
    if keep.any():
        angle[keep] = max_ray_angle_deg(obs_track[idx], np.nan_to_num(X), centers[idx], n_tracks)[keep]
    low = keep & (angle < options.min_angle_deg)
    counts["rejected"]["angle"] = int(low.sum())
    counts["removed_observations"] = removed
    keep &= ~low
    idx = idx[keep[obs_track[idx]]]
    counts["kept"] = int(keep.sum())
    if not keep.any():
        return None, counts
    new_id = np.cumsum(keep) - 1
    return {"X": X[keep], "point": new_id[obs_track[idx]], "image": obs_image[idx], "keypoint": obs_kp[idx],
            "pixel": pixel[idx], "cov": cov[idx]}, counts


def _fail(report: dict, reason: str, t0: float) -> tuple[None, dict]:
    report.update(success=False, reason=reason, seconds=round(time.perf_counter() - t0, 4))
    return None, report


def resect_image(block: Block, v: int, matches: SequenceMatches, cameras: Sequence[Camera] | None = None,
                 options: ResectionOptions | None = None, rng: np.random.Generator | None = None
                 ) -> tuple[Block | None, dict]:
    """Orient image ``v`` against the points of ``block`` and add it (see the module docstring).

    Parameters
    ----------
    block : an oriented block without ``v`` (its images index ``matches``)
    v : the image to add, an index of ``matches``
    matches : the sequence's keypoints and pair correspondences, as :func:`sfm.orientation.inputs.
        from_pair_matches` (or :func:`~sfm.orientation.inputs.sequence_from_scene`) gives them; the
        pairs between ``v`` and the block's images are used
    cameras : the camera of every image of ``matches`` (default ``matches.cameras``); ``v``'s is used
    options : :class:`ResectionOptions`
    rng : seeded generator of the RANSAC (default: one from ``options.pose.seed`` and ``v``)

    Returns
    -------
    block : the adjusted block with ``v`` (in the datum of its first two images), or None
    report : JSON-ready: ``pairs`` (partner image -> correspondences), ``correspondences`` (2D-3D),
        ``ambiguous``, ``inliers``, ``inlier_ratio``, ``rms_px`` and ``trials`` of the pose,
        ``observations_added`` (of block points), ``points_added``, ``new_points`` (their checks),
        ``bundle`` (the adjustment's report), ``observations_after`` and ``rms_after_px`` of ``v``,
        ``datum_changed``, ``success``, ``reason`` (empty on success) and ``seconds``.

    Raises
    ------
    ValueError
        on invalid arguments (not a Block or SequenceMatches, ``v`` out of range or already in the
        block, cameras of the wrong length).
    """
    t0 = time.perf_counter()
    options = ResectionOptions() if options is None else options
    if not isinstance(options, ResectionOptions):
        raise ValueError(f"options: expected ResectionOptions, got {type(options).__name__}")
    if not isinstance(block, Block):
        raise ValueError(f"block: expected a Block, got {type(block).__name__}")
    if not isinstance(matches, SequenceMatches):
        raise ValueError(f"matches: expected SequenceMatches, got {type(matches).__name__}")
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v < matches.n_images:
        raise ValueError(f"v: must be an image index in [0, {matches.n_images - 1}], got {v!r}")
    v = int(v)
    if v in set(block.images.tolist()):
        raise ValueError(f"v: image {v} is already in the block")
    if block.images.max() >= matches.n_images:
        raise ValueError(f"block: refers to image {int(block.images.max())}, matches has {matches.n_images}")
    cameras = matches.cameras if cameras is None else tuple(cameras)
    if len(cameras) != matches.n_images or not all(isinstance(c, Camera) for c in cameras):
        raise ValueError(f"cameras: expected {matches.n_images} Camera objects, one per image of matches")
    camera = cameras[v]
    rng = np.random.default_rng([options.pose.seed, v]) if rng is None else rng
    report: dict = {"image": v}

    links = image_links(block, v, matches, options.affine_neighbours)
    report["pairs"] = {str(u): c for u, c in links.pairs.items()}
    if not links.pairs:
        return _fail(report, f"no correspondences between image {v} and the block's images", t0)
    known = np.flatnonzero(links.point >= 0)
    sel, ambiguous = _first_unique(known, links.k_v, links.point)
    report.update(correspondences=int(len(sel)), ambiguous=ambiguous)
    need = max(options.min_inliers, options.pose.min_inliers)
    if len(sel) < need:
        return _fail(report, f"too few 2D-3D correspondences: {len(sel)}, need {need}", t0)
    # the inliers the image needs also stop a hopeless RANSAC early (its stopping rule assumes them)
    wanted = max(need, int(np.ceil(options.min_inlier_ratio * len(sel))))
    res = estimate_absolute_pose(links.x_v[sel], block.points[links.point[sel]], camera,
                                 replace(options.pose, min_inliers=wanted), rng)
    ratio = res.num_inliers / len(sel)
    report.update(inliers=res.num_inliers, inlier_ratio=round(ratio, 4), trials=res.trials,
                  rms_px=None if not np.isfinite(res.rms_px) else round(res.rms_px, 4))
    if not res.success:
        return _fail(report, f"absolute pose: {res.reason}", t0)
    if res.num_inliers < options.min_inliers:
        return _fail(report, f"too few inliers: {res.num_inliers}, need {options.min_inliers}", t0)
    if ratio < options.min_inlier_ratio:
        return _fail(report, f"inlier ratio {ratio:.3f} below {options.min_inlier_ratio}", t0)
    pose = res.cam_from_world
    inl = sel[res.inlier_mask]

    # new points from v's keypoints that reach no block point
    linked = np.zeros(len(links.k_v), bool)
    linked[known] = True
    used_kv = np.unique(links.k_v[known])
    fresh = np.flatnonzero(~linked & ~np.isin(links.k_v, used_kv))
    new, counts = (None, {"candidates": 0}) if len(fresh) == 0 else _new_points(
        block, v, camera, pose, links, fresh, matches, options)
    report["new_points"] = counts

    P = block.n_points
    parts = [(block.obs_point, block.obs_image, block.obs_keypoint, block.obs_pixel,
              block.obs_cov if block.obs_cov is not None else np.full((block.n_observations, 2, 2), np.nan)),
             (links.point[inl], np.full(len(inl), v, np.int64), links.k_v[inl], links.x_v[inl], links.cov_v[inl])]
    points = block.points
    if new is not None:
        parts.append((P + new["point"], new["image"], new["keypoint"], new["pixel"], new["cov"]))
        points = np.vstack([block.points, new["X"]])
    obs_point, obs_image, obs_keypoint, obs_pixel, obs_cov = (np.concatenate(c) for c in zip(*parts))
    if block.obs_cov is None and np.isnan(obs_cov).all():
        obs_cov = None
    report.update(observations_added=int(len(inl)), points_added=0 if new is None else int(len(new["X"])))
    resected = list(block.report.get("resected", [])) + [v]
    enlarged = make_block(np.append(block.images, v), tuple(block.cameras) + (camera,), tuple(block.poses) + (pose,),
                          points, obs_point, obs_image, obs_keypoint, obs_pixel, obs_cov,
                          report={**block.report, "resected": resected})
    report["datum_changed"] = bool(enlarged.images[0] != block.images[0] or enlarged.images[1] != block.images[1])
    adjusted = adjust_block(enlarged, options.adjust)
    report["bundle"] = adjusted.report
    if not adjusted.success:
        return _fail(report, adjusted.reason, t0)
    out = adjusted.block
    mine = out.obs_image == v
    k = int(np.searchsorted(out.images, v))
    Xc = out.poses[k].apply(out.points[out.obs_point[mine]])
    err = np.linalg.norm(out.cameras[k].img_from_cam(Xc) - out.obs_pixel[mine], axis=1)
    report.update(observations_after=int(mine.sum()),
                  rms_after_px=round(float(np.sqrt(np.mean(err**2))), 4) if mine.any() else None,
                  success=True, reason="", seconds=round(time.perf_counter() - t0, 4))
    return out, report


__all__ = ["ImageLinks", "ResectionOptions", "image_links", "resect_image", "with_pair_matches"]
