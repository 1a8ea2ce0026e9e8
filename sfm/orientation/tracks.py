"""Tracks: which keypoints of different images are one 3-D point, vectorized over keypoints.

An observation is identified by its *node* ``(image, keypoint id)``, packed into one int64
key (:func:`node_keys`). A model (triplet or block) holds every node at most once.

- :func:`one_to_one`: the correspondences of a pair whose keypoints occur once on each side
  (a keypoint matched twice is ambiguous, both matches are dropped);
- :func:`triplet_tracks`: the three-view tracks of a triplet ``(a, b, c)`` from the pairs
  ``a-b`` and ``a-c`` (the *direct* tracks, which give the relative scale) completed and
  checked by the pair ``b-c``;
- :func:`shared_points`: the points of two models that share a node, one to one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Bits of the keypoint id in a node key.
_KEY_SHIFT = 32


def node_keys(image: np.ndarray, keypoint: np.ndarray) -> np.ndarray:
    """``(N,)`` int64 keys of nodes ``(image, keypoint)`` (both ``(N,)`` or broadcastable, ids < 2**32)."""
    return (np.asarray(image, np.int64) << _KEY_SHIFT) | np.asarray(keypoint, np.int64)


def occurs_once(values: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: the value occurs exactly once in ``values (N,)``."""
    _, inverse, counts = np.unique(values, return_inverse=True, return_counts=True)
    return counts[inverse.reshape(-1)] == 1


def occurs_in(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: ``values[n]`` occurs once among ``values[mask]`` (False outside ``mask``)."""
    out = np.zeros(len(values), bool)
    out[mask] = occurs_once(values[mask])
    return out


def one_to_one(k_i: np.ndarray, k_j: np.ndarray) -> np.ndarray:
    """``(M,)`` bool: correspondences ``k_i -> k_j`` whose keypoints occur once on both sides."""
    return occurs_once(k_i) & occurs_once(k_j)


def lookup(keys: np.ndarray, values: np.ndarray, query: np.ndarray, missing: int = -1) -> np.ndarray:
    """``values`` at ``query`` in the map ``keys -> values`` (unique ``keys``), ``missing`` where absent."""
    query = np.asarray(query, np.int64)
    if len(keys) == 0:
        return np.full(query.shape, missing, np.int64)
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    pos = np.clip(np.searchsorted(sk, query), 0, len(sk) - 1)
    found = sk[pos] == query
    return np.where(found, values[order][pos], missing).astype(np.int64)


@dataclass(frozen=True)
class TripletTracks:
    """Three-view tracks of a triplet ``(a, b, c)``.

    Attributes
    ----------
    keypoints : (T, 3) keypoint ids in images a, b, c
    direct : (T,) the track is in both pairs a-b and a-c (its keypoint of a is matched in both)
    counts : JSON-ready numbers of the assembly (see :func:`triplet_tracks`)
    """

    keypoints: np.ndarray
    direct: np.ndarray
    counts: dict = field(default_factory=dict)


def triplet_tracks(ab: np.ndarray, ac: np.ndarray, bc: np.ndarray | None) -> TripletTracks:
    """Assemble the three-view tracks of a triplet from its pair correspondences.

    Parameters
    ----------
    ab, ac : (M, 2) one-to-one keypoint correspondences a -> b and a -> c (inliers of the pairs)
    bc : (M, 2) one-to-one correspondences b -> c, or None

    Returns
    -------
    TripletTracks. A keypoint of a matched in both pairs gives a direct track ``(a, b, c)``;
    ``b-c`` confirms it, or contradicts it (it matches the track's b or c to another
    keypoint: the track is dropped, ``counts["conflicts"]``). A keypoint of a matched in
    one pair only is completed through ``b-c`` (``counts["via_bc"]``); completions that
    reuse a keypoint of b or c of another track are dropped (``counts["ambiguous"]``).
    Tracks of two images only are not returned (``counts["two_view"]``).
    """
    a = np.union1d(ab[:, 0], ac[:, 0])
    b = lookup(ab[:, 0], ab[:, 1], a)
    c = lookup(ac[:, 0], ac[:, 1], a)
    direct = (b >= 0) & (c >= 0)
    counts = {"ab": len(ab), "ac": len(ac), "bc": 0 if bc is None else len(bc), "direct": int(direct.sum()),
              "conflicts": 0, "confirmed_by_bc": 0, "via_bc": 0, "ambiguous": 0}
    keep = np.ones(len(a), bool)
    if bc is not None and len(bc):
        c_of_b = lookup(bc[:, 0], bc[:, 1], np.where(b >= 0, b, -1))
        b_of_c = lookup(bc[:, 1], bc[:, 0], np.where(c >= 0, c, -1))
        conflict = direct & (((c_of_b >= 0) & (c_of_b != c)) | ((b_of_c >= 0) & (b_of_c != b)))
        counts["conflicts"] = int(conflict.sum())
        counts["confirmed_by_bc"] = int((direct & (c_of_b == c) & (c_of_b >= 0)).sum())
        keep &= ~conflict
        fill_c = (b >= 0) & (c < 0) & (c_of_b >= 0)
        fill_b = (c >= 0) & (b < 0) & (b_of_c >= 0)
        c = np.where(fill_c, c_of_b, c)
        b = np.where(fill_b, b_of_c, b)
        complete = keep & (b >= 0) & (c >= 0)
        filled = complete & (fill_b | fill_c)
        reused = filled & ~(occurs_in(b, complete) & occurs_in(c, complete))
        counts["via_bc"] = int((filled & ~reused).sum())
        counts["ambiguous"] = int(reused.sum())
        keep &= ~reused
    complete = keep & (b >= 0) & (c >= 0)
    counts["two_view"] = int((keep & ~complete).sum())
    counts["tracks"] = int(complete.sum())
    return TripletTracks(np.stack([a, b, c], axis=1)[complete], direct[complete], counts)


def shared_points(keys_a: np.ndarray, point_a: np.ndarray, keys_b: np.ndarray, point_b: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, int]:
    """Points of models A and B that share nodes, one to one.

    Parameters
    ----------
    keys_a, point_a : (Na,) node keys of A's observations and their points (each key once)
    keys_b, point_b : (Nb,) the same for B

    Returns
    -------
    pa, pb : (S,) points of A and B that share at least one node, each point in one pair
    ambiguous : points of A or B dropped because they share nodes with several points of the other
    """
    _, ia, ib = np.intersect1d(keys_a, keys_b, assume_unique=True, return_indices=True)
    pairs = np.unique(np.stack([point_a[ia], point_b[ib]], axis=1), axis=0).reshape(-1, 2)
    single = occurs_once(pairs[:, 0]) & occurs_once(pairs[:, 1])
    ambiguous = len(np.unique(pairs[~single, 0])) + len(np.unique(pairs[~single, 1]))
    return pairs[single, 0], pairs[single, 1], int(ambiguous)
