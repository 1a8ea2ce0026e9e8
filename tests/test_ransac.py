"""The generic robust estimator: stopping rule, control flow, local optimisation."""

import math

import numpy as np
import pytest

from sfm.estimators.ransac import RansacOptions, draw_samples, ransac, required_trials


class MeanEstimator:
    """1-D data; a model is a value; a minimal sample of two gives its mean."""

    sample_size = 2

    def __init__(self, data, exact=None, offset=0.0):
        self.data = np.asarray(data, dtype=float)
        self.num_data = len(self.data)
        self.exact = exact  # if set, every sample gives this model (plus offset)
        self.offset = offset
        self.refined = 0

    def estimate(self, samples):
        if self.exact is not None:
            return np.full(len(samples), self.exact + self.offset), np.arange(len(samples))
        return self.data[samples].mean(axis=1), np.arange(len(samples))

    def residuals_sq(self, models, subset=None):
        data = self.data if subset is None else self.data[subset]
        return (np.asarray(models, dtype=float)[:, None] - data[None]) ** 2

    def refine(self, model, inliers):
        self.refined += 1
        return np.float64(self.data[inliers].mean())


def test_required_trials_by_hand():
    # 6 inliers of 10, samples of 2: P = 6/10 * 5/9 = 1/3; log(0.01) / log(2/3) = 11.36
    assert required_trials(6, 10, 2, 0.99) == 12
    assert required_trials(10, 10, 2, 0.99) == 1
    assert required_trials(1, 10, 2, 0.99) == math.inf
    # drawn without replacement, an all-inlier sample is less likely than k^m / n^m suggests
    with_repl = math.ceil(math.log(0.001) / math.log(1 - 0.5**5))
    assert required_trials(500, 1000, 5, 0.999) == 220 > with_repl == 218
    assert required_trials(5, 10, 5, 0.999) == math.ceil(math.log(0.001) / math.log(1 - 1 / 252))


def test_stops_exactly_at_the_required_number():
    data = np.r_[np.zeros(60), np.linspace(5, 50, 40)]
    est = MeanEstimator(data, exact=0.0)
    opts = RansacOptions(max_error=0.5, confidence=0.99, min_trials=0, batch_size=1, local_optimization=False)
    res = ransac(est, opts, np.random.default_rng(0))
    assert res.success and res.num_inliers == 60
    assert res.trials == required_trials(60, 100, 2, 0.99)


def test_min_and_max_trials():
    data = np.linspace(0, 100, 50)  # no two points within the threshold of a common model
    est = MeanEstimator(data, exact=1000.0)
    res = ransac(est, RansacOptions(max_error=0.1, max_trials=37, batch_size=8), np.random.default_rng(1))
    assert not res.success and res.trials == 37 and res.num_inliers == 0
    est = MeanEstimator(np.zeros(20), exact=0.0)
    res = ransac(est, RansacOptions(max_error=0.1, min_trials=25, batch_size=4, local_optimization=False),
                 np.random.default_rng(1))
    assert res.success and res.trials == 25


def test_local_optimisation_improves_the_model():
    rng = np.random.default_rng(2)
    data = np.r_[rng.normal(0, 0.1, 200), rng.uniform(10, 20, 50)]
    est = MeanEstimator(data, exact=0.0, offset=0.05)  # every sample gives a biased model
    res = ransac(est, RansacOptions(max_error=0.3), np.random.default_rng(3))
    assert res.lo_runs >= 1 and est.refined >= 1
    inl_mean = data[np.abs(data) < 0.3].mean()
    assert abs(res.model - inl_mean) < 1e-3 < abs(0.05 - inl_mean)


def test_same_seed_same_result():
    rng = np.random.default_rng(4)
    data = np.r_[rng.normal(3, 0.1, 100), rng.uniform(-50, 50, 100)]
    a = ransac(MeanEstimator(data), RansacOptions(max_error=0.3), np.random.default_rng(9))
    b = ransac(MeanEstimator(data), RansacOptions(max_error=0.3), np.random.default_rng(9))
    assert a.model == b.model and a.trials == b.trials and np.array_equal(a.inlier_mask, b.inlier_mask)
    assert abs(a.model - 3.0) < 0.05


def test_samples_have_no_repeats():
    for n in (5, 12, 1000):
        s = draw_samples(np.random.default_rng(n), n, 5, 500)
        assert s.shape == (500, 5) and s.min() >= 0 and s.max() < n
        srt = np.sort(s, axis=1)
        assert not (srt[:, 1:] == srt[:, :-1]).any()
    with pytest.raises(ValueError, match="num_data"):
        draw_samples(np.random.default_rng(0), 4, 5, 1)


@pytest.mark.parametrize("field, value", [("max_error", 0.0), ("confidence", 1.0), ("confidence", 0.0),
                                          ("max_trials", 0), ("batch_size", 0), ("min_trials", -1)])
def test_options_validated(field, value):
    with pytest.raises(ValueError, match=field):
        RansacOptions(**{field: value})


def test_min_inliers_stops_hopeless_data_early():
    data = np.linspace(0, 100, 40)  # nothing consistent: no model has more than 2 inliers
    est = MeanEstimator(data)
    opts = RansacOptions(max_error=0.01, confidence=0.99, min_inliers=20, max_trials=10_000, batch_size=1,
                         local_optimization=False)
    res = ransac(est, opts, np.random.default_rng(0))
    assert not res.success
    assert res.trials == required_trials(20, 40, 2, 0.99) < 10_000


def test_trials_multiplier_scales_the_stopping_rule():
    data = np.r_[np.zeros(60), np.linspace(5, 50, 40)]
    opts = RansacOptions(max_error=0.5, confidence=0.99, min_trials=0, batch_size=1, local_optimization=False,
                         trials_multiplier=3.0)
    res = ransac(MeanEstimator(data, exact=0.0), opts, np.random.default_rng(0))
    assert res.trials == 3 * required_trials(60, 100, 2, 0.99)


def test_preemptive_scoring_keeps_the_right_model():
    rng = np.random.default_rng(6)
    data = np.r_[rng.normal(7.0, 0.05, 300), rng.uniform(-100, 100, 700)]
    full = ransac(MeanEstimator(data), RansacOptions(max_error=0.2, max_trials=400), np.random.default_rng(1))
    pre = ransac(MeanEstimator(data), RansacOptions(max_error=0.2, max_trials=400, preemptive_points=100,
                                                    preemptive_keep=2), np.random.default_rng(1))
    assert abs(full.model - 7.0) < 0.02 and abs(pre.model - 7.0) < 0.02
    assert abs(pre.num_inliers - full.num_inliers) <= 3
