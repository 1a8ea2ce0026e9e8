"""The camera-centre covariance propagated from a pose-increment covariance."""

import numpy as np

from sfm.bundle.covariance import center_covariance, center_jacobian
from sfm.geometry.rigid import Rigid3, so3_exp


def _moved(pose: Rigid3, d: np.ndarray) -> Rigid3:
    """The pose after the increment ``d = (dw, dt)`` (``R <- exp(dw) R``, ``t <- t + dt``)."""
    return Rigid3(so3_exp(d[:3]) @ pose.rotation, pose.translation + d[3:])


def _random_pose(rng: np.random.Generator) -> Rigid3:
    return Rigid3(so3_exp(rng.normal(0.0, 1.0, 3)), rng.normal(0.0, 3.0, 3))


def test_center_jacobian_against_central_differences():
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = _random_pose(rng)
        J = center_jacobian(pose)
        h = 1e-6
        fd = np.column_stack([(_moved(pose, h * e).center - _moved(pose, -h * e).center) / (2 * h) for e in np.eye(6)])
        np.testing.assert_allclose(J, fd, atol=1e-7)


def test_center_covariance_against_monte_carlo():
    rng = np.random.default_rng(1)
    pose = _random_pose(rng)
    L = rng.normal(0.0, 1e-3, (6, 6))
    cov6 = L @ L.T
    predicted = center_covariance(pose, cov6)
    d = rng.multivariate_normal(np.zeros(6), cov6, 20000)
    centres = np.array([_moved(pose, x).center for x in d])
    sample = np.cov(centres.T)
    scale = np.sqrt(np.outer(np.diag(predicted), np.diag(predicted)))
    assert np.abs(sample - predicted).max() / scale.max() < 0.05
    assert np.all(np.linalg.eigvalsh(predicted) > 0)
