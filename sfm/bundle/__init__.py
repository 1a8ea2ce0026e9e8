"""Robust sparse bundle adjustment with sigma_0 and covariances.

- :class:`BundleProblem` (:mod:`sfm.bundle.problem`): cameras, poses, points, observations
- :func:`bundle_adjust`, :class:`BundleOptions`, :class:`BundleResult` (:mod:`sfm.bundle.solver`)
- :class:`BundleCovariance` (:mod:`sfm.bundle.covariance`), :class:`Gauge` (:mod:`sfm.bundle.gauge`)
- conversion to and from ``pycolmap.Reconstruction`` and the same problem solved by pycolmap
  (:mod:`sfm.bundle.colmap_io`)

Example::

    from sfm.bundle import BundleOptions, BundleProblem, bundle_adjust
    problem = BundleProblem(cameras=(camera,), image_camera=np.zeros(V, int), poses=poses,
                            points=X, image_index=img, point_index=pt, pixels=xy,
                            covariances=cov)              # cov: (N, 2, 2) px^2, or None
    result = bundle_adjust(problem, BundleOptions(loss="cauchy", outlier_threshold=4.0,
                                                  compute_covariance=True))
    result.sigma0, result.rms_px, result.num_outliers, result.gauge.description
    result.problem.poses, result.covariance.poses      # (V, 6, 6) of (dw, dt), in that gauge
"""

from sfm.bundle.colmap_io import ColmapIds, ColmapRun, colmap_bundle_adjust, colmap_pose_covariances, from_pycolmap, to_pycolmap
from sfm.bundle.covariance import BundleCovariance
from sfm.bundle.gauge import GAUGES, Gauge
from sfm.estimators.losses import LOSSES
from sfm.bundle.problem import BundleProblem, perturb_problem, problem_from_scene
from sfm.bundle.solver import BundleOptions, BundleResult, bundle_adjust

__all__ = [
    "GAUGES",
    "LOSSES",
    "BundleCovariance",
    "BundleOptions",
    "BundleProblem",
    "BundleResult",
    "ColmapIds",
    "ColmapRun",
    "Gauge",
    "bundle_adjust",
    "colmap_bundle_adjust",
    "colmap_pose_covariances",
    "from_pycolmap",
    "perturb_problem",
    "problem_from_scene",
    "to_pycolmap",
]
