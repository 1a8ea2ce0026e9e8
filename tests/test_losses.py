"""Robust losses: values, IRLS weights as derivatives, small-residual behaviour."""

import numpy as np
import pytest

from sfm.estimators.losses import LOSSES, check_loss, evaluate_loss


@pytest.mark.parametrize("name", LOSSES)
def test_weight_is_the_derivative_and_small_residuals_are_least_squares(name):
    s = np.linspace(0.01, 20.0, 200)
    h = 1e-6
    rho, weight = evaluate_loss(name, 1.3, s)
    numeric = (evaluate_loss(name, 1.3, s + h)[0] - evaluate_loss(name, 1.3, s - h)[0]) / (2 * h)
    away = np.abs(s - 1.3**2) > 1e-3  # Huber's kink
    np.testing.assert_allclose(weight[away], numeric[away], rtol=1e-6, atol=1e-9)
    tiny = np.array([1e-6, 1e-4])
    np.testing.assert_allclose(evaluate_loss(name, 1.3, tiny)[0], tiny, rtol=1e-4)


def test_values_by_hand():
    assert evaluate_loss("cauchy", 2.0, np.array([4.0]))[0][0] == pytest.approx(4.0 * np.log(2.0))
    assert evaluate_loss("huber", 1.0, np.array([9.0]))[0][0] == pytest.approx(2 * 3 - 1)
    assert evaluate_loss("huber", 1.0, np.array([0.25, 4.0]))[1].tolist() == pytest.approx([1.0, 0.5])
    with pytest.raises(ValueError, match="loss_scale"):
        check_loss("cauchy", 0.0)
    with pytest.raises(ValueError, match="loss"):
        check_loss("tukey", 1.0)
