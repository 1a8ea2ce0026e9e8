"""All points of an oriented block: tracks over every pair, triangulated and checked.

The triplets keep only points seen in their three images, and the linking only merges the
points of its blocks. Once the poses of a block are known, :func:`densify_block` rebuilds its
points from *every* correspondence of the pairs among its images:

1. **Tracks.** The nodes ``(image, keypoint)`` joined by the inlier correspondences of the
   pairs among the block's images (one to one within each pair) are connected components:
   each component is a track, however many pairs and triplets it runs through (a point
   matched in ``i-(i+1)`` and ``(i+1)-(i+2)`` is one track of three images whether or not a
   triplet saw it). The block's own points are such tracks already.
2. **One physical point per track.** The pixel of a keypoint is the first of the
   observations merged into it (:mod:`sfm.orientation.inputs`), and those differ: image 2 of
   a pair holds the least-squares match of image 1's template centre, image 1 of the next pair
   the Förstner point, typically 0.2-0.3 px apart. Observations of one track must all be of
   the same point, so each track is made consistent by *transfer* from its reference node
   (its first image; the template centre of its keypoint): breadth first along the track's
   edges, a pair that measured ``x_u <-> x_v`` carries a known position ``p_u`` to
   ``p_v = x_v + A (p_u - x_u)``, ``A`` the local affine map of the pair from its nearest
   ``affine_neighbours`` matches (the offsets are below a pixel, so ``A`` only needs to be
   roughly right). The covariance travels with it: ``C_v = C_e + A C_u A^T`` (``C_e`` the
   pair's LSM covariance; the reference has none, the bundle adjustment gives it the median).
   A component with two keypoints in one image is *ambiguous* there: the point is
   triangulated from its other observations and the candidate with the smallest
   reprojection error is kept when it is within ``max_reproj_px``, the others dropped.
3. **Triangulation** with the block's poses held fixed: the linear (algebraic) solution from
   all observations of the track, then Gauss-Newton steps on the reprojection error
   (:func:`triangulate_tracks`, vectorized over tracks of any length).
4. **Checks** (as the three-ray check of a triplet): observations behind their camera
   (cheirality) and the worst observation of a track when its reprojection error exceeds
   ``max_reproj_px`` are removed, and the point triangulated again (``rounds`` times); a point
   is kept when it has at least 2 observations, lies in front of every camera that observes
   it, and its largest angle between two rays is at least ``min_angle_deg``.

Every kept observation carries its transferred pixel and covariance (NaN for a track's
reference, as for a Förstner point elsewhere), for the bundle adjustment that follows
(:func:`sfm.orientation.block.block_problem`). The result is deterministic: tracks are numbered
by their smallest node, candidates taken in pair order.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from matching.correlation import local_affine
from sfm.orientation.block import Block, make_block
from sfm.orientation.inputs import SequenceMatches
from sfm.orientation.tracks import node_keys, one_to_one
from sfm.validation import check_fields_at_least, positive

#: Gauss-Newton steps of the triangulation (on the reprojection error, poses fixed).
_GN_STEPS = 4
#: Bits of the keypoint id in a node key (as sfm.orientation.tracks).
_KEY_SHIFT = 32


@dataclass(frozen=True)
class DensifyOptions:
    """Options of :func:`densify_block`.

    Attributes
    ----------
    enabled : rebuild the points from all pair correspondences (False: keep the block's points)
    max_reproj_px : largest reprojection error of a kept observation, pixels
    min_angle_deg : smallest largest angle between two rays of a kept point, degrees (lower
        than a triplet's three-ray check, which selects the points that orient it: a point under
        0.5 deg, with LSM's 0.05 px, still has its distance to about 1 %; its covariance says so)
    rounds : rounds of removing the worst observation of each track beyond ``max_reproj_px``
    transfer : make each track's observations one physical point by transfer (False: the
        keypoints' pixels as they are)
    affine_neighbours : matches of a pair that give its local affine map for the transfer
    """

    enabled: bool = True
    max_reproj_px: float = 3.0
    min_angle_deg: float = 0.5
    rounds: int = 3
    transfer: bool = True
    affine_neighbours: int = 8

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled: expected a bool, got {self.enabled!r}")
        positive("max_reproj_px", self.max_reproj_px)
        check_fields_at_least(self, 0, "min_angle_deg")
        check_fields_at_least(self, 1, "rounds")
        if not isinstance(self.transfer, bool):
            raise ValueError(f"transfer: expected a bool, got {self.transfer!r}")
        check_fields_at_least(self, 3, "affine_neighbours")


# ----------------------------------------------------------------------------- triangulation


def triangulate_tracks(track: np.ndarray, xn: np.ndarray, R: np.ndarray, t: np.ndarray, n_tracks: int,
                       steps: int = _GN_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """Points of tracks of any length from their observations, poses fixed.

    Parameters
    ----------
    track : (N,) track of each observation, in ``0..n_tracks-1``
    xn : (N, 2) normalized coordinates of the observations
    R, t : (N, 3, 3), (N, 3) the pose ``cam_from_world`` of each observation's image
    n_tracks : number of tracks T
    steps : Gauss-Newton steps on the reprojection error after the linear solution

    Returns
    -------
    points : (T, 3), NaN where the track has no well-posed solution (fewer than 2
        observations, parallel rays)
    ok : (T,) the point is finite
    """
    # linear: u (r3 X + t3) - (r1 X + t1) = 0, v (r3 X + t3) - (r2 X + t2) = 0
    A = xn[:, :, None] * R[:, 2][:, None, :] - R[:, :2]  # (N, 2, 3)
    b = t[:, :2] - xn * t[:, 2:3]  # A X = b
    H = np.zeros((n_tracks, 3, 3))
    g = np.zeros((n_tracks, 3))
    np.add.at(H, track, np.einsum("nki,nkj->nij", A, A))
    np.add.at(g, track, np.einsum("nki,nk->ni", A, b))
    X, ok = _solve3(H, g)
    for _ in range(steps):
        Xc = np.einsum("nij,nj->ni", R, X[track]) + t
        z = Xc[:, 2]
        front = z > 1e-12
        zs = np.where(front, z, 1.0)
        p = Xc[:, :2] / zs[:, None]
        r = np.where(front[:, None], p - xn, 0.0)
        # d p / d Xc = [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]]
        Jc = np.zeros((len(track), 2, 3))
        Jc[:, 0, 0] = Jc[:, 1, 1] = 1.0 / zs
        Jc[:, :, 2] = -p / zs[:, None]
        J = np.where(front[:, None, None], Jc @ R, 0.0)
        H = np.zeros((n_tracks, 3, 3))
        g = np.zeros((n_tracks, 3))
        np.add.at(H, track, np.einsum("nki,nkj->nij", J, J))
        np.add.at(g, track, np.einsum("nki,nk->ni", J, r))
        dX, good = _solve3(H, -g)
        X = np.where(good[:, None], X + np.nan_to_num(dX), X)
    ok &= np.isfinite(X).all(axis=1)
    return np.where(ok[:, None], X, np.nan), ok


def _solve3(H: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched solutions of ``H x = g`` (T, 3, 3), (T, 3); ``ok`` False where H is (near) singular."""
    scale = np.maximum(np.abs(H).max(axis=(1, 2)), 1e-300)
    cond_ok = np.linalg.cond(H / scale[:, None, None]) < 1e12
    x = np.full(g.shape, np.nan)
    if cond_ok.any():
        x[cond_ok] = np.linalg.solve(H[cond_ok], g[cond_ok][:, :, None])[:, :, 0]
    return x, cond_ok


def max_ray_angle_deg(track: np.ndarray, points: np.ndarray, centers: np.ndarray, n_tracks: int) -> np.ndarray:
    """(T,) largest angle between two rays of each track, degrees (0 for fewer than 2 rays).

    Parameters
    ----------
    track : (N,) track of each observation
    points : (T, 3) the tracks' points
    centers : (N, 3) the camera centre of each observation
    """
    rays = points[track] - centers
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-300)
    order = np.argsort(track, kind="stable")
    tr = track[order]
    counts = np.bincount(tr, minlength=n_tracks)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(tr)) - start[tr]
    out = np.zeros(n_tracks)
    position = np.zeros(n_tracks, np.int64)
    for length in np.unique(counts[counts >= 2]):
        ids = np.flatnonzero(counts == length)
        position[ids] = np.arange(len(ids))
        sel = counts[tr] == length
        g = np.zeros((len(ids), length, 3))
        g[position[tr[sel]], rank[sel]] = rays[order[sel]]
        cos = np.einsum("tai,tbi->tab", g, g).min(axis=(1, 2))
        out[ids] = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return out


# ----------------------------------------------------------------------------- tracks


def _components(nodes_a: np.ndarray, nodes_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Connected components of the graph of edges ``nodes_a[k] - nodes_b[k]`` (node keys).

    Returns the unique nodes (sorted) and their component labels, the components numbered
    by their smallest node.
    """
    nodes, inverse = np.unique(np.concatenate([nodes_a, nodes_b]), return_inverse=True)
    m = len(nodes_a)
    graph = coo_matrix((np.ones(m), (inverse[:m], inverse[m:])), shape=(len(nodes), len(nodes)))
    _, label = connected_components(graph, directed=False)
    # renumber by the first (smallest) node of each component
    _, first = np.unique(label, return_index=True)
    order = np.argsort(first, kind="stable")
    relabel = np.empty(len(order), np.int64)
    relabel[np.asarray(np.unique(label))[order]] = np.arange(len(order))
    return nodes, relabel[label]


@dataclass(frozen=True)
class Edges:
    """The inlier correspondences of the pairs of a block, as edges between nodes.

    Attributes
    ----------
    a, b : (E,) node keys of the two ends, ``a`` in the pair's first image
    x_a, x_b : (E, 2) the pixels the pair measured
    cov_b : (E, 2, 2) covariance of ``x_b`` relative to ``x_a`` (pixels squared, NaN when unknown)
    A : (E, 2, 2) local affine map of the pair, ``d x_b = A d x_a``
    """

    a: np.ndarray
    b: np.ndarray
    x_a: np.ndarray
    x_b: np.ndarray
    cov_b: np.ndarray
    A: np.ndarray


def block_edges(block: Block, matches: SequenceMatches, affine_neighbours: int = 8) -> tuple[Edges, dict]:
    """The inlier correspondences (one to one) of the pairs among the block's images."""
    images = set(block.images.tolist())
    parts = []
    counts = {"pairs": 0, "correspondences": 0}
    for (i, j), pair in matches.pairs.items():
        if i not in images or j not in images or len(pair) == 0:
            continue
        tv = pair.two_view
        if tv is not None and (tv.decision != "essential" or tv.cam2_from_cam1 is None):
            continue
        inl = tv.inlier_mask if tv is not None and len(tv.inlier_mask) == len(pair) else np.ones(len(pair), bool)
        sel = np.flatnonzero(inl)
        sel = sel[one_to_one(pair.k_i[sel], pair.k_j[sel])]
        cov = pair.cov_j[sel] if pair.cov_j is not None else np.full((len(sel), 2, 2), np.nan)
        parts.append((node_keys(i, pair.k_i[sel]), node_keys(j, pair.k_j[sel]), pair.x_i[sel], pair.x_j[sel], cov,
                      local_affine(pair.x_i[sel], pair.x_j[sel], affine_neighbours)))
        counts["pairs"] += 1
        counts["correspondences"] += len(sel)
    if not parts:
        z = np.zeros(0, np.int64)
        return Edges(z, z, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2, 2))), counts
    return Edges(*(np.concatenate(c) for c in zip(*parts))), counts


def transfer(nodes: np.ndarray, label: np.ndarray, edges: Edges, ref_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions of one physical point per track, carried from each track's first node.

    Parameters
    ----------
    nodes : (K,) sorted node keys, ``label (K,)`` their tracks
    edges : the pair correspondences between them
    ref_xy : (K, 2) the keypoint pixel of every node (used for the first node of each track)

    Returns
    -------
    xy : (K, 2) pixels (NaN where unreachable, which a connected track never is)
    cov : (K, 2, 2) their covariances relative to the reference (NaN for the reference)
    """
    k = len(nodes)
    ia = np.searchsorted(nodes, edges.a)
    ib = np.searchsorted(nodes, edges.b)
    xy = np.full((k, 2), np.nan)
    cov = np.zeros((k, 2, 2))
    known = np.zeros(k, bool)
    _, ref = np.unique(label, return_index=True)  # nodes are sorted: the smallest node of each track
    xy[ref] = ref_xy[ref]
    known[ref] = True
    cov_e = np.nan_to_num(edges.cov_b)
    A = edges.A
    A_inv = np.linalg.inv(A)
    while True:
        fwd = np.flatnonzero(known[ia] & ~known[ib])
        bwd = np.flatnonzero(known[ib] & ~known[ia])
        if len(fwd) == 0 and len(bwd) == 0:
            break
        target = np.concatenate([ib[fwd], ia[bwd]])
        d_f = xy[ia[fwd]] - edges.x_a[fwd]
        p_f = edges.x_b[fwd] + np.einsum("nij,nj->ni", A[fwd], d_f)
        c_f = cov_e[fwd] + A[fwd] @ cov[ia[fwd]] @ np.swapaxes(A[fwd], 1, 2)
        d_b = xy[ib[bwd]] - edges.x_b[bwd]
        p_b = edges.x_a[bwd] + np.einsum("nij,nj->ni", A_inv[bwd], d_b)
        c_b = A_inv[bwd] @ (cov_e[bwd] + cov[ib[bwd]]) @ np.swapaxes(A_inv[bwd], 1, 2)
        pos = np.concatenate([p_f, p_b])
        cv = np.concatenate([c_f, c_b])
        # one candidate per node: the first edge (edges in pair order; forward before backward)
        _, first = np.unique(target, return_index=True)
        xy[target[first]] = pos[first]
        cov[target[first]] = cv[first]
        known[target[first]] = True
    cov[ref] = np.nan
    missing = ~known
    cov[missing] = np.nan
    return xy, cov


# ----------------------------------------------------------------------------- the block


def _pixel_errors(block: Block, view: np.ndarray, Xc: np.ndarray, pixel: np.ndarray) -> np.ndarray:
    """(N,) reprojection errors in pixels (inf behind the camera) through each image's camera."""
    err = np.full(len(view), np.inf)
    cams = block.cameras
    unique: dict = {}
    for k, cam in enumerate(cams):
        unique.setdefault(cam, []).append(k)
    for cam, ks in unique.items():
        sel = np.isin(view, ks)
        if sel.any():
            proj = cam.img_from_cam(Xc[sel])
            e = np.linalg.norm(proj - pixel[sel], axis=1)
            err[sel] = np.where(np.isfinite(e), e, np.inf)
    return err


def densify_block(block: Block, matches: SequenceMatches, options: DensifyOptions | None = None
                  ) -> tuple[Block, dict]:
    """The block with its points rebuilt from all pair correspondences (see the module docstring).

    Parameters
    ----------
    block : an oriented block (its poses are used and kept)
    matches : the sequence's keypoints and pairs (the block's images index them)
    options : :class:`DensifyOptions`

    Returns
    -------
    block : the same poses with the new points and observations (sigma0 and covariances
        unset: the final bundle adjustment follows); the input block when ``enabled`` is False
        or nothing passes the checks
    report : JSON-ready counts: tracks, ambiguous ones, observations removed per check, points
        kept by track length, and the time
    """
    options = DensifyOptions() if options is None else options
    t0 = time.perf_counter()
    report: dict = {"points_before": block.n_points, "observations_before": block.n_observations}
    if not options.enabled:
        report["enabled"] = False
        return block, report
    edges, counts = block_edges(block, matches, options.affine_neighbours)
    report.update(counts)
    if len(edges.a) == 0:
        report.update(points=block.n_points, kept_input=True, seconds=round(time.perf_counter() - t0, 4))
        return block, report
    nodes, label = _components(edges.a, edges.b)
    image = (nodes >> _KEY_SHIFT).astype(np.int64)
    keypoint = (nodes & ((1 << _KEY_SHIFT) - 1)).astype(np.int64)
    n_tracks = int(label.max()) + 1
    view = np.searchsorted(block.images, image)
    # the keypoints' pixels and covariances
    pixel = np.zeros((len(nodes), 2))
    cov = np.full((len(nodes), 2, 2), np.nan)
    for k, v in enumerate(block.images):
        sel = view == k
        kp = matches.keypoints[int(v)]
        pixel[sel] = kp.xy[keypoint[sel]]
        if kp.cov is not None:
            cov[sel] = kp.cov[keypoint[sel]]
    if options.transfer:
        moved, cov = transfer(nodes, label, edges, pixel)
        shift = np.linalg.norm(moved - pixel, axis=1)
        report["transfer_shift_px"] = {"median": float(np.median(shift)), "q90": float(np.quantile(shift, 0.9)),
                                       "moved": int((shift > 1e-9).sum())}
        pixel = moved
    xn = np.full((len(nodes), 2), np.nan)
    for k in range(block.n_images):
        sel = (view == k) & np.isfinite(pixel).all(axis=1)
        xn[sel] = block.cameras[k].cam_from_img(pixel[sel])
    R = np.stack([p.rotation for p in block.poses])[view]
    t = np.stack([p.translation for p in block.poses])[view]
    centers = block.centers()[view]
    finite = np.isfinite(xn).all(axis=1)
    # ambiguity: a track with several keypoints in one image
    pair_key = label * (len(block.images) + 1) + view
    _, inv, cnt = np.unique(pair_key, return_inverse=True, return_counts=True)
    ambiguous = cnt[inv] > 1
    report["tracks"] = n_tracks
    report["ambiguous_tracks"] = int(len(np.unique(label[ambiguous])))
    report["ambiguous_observations"] = int(ambiguous.sum())

    active = finite & ~ambiguous
    X, ok = triangulate_tracks(label[active], xn[active], R[active], t[active], n_tracks)
    n_obs = np.bincount(label[active], minlength=n_tracks)
    ok &= n_obs >= 2
    # the ambiguous images: the best candidate within the threshold
    if ambiguous.any():
        cand = np.flatnonzero(ambiguous & finite & ok[label])
        Xc = np.einsum("nij,nj->ni", R[cand], X[label[cand]]) + t[cand]
        err = _pixel_errors(block, view[cand], Xc, pixel[cand])
        order = np.lexsort((err, pair_key[cand]))
        first = np.ones(len(order), bool)
        first[1:] = pair_key[cand][order][1:] != pair_key[cand][order][:-1]
        best = cand[order[first & (err[order] <= options.max_reproj_px)]]
        active[best] = True
        report["ambiguous_resolved"] = int(len(best))
    removed = {"reprojection": 0, "behind": 0}

    def check():
        """Triangulate the active observations; their positions, errors (inf: behind) and the points."""
        X, ok = triangulate_tracks(label[active], xn[active], R[active], t[active], n_tracks)
        idx = np.flatnonzero(active)
        Xc = np.einsum("nij,nj->ni", R[idx], np.nan_to_num(X[label[idx]])) + t[idx]
        err = np.where(ok[label[idx]], _pixel_errors(block, view[idx], Xc, pixel[idx]), np.nan)
        err[Xc[:, 2] <= 0] = np.inf
        return idx, err, X, ok

    for _ in range(options.rounds):
        idx, err, X, ok = check()
        behind = np.isinf(err)
        # the worst finite error of each track, when beyond the threshold
        e = np.where(np.isfinite(err), err, -1.0)
        order = np.lexsort((-e, label[idx]))
        first = np.ones(len(order), bool)
        first[1:] = label[idx][order][1:] != label[idx][order][:-1]
        worst = order[first]
        drop = worst[e[worst] > options.max_reproj_px]
        if not behind.any() and not len(drop):
            break
        removed["behind"] += int(behind.sum())
        removed["reprojection"] += int(len(drop))
        active[idx[behind]] = False
        active[idx[drop]] = False
    # what is still beyond the threshold or behind after the rounds, at once
    idx, err, X, ok = check()
    bad = ~(err <= options.max_reproj_px) & ~np.isnan(err)
    if bad.any():
        removed["behind"] += int(np.isinf(err).sum())
        removed["reprojection"] += int((bad & ~np.isinf(err)).sum())
        active[idx[bad]] = False
        idx, err, X, ok = check()
    # a point must lie in front of every camera that observes it
    behind_track = np.zeros(n_tracks, bool)
    behind_track[label[idx][np.isinf(err)]] = True
    ok &= ~behind_track
    report["removed_observations"] = removed
    idx = np.flatnonzero(active)
    n_obs = np.bincount(label[idx], minlength=n_tracks)
    keep_track = ok & (n_obs >= 2)
    angle = np.zeros(n_tracks)
    angle[keep_track] = max_ray_angle_deg(label[idx], np.nan_to_num(X), centers[idx], n_tracks)[keep_track]
    low_angle = keep_track & (angle < options.min_angle_deg)
    report["rejected_points"] = {"not_valid": int((~keep_track).sum()), "angle": int(low_angle.sum())}
    keep_track &= ~low_angle
    idx = idx[keep_track[label[idx]]]
    if len(idx) == 0 or keep_track.sum() == 0:
        report.update(points=block.n_points, kept_input=True, seconds=round(time.perf_counter() - t0, 4))
        return block, report
    new_id = -np.ones(n_tracks, np.int64)
    new_id[keep_track] = np.arange(int(keep_track.sum()))
    has_cov = bool(np.isfinite(cov[idx]).all(axis=(1, 2)).any())
    if has_cov:  # a transferred covariance must stay positive definite (it is, up to rounding)
        c = cov[idx]
        c = 0.5 * (c + np.swapaxes(c, 1, 2))
        det = c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] * c[:, 1, 0]
        c[~((c[:, 0, 0] > 0) & (det > 0))] = np.nan
        cov = cov.copy()
        cov[idx] = c
    dense = make_block(block.images, block.cameras, block.poses, X[keep_track], new_id[label[idx]], image[idx],
                       keypoint[idx], pixel[idx], cov[idx] if has_cov else None,
                       report={**block.report})
    lengths = np.bincount(dense.track_lengths())
    report.update(points=dense.n_points, observations=dense.n_observations,
                  points_by_track_length={str(k): int(c) for k, c in enumerate(lengths) if c},
                  seconds=round(time.perf_counter() - t0, 4))
    return dense, report
