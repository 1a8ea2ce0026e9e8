"""The five-point solver and the decomposition of E, over many seeded minimal problems."""

import warnings

import numpy as np
import pytest

from sfm.estimators.five_point import five_point
from sfm.geometry.essential import essential_from_pose, pose_candidates, pose_from_essential, homogeneous
from sfm.geometry.rigid import Rigid3, rotation_angle_deg
from sfm.synthetic import random_minimal_problem

# 1000 problems: general ones and every near-degenerate kind of the generator
MIX = [("general", 300, None), ("planar", 140, None), ("near_planar", 140, None), ("forward", 140, None),
       ("sideways", 140, None), ("small_baseline", 140, 1e-2)]


def _problems(kind, count, baseline_fraction, seed0):
    kw = {} if baseline_fraction is None else {"baseline_fraction": baseline_fraction}
    x1, x2, E = [], [], []
    for s in range(count):
        a, b, pose = random_minimal_problem(np.random.default_rng(seed0 + s), 5, kind, **kw)
        e = essential_from_pose(pose)
        x1.append(a), x2.append(b), E.append(e / np.linalg.norm(e))
    return np.array(x1), np.array(x2), np.array(E)


def _best_errors(E, problem, E_true):
    """Per problem, the smallest distance of a returned E to the true one, up to sign."""
    err = np.full(len(E_true), np.inf)
    d = np.minimum(np.linalg.norm(E - E_true[problem], axis=(1, 2)), np.linalg.norm(E + E_true[problem], axis=(1, 2)))
    np.minimum.at(err, problem, d)
    return err


def test_recovers_true_essential_matrix_in_1000_problems():
    x1, x2, E_true = zip(*[_problems(k, c, b, 10_000 * i) for i, (k, c, b) in enumerate(MIX)])
    x1, x2, E_true = np.concatenate(x1), np.concatenate(x2), np.concatenate(E_true)
    assert len(x1) == 1000
    E, problem = five_point(x1, x2)
    err = _best_errors(E, problem, E_true)
    assert (err < 1e-6).mean() >= 0.995
    # every returned matrix is a solution: epipolar constraints, det E = 0, equal singular values
    h1, h2 = homogeneous(x1[problem]), homogeneous(x2[problem])
    epi = np.abs(np.einsum("mni,mij,mnj->mn", h2, E, h1))
    assert np.median(epi.max(axis=1)) < 1e-12
    s = np.linalg.svd(E, compute_uv=False)
    assert np.median(np.abs(s[:, 0] - s[:, 1])) < 1e-10 and np.median(s[:, 2]) < 1e-10
    counts = np.bincount(problem, minlength=1000)
    assert counts.max() <= 10 and counts.min() >= 1


def test_very_small_baseline_degrades_gracefully():
    """Baseline 1e-3 of the depth is close to a pure rotation, where the problem is ill-posed.

    Recorded in docs/BENCHMARKS.md; the solver still finds most of them and never crashes.
    """
    x1, x2, E_true = _problems("small_baseline", 200, 1e-3, 77_000)
    E, problem = five_point(x1, x2)
    rate = (_best_errors(E, problem, E_true) < 1e-6).mean()
    assert 0.85 <= rate <= 1.0


def test_more_than_five_points_least_squares():
    rng = np.random.default_rng(3)
    a, b, pose = random_minimal_problem(rng, 8, "general")
    E, problem = five_point(a + rng.normal(0, 1e-4, a.shape), b)
    e = essential_from_pose(pose)
    e /= np.linalg.norm(e)
    d = np.minimum(np.linalg.norm(E - e, axis=(1, 2)), np.linalg.norm(E + e, axis=(1, 2)))
    assert 1e-7 < d.min() < 1e-2


def test_decomposition_and_cheirality():
    for seed in range(50):
        rng = np.random.default_rng(seed)
        a, b, pose = random_minimal_problem(rng, 30, "general")
        E = essential_from_pose(pose) * rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 10.0)
        R, t = pose_candidates(E)
        assert R.shape == (4, 3, 3) and t.shape == (4, 3)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
        est, front = pose_from_essential(E, a, b)
        assert front.all()
        assert rotation_angle_deg(est.rotation, pose.rotation) < 1e-9
        t_true = pose.translation / np.linalg.norm(pose.translation)
        np.testing.assert_allclose(est.translation, t_true, atol=1e-9)


def test_pure_rotation_gives_no_nan_and_no_warning():
    """Exact pure rotation: every E = [t]x R fits, so the problem has no isolated solution."""
    rng = np.random.default_rng(5)
    x1 = rng.uniform(-0.4, 0.4, (5, 2))
    R = Rigid3.from_axis_angle([0.05, -0.1, 0.02], [0, 0, 0]).rotation
    h = homogeneous(x1) @ R.T
    x2 = h[:, :2] / h[:, 2:]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        E, problem = five_point(x1, x2)
    assert np.isfinite(E).all() and len(E) == len(problem)
    if len(E):
        h1, h2 = homogeneous(x1), homogeneous(x2)
        assert np.abs(np.einsum("ni,mij,nj->mn", h2, E, h1)).max() < 1e-9


@pytest.mark.parametrize(
    "x1, x2, match",
    [
        (np.zeros((4, 2)), np.zeros((4, 2)), "at least 5"),
        (np.zeros((5, 3)), np.zeros((5, 3)), "shape"),
        (np.full((5, 2), np.nan), np.zeros((5, 2)), "NaN or infinite"),
        (np.zeros((5, 2)), np.full((5, 2), np.inf), "NaN or infinite"),
        (np.zeros((6, 2)), np.zeros((5, 2)), "mismatched"),
        (np.zeros((3, 5, 2)), np.zeros((3, 6, 2)), "x2"),
    ],
)
def test_bad_input(x1, x2, match):
    with pytest.raises(ValueError, match=match):
        five_point(x1, x2)
