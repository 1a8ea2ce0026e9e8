"""Generic robust estimation: batched minimal samples, MSAC scoring, local optimisation.

The loop draws minimal samples in batches, solves all of them at once (a minimal
solver returns every root), scores every model with the truncated quadratic loss of
MSAC (Torr & Zisserman 2000), and runs a local optimisation (Chum et al. 2003: here a
non-linear refinement on the inliers, supplied by the estimator) whenever a new best
model appears. It stops when the probability of having drawn at least one all-inlier
sample reaches the requested confidence, computed exactly for samples drawn without
replacement: ``P(all-inlier sample) = prod_{i<m} (k - i) / (n - i)`` for ``k`` inliers
among ``n`` data and samples of size ``m``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from sfm.validation import check_fields_at_least, in_range, positive


@dataclass(frozen=True)
class RansacOptions:
    """Options of :func:`ransac`.

    Attributes
    ----------
    max_error : inlier threshold on the residual, in the estimator's units (pixels for ours)
    confidence : probability of having drawn one all-inlier sample before stopping, in (0, 1)
    min_trials, max_trials : bounds on the number of minimal samples
    batch_size : at most this many minimal samples are solved together; batches start at
        ``min_trials`` (at least 1) and double, so easy problems stop after few samples
    local_optimization : refine every new best model on its inliers
    lo_max_rounds : refine / re-select inliers at most this often per local optimisation
    trials_multiplier : draw this many times the samples the stopping rule asks for: an
        all-inlier sample of noisy data can still give a model far from the best one, and a
        few of them make finding the best one likely (COLMAP uses 3)
    min_inliers : a model needs this many inliers to count as a success; the stopping rule
        assumes at least this many inliers, so hopeless data stop early instead of running
        to ``max_trials``
    preemptive_points : with more data than twice this, the models of a batch are first
        scored on a fixed random subset of this many data (0: off) ...
    preemptive_keep : ... and only this many of the best on the subset are scored on all data
    """

    max_error: float = 1.0
    confidence: float = 0.999
    min_trials: int = 10
    max_trials: int = 10000
    batch_size: int = 32
    local_optimization: bool = True
    lo_max_rounds: int = 2
    trials_multiplier: float = 1.0
    min_inliers: int = 0
    preemptive_points: int = 0
    preemptive_keep: int = 4

    def __post_init__(self) -> None:
        positive("max_error", self.max_error)
        in_range("confidence", self.confidence, 0.0, 1.0, lo_open=True, hi_open=True)
        check_fields_at_least(self, 0, "min_trials", "min_inliers", "preemptive_points")
        check_fields_at_least(self, 1, "batch_size", "lo_max_rounds", "trials_multiplier", "preemptive_keep")
        if int(self.max_trials) < max(1, int(self.min_trials)):
            raise ValueError(f"max_trials: must be >= max(1, min_trials), got {self.max_trials}")


class Estimator(Protocol):
    """What :func:`ransac` needs of a model estimator."""

    sample_size: int
    num_data: int

    def estimate(self, samples: np.ndarray) -> tuple[Any, np.ndarray]:
        """Models of a batch of minimal samples ``(K, sample_size)`` indices.

        Returns the stacked models (an array whose first axis indexes models) and the
        ``(M,)`` index of the sample each comes from (``M`` may be 0).
        """

    def residuals_sq(self, models: Any, subset: np.ndarray | None = None) -> np.ndarray:
        """Squared residuals ``(M, num_data)`` of stacked models on all data, or
        ``(M, len(subset))`` on the data of the index array ``subset``."""

    def refine(self, model: Any, inliers: np.ndarray) -> Any | None:
        """A model refined on the data where ``inliers : (num_data,)`` is True, or None."""


@dataclass
class RansacResult:
    """Outcome of :func:`ransac`.

    Attributes
    ----------
    success : a model with at least ``sample_size`` inliers was found
    model : the best model (one element of the estimator's stack), or None
    inlier_mask : (num_data,) bool
    num_inliers : int
    trials : minimal samples drawn
    score : MSAC score of the model (sum of truncated squared residuals; lower is better)
    lo_runs : local optimisations run
    seconds : wall time
    message : why it failed, empty on success
    """

    success: bool
    model: Any
    inlier_mask: np.ndarray
    num_inliers: int
    trials: int
    score: float
    lo_runs: int = 0
    seconds: float = 0.0
    message: str = ""
    residuals_sq: np.ndarray | None = field(default=None, repr=False)


def required_trials(num_inliers: int, num_data: int, sample_size: int, confidence: float) -> float:
    """Samples needed to draw one all-inlier sample with probability ``confidence``.

    Exact for sampling without replacement; ``inf`` when fewer than ``sample_size``
    inliers exist, 1 when all data are inliers.
    """
    if num_inliers < sample_size or num_data < sample_size:
        return math.inf
    p = 1.0
    for i in range(sample_size):
        p *= (num_inliers - i) / (num_data - i)
    if p >= 1.0:
        return 1.0
    if p <= 0.0:
        return math.inf
    return math.ceil(math.log(1.0 - confidence) / math.log1p(-p))


def draw_samples(rng: np.random.Generator, num_data: int, sample_size: int, count: int) -> np.ndarray:
    """``(count, sample_size)`` indices, each row without repeated indices."""
    if num_data < sample_size:
        raise ValueError(f"num_data: need at least {sample_size} data for a sample, got {num_data}")
    if num_data < 4 * sample_size:  # small sets: sort random keys
        return np.argsort(rng.random((count, num_data)), axis=1)[:, :sample_size]
    samples = rng.integers(0, num_data, size=(count, sample_size))
    while True:
        s = np.sort(samples, axis=1)
        dup = (s[:, 1:] == s[:, :-1]).any(axis=1)
        if not dup.any():
            return samples
        samples[dup] = rng.integers(0, num_data, size=(int(dup.sum()), sample_size))


def _take(models: Any, j: int) -> Any:
    return models[j]


def ransac(estimator: Estimator, options: RansacOptions, rng: np.random.Generator) -> RansacResult:
    """Robustly estimate a model with MSAC scoring and local optimisation.

    Parameters
    ----------
    estimator : an :class:`Estimator` over ``estimator.num_data`` data
    options : :class:`RansacOptions`
    rng : seeded generator; the same seed and data give the same result

    Returns
    -------
    :class:`RansacResult`
    """
    t_start = time.perf_counter()
    n, m = int(estimator.num_data), int(estimator.sample_size)
    thr2 = float(options.max_error) ** 2
    if n < m:
        return RansacResult(False, None, np.zeros(n, bool), 0, 0, math.inf,
                            message=f"{n} data, but a minimal sample needs {m}")
    best_model, best_score, best_r2 = None, math.inf, None
    needed, trials, lo_runs = math.inf, 0, 0

    def score_of(r2: np.ndarray) -> np.ndarray:
        return np.minimum(r2, thr2).sum(axis=-1)

    preempt = int(options.preemptive_points)
    subset = np.sort(rng.choice(n, preempt, replace=False)) if 0 < 2 * preempt < n else None

    while trials < options.max_trials and (trials < options.min_trials or trials < needed):
        remaining = min(options.max_trials, max(options.min_trials, needed)) - trials
        count = int(max(1, min(options.batch_size, remaining, max(options.min_trials, trials))))
        models, _ = estimator.estimate(draw_samples(rng, n, m, count))
        trials += count
        if len(models) == 0:
            continue
        if subset is not None and len(models) > options.preemptive_keep:
            keep = np.argsort(score_of(estimator.residuals_sq(models, subset)), kind="stable")
            models = models[np.sort(keep[: options.preemptive_keep])]
        r2 = estimator.residuals_sq(models)
        scores = score_of(r2)
        j = int(np.argmin(scores))
        if not scores[j] < best_score:
            continue
        best_model, best_score, best_r2 = _take(models, j), float(scores[j]), r2[j]
        if options.local_optimization:
            for _ in range(options.lo_max_rounds):
                inliers = best_r2 < thr2
                if inliers.sum() <= m:
                    break
                refined = estimator.refine(best_model, inliers)
                lo_runs += 1
                if refined is None:
                    break
                r2_ref = estimator.residuals_sq(refined[None] if isinstance(refined, np.ndarray) else [refined])[0]
                s_ref = float(score_of(r2_ref))
                if not s_ref < best_score * (1.0 - 1e-9):
                    break
                best_model, best_score, best_r2 = refined, s_ref, r2_ref
        k_best = max(int((best_r2 < thr2).sum()), int(options.min_inliers))
        needed = options.trials_multiplier * required_trials(k_best, n, m, options.confidence)

    if best_model is None:
        return RansacResult(False, None, np.zeros(n, bool), 0, trials, math.inf, lo_runs,
                            time.perf_counter() - t_start, "no minimal sample gave a model")
    inliers = best_r2 < thr2
    k = int(inliers.sum())
    ok = k >= max(m, int(options.min_inliers))
    return RansacResult(ok, best_model, inliers, k, trials, best_score, lo_runs, time.perf_counter() - t_start,
                        "" if ok else f"best model has only {k} inliers", best_r2)
