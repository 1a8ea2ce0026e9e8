"""Growing the largest model by resection: images that the sequence left out, and the images of the
smaller models, added to it one at a time.

A sequence breaks where a triplet fails: an image with too few matches to its neighbours in the
order, or a weak link between two parts of a folder whose order is not a path (photos walked
around an object, kermit's 6 + 5). Such an image often overlaps images of the model that are not
its neighbours in the order. For every image outside the largest model:

1. **Partners**: the images of the model that overlap it most, by the coarse overlap score of
   :mod:`sfm.orientation.ordering` (essential-matrix inliers of correlation matches on a coarse
   pyramid level; the scores of the order stage where it computed them, else computed for just
   these pairs), the best ``partners`` of at least ``min_score``.
2. **Matches** with each partner, the partner as image 1 (its Förstner points keep the level-0
   pixels they have in every pair, so they fall on the model's observations), matched down the
   pyramid and tracked to full resolution as every pair (:func:`matching.pairs.match_pair`).
3. **Resection** against the model's points (:func:`sfm.orientation.resection.resect_image`:
   P3P in RANSAC, new points triangulated from the partners, a robust bundle adjustment).

The images are taken best-connected first; an image added may make another one reachable, so the
images left are tried again (at most ``max_rounds`` rounds) until a round adds none. An image of a
smaller model that the largest now holds leaves its model (also one that both held before); a
smaller model left with fewer than two images is gone. The report says for every image tried which partners it had, what the resection
found and why it failed.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from sfm.orientation.block import Block, select_observations
from sfm.validation import at_least

log = logging.getLogger("sfm")


@dataclass(frozen=True)
class GrowOptions:
    """Options of :func:`grow_model`.

    Attributes
    ----------
    enabled : grow the largest model at all
    partners : images of the model each image is matched with (the best-overlapping)
    min_score : a partner's coarse overlap score (verified inliers on the scoring level) at least
    max_rounds : rounds over the images left while a round adds one
    """

    enabled: bool = True
    partners: int = 3
    min_score: int = 15
    max_rounds: int = 3

    def __post_init__(self) -> None:
        at_least("partners", self.partners, 1)
        at_least("min_score", self.min_score, 0)
        at_least("max_rounds", self.max_rounds, 1)


def drop_images(block: Block, images: Sequence[int]) -> Block | None:
    """``block`` without the images ``images`` (global indices) and their observations; None when
    fewer than two images with points remain."""
    gone = np.isin(block.obs_image, np.asarray(list(images), dtype=np.int64))
    if not gone.any():
        return block
    reduced, _ = select_observations(block, ~gone)
    seen = np.isin(reduced.images, reduced.obs_image)
    if seen.sum() < 2:
        return None
    keep = np.flatnonzero(seen)
    return Block(reduced.images[keep], tuple(reduced.cameras[k] for k in keep), tuple(reduced.poses[k] for k in keep),
                 reduced.points, reduced.obs_point, reduced.obs_image, reduced.obs_keypoint, reduced.obs_pixel,
                 reduced.obs_cov, report=dict(reduced.report))


def grow_model(blocks: Sequence[Block], n_images: int, score: Callable[[int, int], int],
               match: Callable[[list[tuple[int, int]]], list], resect: Callable[[Block, int, list], tuple],
               options: GrowOptions | None = None) -> tuple[list[Block], dict]:
    """The models with the largest (``blocks[0]``) grown by resection (see the module docstring).

    Parameters
    ----------
    blocks : the models, largest first (images as global indices ``0 .. n_images - 1``)
    n_images : images of the sequence
    score : ``score(u, v)``, the coarse overlap of images ``u`` and ``v``
    match : the matches of pairs ``[(u, v), ...]`` (``u`` in the model as image 1), in order
    resect : ``resect(block, v, [(u, matches of (u, v)), ...]) -> (grown block or None, report)``
    options : :class:`GrowOptions`

    Returns
    -------
    blocks : the largest grown, the others without the images it took (largest first)
    report : JSON-ready: per image tried its partners, the resection's report, the round it joined
    """
    options = GrowOptions() if options is None else options
    t0 = time.perf_counter()
    report: dict = {"images": {}, "added": []}
    if not options.enabled or not blocks:
        return list(blocks), report
    model = blocks[0]
    left = [v for v in range(n_images) if v not in set(map(int, model.images))]
    for rnd in range(1, options.max_rounds + 1):
        if not left:
            break
        inside = [int(u) for u in model.images]
        best = {v: max(score(u, v) for u in inside) for v in left}  # best-connected first
        added = []
        for v in sorted(left, key=lambda v: (-best[v], v)):
            inside = [int(u) for u in model.images]
            ranked = sorted(((score(u, v), u) for u in inside), key=lambda su: (-su[0], su[1]))
            partners = [u for s, u in ranked[: options.partners] if s >= options.min_score]
            entry = {"round": rnd, "partners": {str(u): int(s) for s, u in ranked[: options.partners]}}
            if not partners:
                entry["reason"] = (f"no image of the model overlaps it with a score of at least {options.min_score} "
                                   f"(best {ranked[0][0] if ranked else 0})")
                report["images"][str(v)] = entry
                continue
            pairs = match([(u, v) for u in partners])
            grown, rep = resect(model, v, list(zip(partners, pairs)))
            entry["matches"] = {str(u): len(m) for u, m in zip(partners, pairs)}
            entry["resection"] = rep
            if grown is not None:
                model = grown
                added.append(v)
                report["added"].append(v)
                log.info("grow: image %d joined the largest model (round %d, partners %s)", v, rnd, partners)
            else:
                entry["reason"] = rep.get("reason", "the resection failed")
            report["images"][str(v)] = entry
        left = [v for v in left if v not in added]
        if not added:
            break
    others = []
    inside = [int(u) for u in model.images]
    for b in blocks[1:]:  # the smaller models keep only what the largest does not hold
        reduced = drop_images(b, inside) if report["added"] else b
        if reduced is not None:
            others.append(reduced)
    report["seconds"] = round(time.perf_counter() - t0, 3)
    return sorted([model, *others], key=lambda b: -b.n_images), report
