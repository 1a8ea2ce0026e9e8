"""The data of a bundle adjustment: cameras, poses, points and their observations.

A :class:`BundleProblem` holds

- ``cameras``: K intrinsic models (:class:`~sfm.geometry.camera.Camera`), shared by several
  images (``image_camera`` all 0) or one per image (``image_camera = arange(V)``);
- ``poses``: V poses ``cam_from_world`` (``x_cam = R @ x_world + t``);
- ``points``: (P, 3) points, world frame;
- N observations: pixel ``pixels[i]`` (our convention, top-left pixel centre at (0, 0)) of
  point ``point_index[i]`` in image ``image_index[i]``, with an optional 2x2 covariance
  ``covariances[i]`` (pixels squared, e.g. from least-squares matching); without it every
  coordinate has unit weight, i.e. an a priori standard deviation of 1 pixel.

Everything is validated on construction; a problem is immutable, the solver returns a new
one with the refined cameras, poses and points (:meth:`BundleProblem.with_state`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3, so3_exp
from sfm.synthetic import SyntheticScene
from sfm.validation import as_points

#: Relative tolerance on the symmetry of a 2x2 observation covariance.
_SYMMETRY_RTOL = 1e-9


def _index_array(name: str, a, count: int, what: str, n: int) -> np.ndarray:
    """``a`` as an int64 array of shape ``(n,)`` with values in ``[0, count)``."""
    arr = np.asarray(a)
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name}: expected integers, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    bad = (arr < 0) | (arr >= count)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name}: {int(bad.sum())} observation(s) refer to unknown {what} "
            f"(first: observation {first} refers to {what} {int(arr[first])}, there are {count})"
        )
    return arr


def _check_covariances(cov, n: int) -> np.ndarray | None:
    """``cov`` as (n, 2, 2) symmetric positive-definite matrices, or None."""
    if cov is None:
        return None
    c = np.asarray(cov, dtype=np.float64)
    if c.shape != (n, 2, 2):
        raise ValueError(f"covariances: expected shape ({n}, 2, 2), got {c.shape}")
    finite = np.isfinite(c).all(axis=(1, 2))
    if not finite.all():
        raise ValueError(
            f"covariances: {int((~finite).sum())} matrix(es) have NaN or infinite values "
            f"(first at observation {int(np.flatnonzero(~finite)[0])})"
        )
    scale = np.abs(c).max(axis=(1, 2))
    asym = np.abs(c[:, 0, 1] - c[:, 1, 0]) > _SYMMETRY_RTOL * np.maximum(scale, 1e-300)
    if asym.any():
        raise ValueError(f"covariances: matrix of observation {int(np.flatnonzero(asym)[0])} is not symmetric")
    det = c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] * c[:, 1, 0]
    bad = (c[:, 0, 0] <= 0) | (det <= 0)
    if bad.any():
        raise ValueError(
            f"covariances: {int(bad.sum())} matrix(es) are not positive definite "
            f"(first at observation {int(np.flatnonzero(bad)[0])})"
        )
    c = 0.5 * (c + np.swapaxes(c, 1, 2))
    c.flags.writeable = False
    return c


@dataclass(frozen=True, eq=False)
class BundleProblem:
    """Cameras, poses, points and observations of one bundle adjustment.

    Attributes
    ----------
    cameras : K intrinsic models
    image_camera : (V,) int, index into ``cameras`` of the intrinsics of each image
    poses : V poses ``cam_from_world``
    points : (P, 3) points, world frame
    image_index : (N,) int, image of each observation
    point_index : (N,) int, point of each observation
    pixels : (N, 2) observed pixels, top-left pixel centre at (0, 0)
    covariances : (N, 2, 2) covariance of each observation in pixels squared, or None for
        unit weights (1 pixel a priori standard deviation per coordinate)
    """

    cameras: tuple[Camera, ...]
    image_camera: np.ndarray
    poses: tuple[Rigid3, ...]
    points: np.ndarray
    image_index: np.ndarray
    point_index: np.ndarray
    pixels: np.ndarray
    covariances: np.ndarray | None = None

    def __post_init__(self) -> None:
        cameras = tuple(self.cameras)
        if not cameras:
            raise ValueError("cameras: at least one camera is needed")
        for k, cam in enumerate(cameras):
            if not isinstance(cam, Camera):
                raise ValueError(f"cameras: entry {k} is not a Camera, got {type(cam).__name__}")
        poses = tuple(self.poses)
        if not poses:
            raise ValueError("poses: at least one image is needed")
        for k, pose in enumerate(poses):
            if not isinstance(pose, Rigid3):
                raise ValueError(f"poses: entry {k} is not a Rigid3, got {type(pose).__name__}")
        image_camera = np.asarray(self.image_camera)
        if image_camera.shape != (len(poses),):
            raise ValueError(f"image_camera: expected shape ({len(poses)},) (one entry per pose), got {image_camera.shape}")
        if not np.issubdtype(image_camera.dtype, np.integer):
            raise ValueError(f"image_camera: expected integers, got dtype {image_camera.dtype}")
        image_camera = image_camera.astype(np.int64)
        bad = (image_camera < 0) | (image_camera >= len(cameras))
        if bad.any():
            first = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"image_camera: image {first} refers to unknown camera {int(image_camera[first])}, there are {len(cameras)}"
            )
        points = as_points("points", self.points, dim=3)
        pixels = as_points("pixels", self.pixels, dim=2)
        n = len(pixels)
        image_index = _index_array("image_index", self.image_index, len(poses), "image", n)
        point_index = _index_array("point_index", self.point_index, len(points), "point", n)
        covariances = _check_covariances(self.covariances, n)
        for arr in (image_camera, points, pixels, image_index, point_index):
            arr.flags.writeable = False
        object.__setattr__(self, "cameras", cameras)
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "image_camera", image_camera)
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "pixels", pixels)
        object.__setattr__(self, "image_index", image_index)
        object.__setattr__(self, "point_index", point_index)
        object.__setattr__(self, "covariances", covariances)

    @property
    def n_images(self) -> int:
        return len(self.poses)

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def n_observations(self) -> int:
        return len(self.pixels)

    def rotations(self) -> np.ndarray:
        """(V, 3, 3) rotations of the poses."""
        return np.stack([p.rotation for p in self.poses])

    def translations(self) -> np.ndarray:
        """(V, 3) translations of the poses."""
        return np.stack([p.translation for p in self.poses])

    def reprojection_residuals(self) -> np.ndarray:
        """(N, 2) projected minus observed pixels; NaN rows for points behind their camera."""
        R, t = self.rotations(), self.translations()
        x_cam = np.einsum("nij,nj->ni", R[self.image_index], self.points[self.point_index]) + t[self.image_index]
        out = np.full((self.n_observations, 2), np.nan)
        for k, cam in enumerate(self.cameras):
            sel = np.flatnonzero(self.image_camera[self.image_index] == k)
            out[sel] = cam.img_from_cam(x_cam[sel]) - self.pixels[sel]
        return out

    def with_state(
        self,
        poses: Sequence[Rigid3] | None = None,
        points: np.ndarray | None = None,
        cameras: Sequence[Camera] | None = None,
    ) -> "BundleProblem":
        """The same observations with other poses, points or cameras (unchanged where None)."""
        return BundleProblem(
            cameras=self.cameras if cameras is None else tuple(cameras),
            image_camera=self.image_camera,
            poses=self.poses if poses is None else tuple(poses),
            points=self.points if points is None else points,
            image_index=self.image_index,
            point_index=self.point_index,
            pixels=self.pixels,
            covariances=self.covariances,
        )

    def subset(self, keep: np.ndarray) -> "BundleProblem":
        """The problem with only the observations where ``keep : (N,) bool`` is True."""
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (self.n_observations,):
            raise ValueError(f"keep: expected shape ({self.n_observations},), got {keep.shape}")
        return BundleProblem(
            cameras=self.cameras,
            image_camera=self.image_camera,
            poses=self.poses,
            points=self.points,
            image_index=self.image_index[keep],
            point_index=self.point_index[keep],
            pixels=self.pixels[keep],
            covariances=None if self.covariances is None else self.covariances[keep],
        )


def problem_from_scene(scene: SyntheticScene, *, noise_free: bool = False) -> BundleProblem:
    """The bundle adjustment of a synthetic scene at its true poses and points.

    Parameters
    ----------
    scene : a scene of :func:`sfm.synthetic.make_scene` (one shared camera)
    noise_free : observe the true projections instead of the noisy observations (outliers
        included) of the scene

    Returns
    -------
    The problem with one observation per visible (point, view), ordered by point then view,
    unit weights, and the scene's true cameras, poses and points as the state.
    """
    if not isinstance(scene, SyntheticScene):
        raise ValueError(f"scene: must be a SyntheticScene, got {type(scene).__name__}")
    point_index, image_index = np.nonzero(scene.visible)
    source = scene.observations_true if noise_free else scene.observations
    return BundleProblem(
        cameras=(scene.camera,),
        image_camera=np.zeros(scene.n_views, dtype=np.int64),
        poses=tuple(scene.cams_from_world),
        points=scene.points3D,
        image_index=image_index,
        point_index=point_index,
        pixels=source[point_index, image_index],
    )


def perturb_problem(
    problem: BundleProblem,
    rng: np.random.Generator,
    *,
    rotation_deg: float = 0.1,
    center_sigma: float = 0.01,
    point_sigma: float = 0.01,
    keep_images: Sequence[int] = (),
) -> BundleProblem:
    """The problem with randomly perturbed poses and points (a start for a bundle adjustment).

    Parameters
    ----------
    problem : the problem
    rng : the generator all draws come from
    rotation_deg : standard deviation of each axis-angle component of the rotation
        perturbation ``R <- exp(w) R``, degrees
    center_sigma : standard deviation of each coordinate of the camera-centre shift, scene units
    point_sigma : standard deviation of each coordinate of the point shift, scene units
    keep_images : images whose pose is left as it is

    Returns
    -------
    The perturbed problem (same cameras and observations).
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng: must be a numpy.random.Generator, got {type(rng).__name__}")
    for name, value in (("rotation_deg", rotation_deg), ("center_sigma", center_sigma), ("point_sigma", point_sigma)):
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
    keep = set(int(v) for v in keep_images)
    w = rng.normal(0.0, np.radians(rotation_deg), (problem.n_images, 3))
    shift = rng.normal(0.0, center_sigma, (problem.n_images, 3))
    poses = [
        pose if v in keep else Rigid3.from_center(so3_exp(w[v]) @ pose.rotation, pose.center + shift[v])
        for v, pose in enumerate(problem.poses)
    ]
    points = problem.points + rng.normal(0.0, point_sigma, problem.points.shape)
    return problem.with_state(poses=poses, points=points)
