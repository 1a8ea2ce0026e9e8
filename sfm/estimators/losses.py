"""Robust loss functions with Ceres' definitions, so that costs compare one to one.

Used by the relative-pose refinement and the bundle adjustment. The cost of a problem is ``0.5 * sum_i rho(s_i)`` with ``s_i = |r_i|^2`` the squared
norm of the (whitened) residual 2-vector of observation ``i``, as in Ceres
(``ceres::LossFunction``) and so in ``pycolmap.bundle_adjustment``. With ``a`` the scale
(``loss_function_scale`` in pycolmap), ``b = a^2``:

- ``trivial``: ``rho(s) = s``
- ``huber``: ``rho(s) = s`` for ``s <= b``, else ``2 a sqrt(s) - b``
- ``soft_l1``: ``rho(s) = 2 b (sqrt(1 + s / b) - 1)``
- ``cauchy``: ``rho(s) = b log(1 + s / b)``

All four have ``rho'' <= 0``, where Ceres' corrector reduces to scaling residual and Jacobian
by ``sqrt(rho'(s))``: the Gauss-Newton model is iteratively reweighted least squares with
weights ``rho'(s)``, which is what :mod:`sfm.bundle.solver` does too.
"""

from __future__ import annotations

import numpy as np

from sfm.validation import positive

LOSSES = ("trivial", "huber", "soft_l1", "cauchy")
#: Smallest weight ``rho'`` (Ceres' ``std::numeric_limits<double>::min()``).
_MIN_WEIGHT = np.finfo(np.float64).tiny


def check_loss(name: str, scale: float) -> tuple[str, float]:
    """A valid ``(loss, scale)``; ValueError naming ``loss`` or ``loss_scale`` otherwise."""
    if name not in LOSSES:
        raise ValueError(f"loss: must be one of {LOSSES}, got {name!r}")
    return name, positive("loss_scale", scale)


def evaluate_loss(name: str, scale: float, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``rho(s)`` and ``rho'(s)`` of squared residual norms ``s : (N,)`` (dimensionless)."""
    if name == "trivial":
        return s.copy(), np.ones_like(s)
    b = scale * scale
    if name == "huber":
        outer = s > b
        root = np.sqrt(np.where(outer, s, b))
        rho = np.where(outer, 2.0 * scale * root - b, s)
        weight = np.where(outer, np.maximum(_MIN_WEIGHT, scale / root), 1.0)
        return rho, weight
    inner = 1.0 + s / b
    if name == "soft_l1":
        root = np.sqrt(inner)
        return 2.0 * b * (root - 1.0), np.maximum(_MIN_WEIGHT, 1.0 / root)
    return b * np.log(inner), np.maximum(_MIN_WEIGHT, 1.0 / inner)
