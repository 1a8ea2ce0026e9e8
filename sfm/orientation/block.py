"""An oriented block of images and its robust bundle adjustment.

A :class:`Block` is the output of the orientation: a triplet, a linked block of a sequence or
a two-view model. Its gauge (datum) is always the same: the world frame is the camera frame
of its first image (pose = identity) and the unit of length is the distance between the
centres of its first two images. :func:`adjust_block` keeps it so: the bundle adjustment
holds the pose of the first image and one translation coordinate of the second fixed
(:mod:`sfm.bundle.gauge`, ``"two_cams"``), and afterwards the block is scaled to a unit
first baseline (a similarity: reprojections, sigma_0 and the outlier decisions do not
change; covariances are scaled with it and stay in the datum of that bundle adjustment).

Observation weights: the 2x2 covariance of each observation when known; unknown ones (NaN)
get the median of the known ones (their mean standard deviation, isotropic), so that
observations without a covariance weigh as a typical one; without any covariance every
coordinate has a priori standard deviation 1 pixel.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from dataclasses import dataclass, field, replace

import numpy as np

try:  # optional: BLAS threads held at one across all workers (see blas_limit)
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - depends on the environment
    threadpool_limits = None

from sfm.bundle import BundleCovariance, BundleOptions, BundleProblem, bundle_adjust
from sfm.estimators.losses import check_loss
from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3
from sfm.orientation.inputs import as_index_array, check_covariances
from sfm.orientation.tracks import node_keys, occurs_once
from sfm.validation import as_points, positive

#: A point needs this many observations, an image this many (as in sfm.bundle).
MIN_POINT_OBSERVATIONS = 2
MIN_IMAGE_OBSERVATIONS = 3


_WORKER_BLAS_LIMITS: list = []  # the limit of this (worker) process, kept alive (see one_blas_thread)


def one_blas_thread() -> None:
    """Initializer of worker processes: BLAS held at one thread for the rest of the process. The
    workers fill the cores already, and BLAS threads on top of them only compete for the cores
    with each other on the small products we make (the overlap scoring of the temple ring on two
    workers: 4.6 s with OpenBLAS's default threads, 2.1 s with one; serially 4.3 against 4.0 s)."""
    if threadpool_limits is not None:
        _WORKER_BLAS_LIMITS.append(threadpool_limits(limits=1, user_api="blas"))


def blas_limit(threads: int | None):
    """A context holding the BLAS threads at ``threads`` (nothing when None or without threadpoolctl).

    Set it around a whole parallel run: the limit is per process, and nested limits of
    concurrent threads would otherwise restore each other's.
    """
    if threads is None or threadpool_limits is None:
        return nullcontext()
    return threadpool_limits(limits=threads, user_api="blas")


@dataclass(frozen=True, eq=False)
class Block:
    """Oriented images with their points and observations.

    Attributes
    ----------
    images : (V,) global image indices, strictly increasing
    cameras : V cameras
    poses : V poses ``cam_from_world``; world = camera frame of ``images[0]``, unit = distance
        between the centres of ``images[0]`` and ``images[1]``
    points : (P, 3) points, world frame
    obs_point : (N,) point of each observation; every point has at least 2
    obs_image : (N,) global image of each observation; every node (image, keypoint) at most once
    obs_keypoint : (N,) keypoint id of each observation in its image
    obs_pixel : (N, 2) observed pixels
    obs_cov : (N, 2, 2) covariances, pixels squared, NaN where unknown; or None
    sigma0 : standard deviation of unit weight of the last bundle adjustment (NaN before)
    covariance : covariances of that bundle adjustment when requested (its poses in the
        order of ``images``, its points in the order of ``points``), scaled to the unit
    colors : (P, 3) uint8 colours, or None
    report : JSON-ready record of how the block was made
    """

    images: np.ndarray
    cameras: tuple[Camera, ...]
    poses: tuple[Rigid3, ...]
    points: np.ndarray
    obs_point: np.ndarray
    obs_image: np.ndarray
    obs_keypoint: np.ndarray
    obs_pixel: np.ndarray
    obs_cov: np.ndarray | None = None
    sigma0: float = float("nan")
    covariance: BundleCovariance | None = None
    colors: np.ndarray | None = None
    report: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        images = as_index_array("images", self.images)
        if len(images) < 2 or np.any(np.diff(images) <= 0):
            raise ValueError(f"images: expected at least 2 strictly increasing indices, got {images.tolist()}")
        cameras, poses = tuple(self.cameras), tuple(self.poses)
        if len(cameras) != len(images) or not all(isinstance(c, Camera) for c in cameras):
            raise ValueError(f"cameras: expected {len(images)} Camera objects, one per image")
        if len(poses) != len(images) or not all(isinstance(p, Rigid3) for p in poses):
            raise ValueError(f"poses: expected {len(images)} Rigid3 poses, one per image")
        points = as_points("points", self.points, 3)
        n = len(np.asarray(self.obs_point).reshape(-1))
        obs_point = as_index_array("obs_point", self.obs_point, n)
        obs_image = as_index_array("obs_image", self.obs_image, n)
        obs_keypoint = as_index_array("obs_keypoint", self.obs_keypoint, n)
        obs_pixel = as_points("obs_pixel", self.obs_pixel, 2)
        if len(obs_pixel) != n:
            raise ValueError(f"obs_pixel: expected {n} rows, got {len(obs_pixel)}")
        if n and obs_point.max() >= len(points):
            raise ValueError(f"obs_point: refers to point {int(obs_point.max())}, there are {len(points)}")
        if not np.isin(obs_image, images).all():
            raise ValueError("obs_image: refers to images that are not in the block")
        if (np.bincount(obs_point, minlength=len(points)) < MIN_POINT_OBSERVATIONS).any():
            raise ValueError(f"obs_point: every point needs at least {MIN_POINT_OBSERVATIONS} observations")
        if not occurs_once(node_keys(obs_image, obs_keypoint)).all():
            raise ValueError("obs_keypoint: a node (image, keypoint) is observed more than once")
        if self.colors is not None and np.shape(self.colors) != (len(points), 3):
            raise ValueError(f"colors: expected shape ({len(points)}, 3), got {np.shape(self.colors)}")
        for arr in (images, points, obs_point, obs_image, obs_keypoint, obs_pixel):
            arr.flags.writeable = False
        for name, value in (("images", images), ("cameras", cameras), ("poses", poses), ("points", points),
                            ("obs_point", obs_point), ("obs_image", obs_image), ("obs_keypoint", obs_keypoint),
                            ("obs_pixel", obs_pixel)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "obs_cov", check_covariances("obs_cov", self.obs_cov, n, allow_unknown=True))
        object.__setattr__(self, "sigma0", float(self.sigma0))

    @property
    def n_images(self) -> int:
        return len(self.images)

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def n_observations(self) -> int:
        return len(self.obs_point)

    @property
    def obs_view(self) -> np.ndarray:
        """(N,) index into ``images`` of each observation's image."""
        return np.searchsorted(self.images, self.obs_image)

    @property
    def node_keys(self) -> np.ndarray:
        """(N,) node keys of the observations (:func:`sfm.orientation.tracks.node_keys`)."""
        return node_keys(self.obs_image, self.obs_keypoint)

    def track_lengths(self) -> np.ndarray:
        """(P,) observations per point."""
        return np.bincount(self.obs_point, minlength=self.n_points)

    def centers(self) -> np.ndarray:
        """(V, 3) camera centres, world frame."""
        return np.array([p.center for p in self.poses]).reshape(-1, 3)

    def pose(self, image: int) -> Rigid3:
        """``cam_from_world`` of global image ``image``."""
        k = int(np.searchsorted(self.images, image))
        if k >= self.n_images or self.images[k] != image:
            raise ValueError(f"image: {image} is not in the block (images {self.images.tolist()})")
        return self.poses[k]


def make_block(images, cameras, poses, points, obs_point, obs_image, obs_keypoint, obs_pixel, obs_cov=None,
               report: dict | None = None) -> Block:
    """A :class:`Block` with its observations sorted by (point, image) and its images sorted.

    Parameters as the attributes of :class:`Block` (images and their cameras and poses in
    any order, observations in any order).
    """
    images = np.asarray(images, np.int64)
    order_v = np.argsort(images, kind="stable")
    obs_point = np.asarray(obs_point, np.int64)
    obs_image = np.asarray(obs_image, np.int64)
    order = np.lexsort((obs_image, obs_point))
    return Block(images[order_v], tuple(cameras[k] for k in order_v), tuple(poses[k] for k in order_v),
                 points, obs_point[order], obs_image[order], np.asarray(obs_keypoint, np.int64)[order],
                 np.asarray(obs_pixel, np.float64).reshape(-1, 2)[order],
                 None if obs_cov is None else np.asarray(obs_cov)[order], report={} if report is None else report)


def select_observations(block: Block, keep: np.ndarray) -> tuple[Block, np.ndarray]:
    """The block with only the observations ``keep (N,)`` and the points left with at least 2.

    Returns
    -------
    block : the reduced block (no sigma0, covariance or colours)
    kept_points : (P,) bool, the points of ``block`` that remain, in their order
    """
    keep = np.asarray(keep, bool)
    counts = np.bincount(block.obs_point[keep], minlength=block.n_points)
    kept_points = counts >= MIN_POINT_OBSERVATIONS
    keep = keep & kept_points[block.obs_point]
    new_index = np.cumsum(kept_points) - 1
    reduced = Block(block.images, block.cameras, block.poses, block.points[kept_points],
                    new_index[block.obs_point[keep]], block.obs_image[keep], block.obs_keypoint[keep],
                    block.obs_pixel[keep], None if block.obs_cov is None else block.obs_cov[keep],
                    report=dict(block.report))
    return reduced, kept_points


def in_front(block: Block) -> np.ndarray:
    """(N,) bool: the observation's point lies in front of its camera (depth > 0)."""
    R = np.stack([p.rotation for p in block.poses])
    t = np.stack([p.translation for p in block.poses])
    v = block.obs_view
    depth = np.einsum("nj,nj->n", R[v, 2], block.points[block.obs_point]) + t[v, 2]
    return depth > 0


def normalize_gauge(block: Block) -> tuple[Block, float]:
    """The block in its datum: world = camera frame of the first image, unit = first baseline.

    Returns the block and the scale factor applied to lengths.
    """
    world_from_new = block.poses[0].inverse()  # the new world is camera 0's frame
    baseline = float(np.linalg.norm(block.poses[1].center - block.poses[0].center))
    if not baseline > 0:
        raise ValueError(f"block: images {block.images[0]} and {block.images[1]} have the same centre, no unit of length")
    s = 1.0 / baseline
    poses = tuple(Rigid3(p.rotation @ world_from_new.rotation,
                         s * (p.rotation @ world_from_new.translation + p.translation)) for p in block.poses)
    points = s * block.poses[0].apply(block.points)
    return replace(block, poses=poses, points=points), s


def scaled_covariance(cov: BundleCovariance | None, s: float, kept_points: np.ndarray) -> BundleCovariance | None:
    """Covariances of a block scaled by ``s`` (lengths), for the points ``kept_points (P,)`` only."""
    if cov is None:
        return None
    f = np.array([1.0, 1.0, 1.0, s, s, s])
    return BundleCovariance(cov.poses * f[:, None] * f[None, :], cov.points[kept_points] * s * s, cov.intrinsics,
                            cov.intrinsic_params, cov.scale)


def observation_covariances(obs_cov: np.ndarray | None) -> np.ndarray | None:
    """Covariances for the bundle adjustment: unknown (NaN) ones get the median of the known ones.

    The median is taken of the known ones' mean variance ``trace / 2`` and given as an
    isotropic matrix; None (unit weights) when none is known.
    """
    if obs_cov is None:
        return None
    known = ~np.isnan(obs_cov).any(axis=(1, 2))
    if not known.any():
        return None
    out = np.array(obs_cov)
    out[~known] = float(np.median(0.5 * np.trace(obs_cov[known], axis1=1, axis2=2))) * np.eye(2)
    return out


@dataclass(frozen=True)
class AdjustOptions:
    """The robust bundle adjustment of a block (:func:`adjust_block`).

    Attributes
    ----------
    loss : robust loss of :mod:`sfm.bundle.loss` (``"cauchy"``, ``"huber"``, ``"soft_l1"``, ``"trivial"``)
    loss_scale : its scale, in units of the whitened residual (pixels without covariances)
    outlier_threshold : observations with a normalized residual above this many robust
        standard deviations are removed between rounds (:func:`sfm.bundle.bundle_adjust`)
    max_rounds : rounds of outlier removal at most
    max_iterations : linear solves per round at most
    robust_function_tolerance : function tolerance of the robust rounds, which only decide the
        outliers; the last round of least squares, which gives the estimate, keeps the
        solver's (:class:`sfm.bundle.BundleOptions`); None: the solver's for all rounds
    compute_covariance : compute the covariances of poses and points
    """

    loss: str = "cauchy"
    loss_scale: float = 2.0
    outlier_threshold: float = 4.0
    max_rounds: int = 4
    max_iterations: int = 50
    robust_function_tolerance: float | None = None
    compute_covariance: bool = False

    def __post_init__(self) -> None:
        check_loss(self.loss, self.loss_scale)
        positive("outlier_threshold", self.outlier_threshold)
        for name in ("max_rounds", "max_iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {value!r}")
        if self.robust_function_tolerance is not None:
            positive("robust_function_tolerance", self.robust_function_tolerance)


@dataclass(frozen=True, eq=False)
class AdjustResult:
    """Outcome of :func:`adjust_block`: the adjusted block, or the reason it failed."""

    success: bool
    block: Block | None
    report: dict
    reason: str = ""


def block_problem(block: Block, weighted: bool = True) -> BundleProblem:
    """The block as a :class:`~sfm.bundle.problem.BundleProblem` (equal cameras shared).

    With ``weighted`` the observations carry :func:`observation_covariances`, else unit weights.
    """
    unique: dict[Camera, int] = {}
    image_camera = np.array([unique.setdefault(c, len(unique)) for c in block.cameras], np.int64)
    return BundleProblem(cameras=tuple(unique), image_camera=image_camera, poses=block.poses, points=block.points,
                         image_index=block.obs_view, point_index=block.obs_point, pixels=block.obs_pixel,
                         covariances=observation_covariances(block.obs_cov) if weighted else None)


def adjust_block(block: Block, options: AdjustOptions | None = None) -> AdjustResult:
    """Robust sparse bundle adjustment of a block, in the block's datum (see the module docstring).

    Observations the adjustment finds to be outliers, or that end behind their camera, are
    removed, and so are the points left with fewer than 2 observations. It fails (with a
    reason, no exception) when the problem is not solvable (:class:`ValueError` of
    :func:`sfm.bundle.bundle_adjust`) or an image keeps fewer than 3 observations.

    Parameters
    ----------
    block : the block with starting values
    options : :class:`AdjustOptions`

    Returns
    -------
    AdjustResult; ``report`` holds iterations, rounds, sigma0, RMS, the observations and
    points removed, the gauge and the time.
    """
    options = AdjustOptions() if options is None else options
    t0 = time.perf_counter()
    report: dict = {"observations": block.n_observations, "points": block.n_points}
    try:
        block, _ = normalize_gauge(block)
        ba = BundleOptions(loss=options.loss, loss_scale=options.loss_scale, outlier_threshold=options.outlier_threshold,
                           max_rounds=options.max_rounds, max_iterations=options.max_iterations, gauge="two_cams",
                           robust_function_tolerance=options.robust_function_tolerance,
                           compute_covariance=options.compute_covariance)
        result = bundle_adjust(block_problem(block), ba)
    except ValueError as exc:
        report["seconds"] = round(time.perf_counter() - t0, 4)
        return AdjustResult(False, None, report, f"bundle adjustment: {exc}")
    report.update(success=result.success, message=result.message, iterations=result.iterations, rounds=result.rounds,
                  sigma0=result.sigma0, rms_px=result.rms_px, outliers_removed=result.num_outliers,
                  gauge=f"{result.gauge.description} (images in block order)",
                  datum=f"world = camera frame of image {int(block.images[0])}, unit = distance of the centres of "
                        f"images {int(block.images[0])} and {int(block.images[1])}")
    if not result.image_valid.all():
        weak = block.images[~result.image_valid].tolist()
        report["seconds"] = round(time.perf_counter() - t0, 4)
        return AdjustResult(False, None, report, f"bundle adjustment: image(s) {weak} keep fewer than "
                                                  f"{MIN_IMAGE_OBSERVATIONS} observations")
    keep = result.inlier & result.point_valid[block.obs_point]
    adjusted = replace(block, poses=result.problem.poses, points=result.problem.points)
    front = in_front(adjusted)
    report["behind_removed"] = int((keep & ~front).sum())
    reduced, kept_points = select_observations(adjusted, keep & front)
    counts = np.bincount(reduced.obs_view, minlength=reduced.n_images)
    if (counts < MIN_IMAGE_OBSERVATIONS).any():
        weak = reduced.images[counts < MIN_IMAGE_OBSERVATIONS].tolist()
        report["seconds"] = round(time.perf_counter() - t0, 4)
        return AdjustResult(False, None, report, f"bundle adjustment: image(s) {weak} keep fewer than "
                                                  f"{MIN_IMAGE_OBSERVATIONS} observations")
    normalized, s = normalize_gauge(reduced)
    report["points_removed"] = int((~kept_points).sum())
    report["seconds"] = round(time.perf_counter() - t0, 4)
    out = replace(normalized, sigma0=result.sigma0, covariance=scaled_covariance(result.covariance, s, kept_points),
                  report={**block.report, "bundle": report})
    return AdjustResult(True, out, report)
