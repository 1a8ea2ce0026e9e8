"""Torr's Geometric Robust Information Criterion (GRIC) for model selection.

Torr, "An assessment of information criteria for motion model selection", CVPR 1997;
Torr, Fitzgibbon, Zisserman, IJCV 32(1) 1999::

    GRIC = sum_i rho(e_i^2 / sigma^2) + lambda1 * d * n + lambda2 * k
    rho(x) = min(x, lambda3 * (r - d))

with ``r`` the dimension of the data (4 for two-view correspondences), ``d`` the
dimension of the model's manifold, ``k`` its number of parameters, ``n`` the number of
correspondences, ``lambda1 = log r``, ``lambda2 = log(r n)``, ``lambda3 = 2``.
The model with the lowest GRIC explains the data best for its complexity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: (d, k) of the two-view models: essential matrix, homography, pure rotation
MODEL_DIMENSIONS = {"essential": (3, 5), "homography": (2, 8), "rotation": (2, 3)}
DATA_DIMENSION = 4


@dataclass(frozen=True)
class GricTerms:
    """The parts of one GRIC score (the score is their sum)."""

    score: float
    data: float
    dimension_penalty: float
    parameter_penalty: float


def gric(residuals_sq: np.ndarray, sigma: float, d: int, k: int, r: int = DATA_DIMENSION,
         lambda3: float = 2.0) -> GricTerms:
    """GRIC of a model with squared residuals ``residuals_sq : (n,)`` (units of ``sigma`` squared).

    Parameters
    ----------
    residuals_sq : squared geometric (e.g. Sampson) errors of all n correspondences
    sigma : standard deviation of the measurement noise, same units as the residuals
    d, k : dimension of the model manifold and number of model parameters
    r : dimension of the data
    lambda3 : the robust cap on the data term is ``lambda3 * (r - d)``
    """
    e2 = np.asarray(residuals_sq, dtype=np.float64)
    n = len(e2)
    if not sigma > 0:
        raise ValueError(f"sigma: must be > 0, got {sigma}")
    data = float(np.minimum(e2 / sigma**2, lambda3 * (r - d)).sum())
    l1, l2 = math.log(r), math.log(r * max(n, 1))
    return GricTerms(data + l1 * d * n + l2 * k, data, l1 * d * n, l2 * k)
