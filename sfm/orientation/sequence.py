"""Orientation of a whole ordered sequence: triplets, then hierarchical linking.

:func:`orient_sequence` orients the triplets ``(i, i+1, i+2)`` independently
(:func:`sfm.orientation.triplets.orient_triplets`) and links the oriented ones
(:func:`sfm.orientation.linking.link_blocks`). It never fails as a whole: a failed triplet
leaves its neighbours sharing one image only, so the blocks before and after it continue
separately; a failed link leaves its two blocks separate. A sequence of two images gives
the two-view model of its pair (:func:`sfm.orientation.triplets.orient_pair`).
"""

from __future__ import annotations

import time
from concurrent.futures import Executor
from dataclasses import dataclass, field

from sfm.orientation.block import Block
from sfm.orientation.inputs import SequenceMatches
from sfm.orientation.linking import LinkOptions, Linking, link_blocks
from sfm.orientation.triplets import TripletModel, TripletOptions, orient_pair, orient_triplets, triplet_inputs


@dataclass(frozen=True)
class SequenceOptions:
    """Options of :func:`orient_sequence`: the triplets' and the links'."""

    triplet: TripletOptions = field(default_factory=TripletOptions)
    link: LinkOptions = field(default_factory=LinkOptions)

    def __post_init__(self) -> None:
        if not isinstance(self.triplet, TripletOptions):
            raise ValueError(f"triplet: expected TripletOptions, got {type(self.triplet).__name__}")
        if not isinstance(self.link, LinkOptions):
            raise ValueError(f"link: expected LinkOptions, got {type(self.link).__name__}")


@dataclass(frozen=True, eq=False)
class SequenceResult:
    """Outcome of :func:`orient_sequence`.

    Attributes
    ----------
    blocks : the oriented blocks in sequence order (one when everything linked; none when
        nothing could be oriented)
    models : the triplet models (or the one pair model of a two-image sequence), in order
    linking : the linking, None for a two-image sequence
    report : JSON-ready summary: per triplet its success and reason, every link, the
        boundaries between the final blocks and why, the images in no block, timings
    """

    blocks: list[Block]
    models: list[TripletModel]
    linking: Linking | None
    report: dict


def orient_sequence(matches: SequenceMatches, options: SequenceOptions | None = None,
                    executor: Executor | None = None) -> SequenceResult:
    """Orient an ordered sequence (see the module docstring).

    Parameters
    ----------
    matches : cameras, keypoints and the pairs ``(i, i+1)``, ``(i, i+2)`` (``(i+1, i+2)`` is
        the same pair as the next triplet's first)
    options : :class:`SequenceOptions`
    executor : runs the triplets, and the links of each level, concurrently (None: serially);
        the result is the same for any executor

    Returns
    -------
    SequenceResult
    """
    options = SequenceOptions() if options is None else options
    if not isinstance(matches, SequenceMatches):
        raise ValueError(f"matches: expected SequenceMatches, got {type(matches).__name__}")
    t0 = time.perf_counter()
    n = matches.n_images
    report: dict = {"images": n}
    linking = None
    if n == 2:
        pair = matches.pair(0, 1)
        if pair is None:
            models = []
            report["reason"] = "the pair (0, 1) is not given"
        else:
            models = [orient_pair(pair, matches.cameras, matches.keypoints, options.triplet)]
        blocks = [m.block for m in models if m.success]
    else:
        models = orient_triplets(triplet_inputs(matches), options.triplet, executor)
        report["seconds_triplets"] = round(time.perf_counter() - t0, 4)
        t1 = time.perf_counter()
        linking = link_blocks([m.block for m in models if m.success], options.link, executor)
        report["seconds_linking"] = round(time.perf_counter() - t1, 4)
        blocks = linking.blocks
        report.update(links=linking.links, boundaries=linking.boundaries)
    report["models"] = [{"images": list(m.images), "success": m.success, "reason": m.reason} for m in models]
    covered = set().union(*(set(b.images.tolist()) for b in blocks)) if blocks else set()
    report.update(blocks=[b.images.tolist() for b in blocks], unoriented_images=sorted(set(range(n)) - covered),
                  seconds=round(time.perf_counter() - t0, 4))
    return SequenceResult(blocks, models, linking, report)
