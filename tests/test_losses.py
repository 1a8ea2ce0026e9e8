"""Robust losses: values, IRLS weights as derivatives, small-residual behaviour."""

import numpy as np
import pytest

from sfm.estimators.losses import CauchyLoss, HuberLoss, TrivialLoss


@pytest.mark.parametrize("loss", [TrivialLoss(), CauchyLoss(0.7), HuberLoss(1.3)])
def test_weight_is_the_derivative_and_small_residuals_are_least_squares(loss):
    s = np.linspace(0.01, 20.0, 200)
    h = 1e-6
    np.testing.assert_allclose(loss.weight(s), (loss.rho(s + h) - loss.rho(s - h)) / (2 * h), rtol=1e-6, atol=1e-9)
    tiny = np.array([1e-10, 1e-8])
    np.testing.assert_allclose(loss.rho(tiny), tiny, rtol=1e-6)


def test_cauchy_and_huber_values():
    assert CauchyLoss(2.0).rho(np.array([4.0]))[0] == pytest.approx(4.0 * np.log(2.0))
    assert HuberLoss(1.0).rho(np.array([9.0]))[0] == pytest.approx(2 * 3 - 1)
    assert HuberLoss(1.0).weight(np.array([0.25, 4.0])).tolist() == pytest.approx([1.0, 0.5])
    with pytest.raises(ValueError, match="scale"):
        CauchyLoss(0.0)
