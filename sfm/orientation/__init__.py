"""Orientation of image sequences after Mayer (2008): calibrated triplets and hierarchical linking.

The core works on keypoints and correspondences, not on images, so that it runs on synthetic
scenes as on real matches:

- :mod:`sfm.orientation.inputs`: :class:`Keypoints` per image, :class:`PairCorrespondences`
  per pair, :class:`SequenceMatches`; :func:`from_pair_matches` (the matches of
  :mod:`matching.pairs`, with the keypoint-identity rule) and :func:`sequence_from_scene`
  (synthetic scenes)
- :mod:`sfm.orientation.tracks`: nodes (image, keypoint), three-view tracks, shared points
- :mod:`sfm.orientation.block`: :class:`Block` (the oriented model and its datum) and its
  robust bundle adjustment :func:`adjust_block`
- :mod:`sfm.orientation.triplets`: :func:`orient_triplet`, :func:`orient_triplets` (through
  any executor, reproducibly), :func:`orient_pair`, :func:`estimate_scale` (the relative scale
  of a triplet from precision-weighted distance ratios)
- :mod:`sfm.orientation.linking`: :func:`link_two`, :func:`link_blocks` (triplets to
  quadruples, sextuples, ten-tuples, ...)
- :mod:`sfm.orientation.sequence`: :func:`orient_sequence`, all of it for an ordered sequence
- :mod:`sfm.orientation.ordering`: :func:`~sfm.orientation.ordering.choose_order`, the sequence
  order from the overlap of the images (all pairs scored on a coarse level, a travelling-salesman
  path, rings); it works on the prepared images of :mod:`matching.pairs`, so it is imported from
  its module, not from this package
- :mod:`sfm.orientation.densify`: :func:`densify_block`, all points of an oriented block from
  every pair's correspondences (tracks of two and more images, one physical point per track)

Example::

    from sfm.orientation import SequenceOptions, TripletOptions, orient_sequence, sequence_from_scene
    result = orient_sequence(sequence_from_scene(scene), SequenceOptions(triplet=TripletOptions(...)))
    result.blocks[0].poses, result.blocks[0].points, result.report
"""

from sfm.orientation.block import AdjustOptions, AdjustResult, Block, adjust_block
from sfm.orientation.densify import DensifyOptions, densify_block
from sfm.orientation.inputs import Keypoints, PairCorrespondences, SequenceMatches, from_pair_matches, sequence_from_scene
from sfm.orientation.linking import LinkOptions, LinkResult, Linking, link_blocks, link_two
from sfm.orientation.sequence import SequenceOptions, SequenceResult, orient_sequence
from sfm.orientation.triplets import (
    ScaleEstimate,
    TripletInput,
    TripletModel,
    TripletOptions,
    orient_pair,
    orient_triplet,
    estimate_scale,
    orient_triplets,
    triplet_inputs,
)

__all__ = [
    "AdjustOptions",
    "AdjustResult",
    "Block",
    "DensifyOptions",
    "Keypoints",
    "LinkOptions",
    "LinkResult",
    "Linking",
    "PairCorrespondences",
    "SequenceMatches",
    "SequenceOptions",
    "ScaleEstimate",
    "SequenceResult",
    "TripletInput",
    "TripletModel",
    "TripletOptions",
    "adjust_block",
    "densify_block",
    "estimate_scale",
    "from_pair_matches",
    "link_blocks",
    "link_two",
    "orient_pair",
    "orient_sequence",
    "orient_triplet",
    "orient_triplets",
    "sequence_from_scene",
    "triplet_inputs",
]
