"""The order of a sequence from the overlap of its images (:mod:`sfm.orientation.ordering`)."""

import numpy as np
import pytest

from datasets import FOUNTAIN_SAMPLE
from matching.image_io import load_image
from matching.pairs import prepare_image
from sfm.orientation.ordering import (OrderOptions, as_ring, best_path, check_mode, choose_order, link_costs,
                                      order_from_scores, overlap_scores, path_cost, ring_pairs)
from sfm.orientation.triplets import TripletOptions, snap_keypoints
from sfm.reconstruct import ReconstructOptions
from sfm.render import RenderOptions, render_sequence


def _ring_scores(n, rng, strong=45.0, second=15.0, chance=9.0):
    """Scores of a ring of n views in ring order: neighbours strong, second neighbours weaker, chance else."""
    k = np.arange(n)
    d = np.abs(k[:, None] - k[None, :])
    d = np.minimum(d, n - d)
    score = np.where(d == 1, strong, np.where(d == 2, second, chance)) + rng.integers(-3, 4, (n, n))
    score = np.triu(score, 1)
    score = score + score.T
    np.fill_diagonal(score, 0)
    return score.astype(float), d


def _links(order, d):
    return [int(d[a, b]) for a, b in zip(order[:-1], order[1:])]


def test_best_path_finds_the_ring_in_a_shuffled_order():
    rng = np.random.default_rng(1)
    score, d = _ring_scores(14, rng)
    perm = rng.permutation(14)  # image v of the shuffled names is view perm[v] of the ring
    shuffled, dist = score[np.ix_(perm, perm)], d[np.ix_(perm, perm)]
    decision = order_from_scores(shuffled, "auto")
    assert decision.chosen == "overlap" and decision.ring
    assert sorted(decision.order) == list(range(14))
    assert _links(decision.order, dist) == [1] * 13 and dist[decision.order[-1], decision.order[0]] == 1
    # the name order costs about five times as much; the path is the cheapest the solver knows
    assert 3.0 < decision.cost["name"] / decision.cost["overlap"] < 10.0
    cost = link_costs(shuffled)
    assert path_cost(decision.order, cost) == pytest.approx(decision.cost["chosen"], abs=1e-4)
    # the same result whatever the start: deterministic
    assert order_from_scores(shuffled, "auto").order == decision.order


def test_auto_keeps_a_good_name_order():
    rng = np.random.default_rng(2)
    n = 12
    k = np.arange(n)
    d = np.abs(k[:, None] - k[None, :])
    score = np.where(d == 1, 40.0, np.where(d == 2, 20.0, 9.0)) + rng.integers(-3, 4, (n, n))
    score = np.triu(score, 1) + np.triu(score, 1).T
    decision = order_from_scores(score, "auto")
    assert decision.chosen == "name" and decision.order == list(range(n)) and not decision.ring
    assert decision.cost["name"] <= 1.25 * decision.cost["overlap"]
    # a ring in name order is kept, cut at its weakest link
    ring, dist = _ring_scores(n, rng)
    ring[5, 6] = ring[6, 5] = 12.0
    decision = order_from_scores(ring, "auto")
    assert decision.chosen == "name" and decision.ring and decision.order == [6, 7, 8, 9, 10, 11, 0, 1, 2, 3, 4, 5]
    assert order_from_scores(ring, "name").order == decision.order


def test_as_ring_and_ring_pairs():
    score = np.full((6, 6), 9.0)
    for i in range(6):
        score[i, (i + 1) % 6] = score[(i + 1) % 6, i] = 40.0
    score[2, 3] = score[3, 2] = 20.0
    order, ring = as_ring([0, 1, 2, 3, 4, 5], score, OrderOptions())
    assert ring and order == [3, 4, 5, 0, 1, 2]
    score[5, 0] = score[0, 5] = 9.0  # the closing pair at the chance level: no ring
    assert as_ring([0, 1, 2, 3, 4, 5], score, OrderOptions()) == ([0, 1, 2, 3, 4, 5], False)
    assert ring_pairs(6, 2) == [(0, 4), (0, 5), (1, 5)]
    assert ring_pairs(6, 1) == [(0, 5)]
    assert best_path(np.zeros((2, 2))) == [0, 1]


def test_options_are_validated():
    with pytest.raises(ValueError, match="max_points"):
        OrderOptions(max_points=2)
    with pytest.raises(ValueError, match="patch_size"):
        OrderOptions(patch_size=14)
    with pytest.raises(ValueError, match="auto_margin"):
        OrderOptions(auto_margin=-0.1)
    with pytest.raises(ValueError, match="order"):
        check_mode("random")
    with pytest.raises(ValueError, match="order"):
        ReconstructOptions(order="random")
    with pytest.raises(ValueError, match="ordering"):
        ReconstructOptions(ordering="overlap")
    with pytest.raises(ValueError, match="chain_min_points"):
        TripletOptions(chain_min_points=0)
    with pytest.raises(ValueError, match="score"):
        order_from_scores(np.zeros((3, 4)))


def test_snap_keypoints_joins_mutual_nearest_within_the_tolerance():
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [0.8, 0.0], [10.0, 2.5], [20.3, 0.0], [21.0, 0.0]])
    moving = np.array([3, 4, 5, 6])  # LSM positions of one pair
    fixed = np.array([0, 1, 2])  # Förstner points of the other
    out, changed = snap_keypoints(moving, fixed, xy, 1.5)
    # 3 -> 0 (0.8 px), 4 stays (2.5 px), 5 -> 2 (0.3 px, the nearer of 5 and 6), 6 stays (not mutual)
    assert out.tolist() == [0, 4, 2, 6] and changed == 2
    assert snap_keypoints(moving, fixed, xy, 0.0)[0].tolist() == moving.tolist()


@pytest.fixture(scope="module")
def rendered():
    textures = [load_image(FOUNTAIN_SAMPLE / "images" / n).gray for n in ("0002.jpg", "0004.jpg", "0006.jpg")]
    seq = render_sequence(textures, RenderOptions(images=6), rng=7)
    return seq, [prepare_image(im) for im in seq.images]


def test_overlap_order_of_shuffled_rendered_views(rendered):
    seq, features = rendered
    perm = [3, 0, 5, 1, 4, 2]  # the files in name order are these views of the sequence
    feats = [features[v] for v in perm]
    names = [f"img{k}.png" for k in range(6)]
    result = choose_order(feats, [seq.camera] * 6, names, "auto")
    assert result.chosen == "overlap" and not result.ring
    views = [perm[v] for v in result.order]
    assert views in ([0, 1, 2, 3, 4, 5], [5, 4, 3, 2, 1, 0])
    rep = result.report
    assert rep["order"] == [names[v] for v in result.order] and rep["level"] == 1 and rep["duplicates"] == []
    assert len(rep["scores"]) == 15 and rep["seconds"] > 0
    # neighbours overlap most: tens of inliers, more than the views three apart
    links = rep["neighbour_scores"]
    assert min(links) >= 20
    s = result.scores.score
    assert all(s[a, b] < min(links) for a in range(6) for b in range(6) if abs(perm[a] - perm[b]) >= 4)
    # the name order: requested, or too many images for auto
    assert choose_order(feats, [seq.camera] * 6, names, "name").order == list(range(6))
    few = choose_order(feats, [seq.camera] * 6, names, "auto", OrderOptions(max_images=5))
    assert few.chosen == "name" and few.order == list(range(6)) and few.scores is None


def test_a_view_taken_twice_scores_zero(rendered):
    seq, features = rendered
    feats = [features[0], features[1], features[1], features[2]]
    scores = overlap_scores(feats, [seq.camera] * 4)
    assert scores.duplicates == [(1, 2)] and scores.score[1, 2] == 0
    assert scores.pairs[(1, 2)].inliers > 50 and scores.pairs[(1, 2)].shift_px < 0.1
    assert scores.score[0, 1] == scores.score[0, 2] > 20
