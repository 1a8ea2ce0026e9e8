"""Robust losses on squared residuals, in the convention of Ceres.

A loss ``rho`` acts on the squared residual ``s = r^2``; the cost of a problem is
``0.5 * sum(rho(s_i))`` and iteratively reweighted least squares uses the weights
``rho'(s_i)``. Every loss here has ``rho(s) ~ s`` for small ``s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfm.validation import positive


class TrivialLoss:
    """Least squares: ``rho(s) = s``."""

    def rho(self, s: np.ndarray) -> np.ndarray:
        return np.asarray(s, dtype=np.float64)

    def weight(self, s: np.ndarray) -> np.ndarray:
        return np.ones_like(np.asarray(s, dtype=np.float64))


@dataclass(frozen=True)
class CauchyLoss:
    """``rho(s) = c^2 log(1 + s / c^2)`` with scale ``c`` in the residuals' units."""

    scale: float

    def __post_init__(self) -> None:
        positive("scale", self.scale)

    def rho(self, s: np.ndarray) -> np.ndarray:
        c2 = self.scale**2
        return c2 * np.log1p(np.asarray(s) / c2)

    def weight(self, s: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.asarray(s) / self.scale**2)


@dataclass(frozen=True)
class HuberLoss:
    """``rho(s) = s`` for ``s <= c^2``, else ``2 c sqrt(s) - c^2``."""

    scale: float

    def __post_init__(self) -> None:
        positive("scale", self.scale)

    def rho(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        c = self.scale
        return np.where(s <= c * c, s, 2.0 * c * np.sqrt(s) - c * c)

    def weight(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        c = self.scale
        return np.where(s <= c * c, 1.0, c / np.sqrt(np.maximum(s, c * c)))
