"""Growing the largest model by resection (sfm.orientation.grow) on a synthetic sequence."""

from __future__ import annotations

import numpy as np
import pytest

from sfm.orientation import SequenceMatches, densify_block, sequence_from_scene
from sfm.orientation.block import make_block, normalize_gauge
from sfm.orientation.grow import GrowOptions, drop_images, grow_model
from sfm.orientation.resection import resect_image, with_pair_matches
from sfm.synthetic import SceneOptions, make_scene
from test_resection import pair_matches, relative_errors


@pytest.fixture(scope="module")
def parts():
    """Six images along a path; the sequence's pairs only within images 0-3 and within 4-5 (as if
    the link between them had failed): a model of 0-3 and one of 4-5, each with its true poses."""
    scene = make_scene(SceneOptions(n_cameras=6, n_points=900, layout="sequence", noise_px=0.5,
                                    outlier_fraction=0.02, baseline=3.0), 3)
    full = sequence_from_scene(scene)
    split = SequenceMatches(full.cameras, full.keypoints,
                            {k: p for k, p in full.pairs.items() if (k[0] < 4) == (k[1] < 4)})

    def model(images):
        empty = make_block(images, [scene.camera] * len(images), [scene.cams_from_world[k] for k in images],
                           np.zeros((0, 3)), [], [], [], np.zeros((0, 2)))
        return densify_block(normalize_gauge(empty)[0], split)[0]

    return scene, split, model([0, 1, 2, 3]), model([4, 5])


def _callbacks(scene, matches):
    rng = np.random.default_rng(1)
    state = {"matches": matches}
    calls = []

    def score(u, v):  # the points two images share, as a coarse overlap score would rank them
        return int(np.sum(scene.visible[:, u] & scene.visible[:, v]) // 10)

    def match(uv):
        calls.append(list(uv))
        return [pair_matches(scene, u, v, rng) for u, v in uv]

    def resect(block, v, pairs):
        extended = with_pair_matches(state["matches"], v, pairs)
        new, rep = resect_image(block, v, extended, rng=np.random.default_rng(v))
        if new is not None:
            state["matches"] = extended
        return new, rep

    return score, match, resect, calls


def test_the_other_part_joins_the_largest_model(parts):
    scene, split, big, small = parts
    score, match, resect, calls = _callbacks(scene, split)
    blocks, report = grow_model([big, small], 6, score, match, resect, GrowOptions(partners=2, min_score=1))
    assert len(blocks) == 1 and blocks[0].images.tolist() == [0, 1, 2, 3, 4, 5]
    assert report["added"] == [4, 5]  # 4 overlaps the model most; then 5, which 4 makes reachable
    assert calls[0] == [(3, 4), (2, 4)]  # the best-overlapping partners, the model's image first
    for v in (4, 5):
        entry = report["images"][str(v)]
        assert entry["resection"]["success"] and entry["resection"]["inliers"] >= 20
        rot, centre = relative_errors(scene, blocks[0], v)
        assert 1e-4 < rot < 0.3 and 1e-5 < centre < 0.05
    block = blocks[0]
    assert np.all(np.bincount(block.obs_point) >= 2) and np.all(np.diff(block.images) > 0)


def test_images_without_overlap_are_reported_and_nothing_changes(parts):
    scene, split, big, small = parts
    score, match, resect, calls = _callbacks(scene, split)
    blocks, report = grow_model([big, small], 6, lambda u, v: 0, match, resect, GrowOptions(min_score=5))
    assert blocks[0] is big and blocks[1] is small and report["added"] == [] and calls == []
    assert "no image of the model overlaps it with a score of at least 5 (best 0)" in report["images"]["4"]["reason"]
    same, report = grow_model([big, small], 6, score, match, resect, GrowOptions(enabled=False))
    assert same == [big, small] and report["images"] == {}


def test_drop_images(parts):
    scene, split, big, small = parts
    assert drop_images(big, [5]) is big
    assert drop_images(small, [4]) is None  # one image left: no model
    reduced = drop_images(big, [3])
    assert reduced.images.tolist() == [0, 1, 2] and 3 not in reduced.obs_image
    assert np.all(np.bincount(reduced.obs_point) >= 2)
    with pytest.raises(ValueError, match="partners"):
        GrowOptions(partners=0)
