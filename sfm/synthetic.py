"""Seeded synthetic scenes for the tests and benchmarks of the whole engine.

A scene is a set of calibrated cameras (one shared intrinsic :class:`Camera`) looking at
3D points, with the true projections, noisy observations and outliers. Everything is
drawn from the :class:`numpy.random.Generator` passed in, so one seed gives one scene,
bit for bit (see :mod:`sfm.conventions`).

How a scene is built (:func:`make_scene`):

1. camera centres and rotations follow the ``layout`` (random, sequence or ring);
   for ``kind="rotation"`` all centres are then moved to their mean;
2. the whole rig is placed in a random world frame (random rotation and translation),
   so that no test can rely on an axis-aligned or identity first pose;
3. each point is drawn on the ray of a uniform random pixel of a random reference
   camera, at a uniform depth in ``depth`` (or where the ray meets the plane of a
   planar scene), and kept only if it is visible in at least ``min_visible`` views:
   points lie in the common fields of view, so pairs have many correspondences;
4. observations are the true projections plus Gaussian noise; a fraction of the
   visible observations is replaced by uniform random pixels (outliers).

Units: scene units for lengths (``depth``, ``baseline``), pixels for image quantities
(our convention: top-left pixel centre at (0, 0), image spanning
``[-0.5, W - 0.5] x [-0.5, H - 0.5]``), degrees for angles.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from sfm.conventions import make_rng
from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3, quaternion_to_rotation, so3_exp
from sfm.validation import in_range, positive

KINDS = ("general", "planar", "rotation")
LAYOUTS = ("random", "sequence", "ring")
MOTIONS = ("sideways", "forward")
MINIMAL_KINDS = ("general", "planar", "near_planar", "small_baseline", "forward", "sideways")

#: Peak yaw of the smooth turn of a ``sequence`` path, degrees.
SEQUENCE_TURN_DEG = 5.0
#: Peak pitch and roll of the smooth wobble of a ``sequence`` camera, degrees.
SEQUENCE_WOBBLE_DEG = 2.0
#: Largest angle between a planar scene's normal and the cameras' mean viewing direction, degrees.
PLANE_MAX_TILT_DEG = 45.0
#: ``max_rotation_deg`` used by :func:`make_pair` for a relative rotation of up to about 30 degrees.
PAIR_MAX_ROTATION_DEG = 15.0
#: Baseline of :func:`random_minimal_problem` as a fraction of the mean depth for ``small_baseline``.
SMALL_BASELINE_FRACTION = 1e-3
#: Out-of-plane thickness of :func:`random_minimal_problem` ``near_planar`` points, fraction of the mean depth.
NEAR_PLANAR_FRACTION = 1e-3

_SAMPLING_ROUNDS = 50
_DOWN = np.array([0.0, 1.0, 0.0])  # world "down" of the canonical rig: cameras have y down


def default_camera() -> Camera:
    """The default camera: PINHOLE, focal 1000 px, 1024 x 768, principal point ((W-1)/2, (H-1)/2)."""
    width, height = 1024, 768
    return Camera.pinhole(1000.0, 1000.0, (width - 1) / 2.0, (height - 1) / 2.0, width, height)


def _check_int(name: str, value, lo: int, hi: int | None = None) -> int:
    """An integer (not a bool) in ``[lo, hi]``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name}: must be an integer, got {value!r}")
    if value < lo or (hi is not None and value > hi):
        bound = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ValueError(f"{name}: must be {bound}, got {value!r}")
    return int(value)


def _check_choice(name: str, value, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name}: must be one of {choices}, got {value!r}")
    return value


def _check_depth(value) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"depth: expected a pair (min, max) of numbers, got {value!r}") from exc
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 < lo < hi):
        raise ValueError(f"depth: must satisfy 0 < min < max (finite), got {value!r}")
    return lo, hi


@dataclass(frozen=True)
class SceneOptions:
    """What :func:`make_scene` builds.

    Attributes
    ----------
    n_cameras : number of views, >= 2
    n_points : number of 3D points, >= 1
    kind : ``"general"`` (points in a volume), ``"planar"`` (all points on one random
        plane in front of the cameras, tilted up to :data:`PLANE_MAX_TILT_DEG` from their
        mean viewing direction) or ``"rotation"`` (all cameras share one centre, only the
        rotations differ)
    layout : ``"random"`` (random walk of the centres, each camera looking at the scene
        centre, then turned at random by up to ``max_rotation_deg``), ``"sequence"``
        (a smooth path like a handheld or driving sequence, see ``motion``) or ``"ring"``
        (centres on a circle of radius ``mean(depth)``, all looking at its centre, like
        Middlebury's ring data sets)
    motion : for ``layout="sequence"``: ``"sideways"`` (moving along the camera x axis,
        looking across the path) or ``"forward"`` (moving along the optical axis); the
        heading turns smoothly by up to :data:`SEQUENCE_TURN_DEG` and the cameras wobble
        by up to :data:`SEQUENCE_WOBBLE_DEG`
    noise_px : standard deviation of the Gaussian image noise, pixels, per coordinate
    outlier_fraction : fraction in [0, 1) of the visible observations replaced by
        uniform random pixels inside the image
    depth : (min, max) depth of the points along the optical axis of the camera each is
        drawn from, scene units
    baseline : distance between consecutive camera centres, scene units (for the ring,
        unless the ring closes first: then the cameras are spread evenly over the whole
        circle; for ``kind="rotation"`` it only sets how much the rotations differ,
        since all centres are then moved to their mean)
    max_rotation_deg : largest angle, degrees in [0, 90], by which a camera of the
        ``random`` layout is turned away from looking straight at the scene centre
    camera : intrinsics shared by all views (default :func:`default_camera`)
    min_visible : every point is visible in at least this many views, in [1, n_cameras]
    """

    n_cameras: int = 2
    n_points: int = 200
    kind: str = "general"
    layout: str = "random"
    motion: str = "sideways"
    noise_px: float = 1.0
    outlier_fraction: float = 0.0
    depth: tuple[float, float] = (4.0, 12.0)
    baseline: float = 1.0
    max_rotation_deg: float = 10.0
    camera: Camera = field(default_factory=default_camera)
    min_visible: int = 2

    def __post_init__(self) -> None:
        _check_int("n_cameras", self.n_cameras, 2)
        _check_int("n_points", self.n_points, 1)
        _check_choice("kind", self.kind, KINDS)
        _check_choice("layout", self.layout, LAYOUTS)
        _check_choice("motion", self.motion, MOTIONS)
        noise = float(self.noise_px)
        if not (np.isfinite(noise) and noise >= 0.0):
            raise ValueError(f"noise_px: must be a finite number >= 0, got {self.noise_px!r}")
        object.__setattr__(self, "noise_px", noise)
        object.__setattr__(self, "outlier_fraction", in_range("outlier_fraction", self.outlier_fraction, 0.0, 1.0, hi_open=True))
        object.__setattr__(self, "depth", _check_depth(self.depth))
        object.__setattr__(self, "baseline", positive("baseline", self.baseline))
        object.__setattr__(self, "max_rotation_deg", in_range("max_rotation_deg", self.max_rotation_deg, 0.0, 90.0))
        if not isinstance(self.camera, Camera):
            raise ValueError(f"camera: must be a sfm.geometry.camera.Camera, got {type(self.camera).__name__}")
        if self.camera.width < 1 or self.camera.height < 1:
            raise ValueError(f"camera: image size must be positive, got {self.camera.width} x {self.camera.height}")
        _check_int("min_visible", self.min_visible, 1, self.n_cameras)


@dataclass
class PairData:
    """The correspondences of two views of a synthetic scene.

    Attributes
    ----------
    x1, x2 : (N, 2) observed pixels in views 1 and 2 (noise and outliers included)
    x1_true, x2_true : (N, 2) noise-free projections, pixels
    inlier : (N,) bool, neither observation is an outlier
    cam2_from_cam1 : true relative pose
    points3D : (N, 3) the points in world coordinates
    point_ids : (N,) int indices of the points in the scene's ``points3D``
    camera : intrinsics of both views (normalize with ``camera.cam_from_img``)
    """

    x1: np.ndarray
    x2: np.ndarray
    x1_true: np.ndarray
    x2_true: np.ndarray
    inlier: np.ndarray
    cam2_from_cam1: Rigid3
    points3D: np.ndarray
    point_ids: np.ndarray
    camera: Camera


@dataclass
class SyntheticScene:
    """A synthetic scene: cameras, points and their observations.

    Attributes
    ----------
    camera : intrinsics shared by all views
    cams_from_world : V poses ``cam_from_world``
    points3D : (P, 3) points, world coordinates
    visible : (P, V) bool, the point is in front of the camera and projects inside the image
    observations : (P, V, 2) observed pixels: true projection plus noise (not clipped, so
        a noisy observation near the border may fall just outside the image), or a
        uniform random pixel for an outlier; NaN where not visible
    observations_true : (P, V, 2) noise-free projections, pixels; NaN where not visible
    outlier : (P, V) bool, the observation is an outlier (only where visible)
    """

    camera: Camera
    cams_from_world: list[Rigid3]
    points3D: np.ndarray
    visible: np.ndarray
    observations: np.ndarray
    observations_true: np.ndarray
    outlier: np.ndarray

    @property
    def n_views(self) -> int:
        return len(self.cams_from_world)

    def _check_view(self, name: str, index) -> int:
        return _check_int(name, index, 0, self.n_views - 1)

    def relative_pose(self, i: int, j: int) -> Rigid3:
        """True ``cam_j_from_cam_i``."""
        i, j = self._check_view("i", i), self._check_view("j", j)
        return self.cams_from_world[j] * self.cams_from_world[i].inverse()

    def pair(self, i: int, j: int) -> PairData:
        """The points visible in both views ``i`` (as view 1) and ``j`` (as view 2)."""
        i, j = self._check_view("i", i), self._check_view("j", j)
        if i == j:
            raise ValueError(f"j: must differ from i, got i = j = {i}")
        ids = np.flatnonzero(self.visible[:, i] & self.visible[:, j])
        return PairData(
            x1=self.observations[ids, i].copy(),
            x2=self.observations[ids, j].copy(),
            x1_true=self.observations_true[ids, i].copy(),
            x2_true=self.observations_true[ids, j].copy(),
            inlier=~(self.outlier[ids, i] | self.outlier[ids, j]),
            cam2_from_cam1=self.relative_pose(i, j),
            points3D=self.points3D[ids].copy(),
            point_ids=ids,
            camera=self.camera,
        )


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_units(rng: np.random.Generator, count: int) -> np.ndarray:
    """``(count, 3)`` directions uniform on the sphere."""
    return _unit(rng.normal(size=(count, 3)))


def _random_rotations(rng: np.random.Generator, count: int, max_angle_deg: float) -> np.ndarray:
    """``(count, 3, 3)`` rotations about uniform random axes by angles uniform in [0, max]."""
    axes = _random_units(rng, count)
    angles = rng.uniform(0.0, np.radians(max_angle_deg), count)
    return so3_exp(axes * angles[:, None])


def _look_at(centers: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``cam_from_world`` rotations ``(V, 3, 3)`` of cameras at ``centers (V, 3)`` looking at ``target (3,)``.

    The camera y axis (down in the image) is as close as possible to the world's :data:`_DOWN`.
    """
    z = _unit(target - centers)
    x = _unit(np.cross(_DOWN, z))
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-2)


def _random_layout(rng: np.random.Generator, options: SceneOptions) -> tuple[np.ndarray, np.ndarray]:
    """Centres on a random walk with steps ``baseline``, looking at a common point, then turned at random."""
    n = options.n_cameras
    steps = options.baseline * _random_units(rng, n - 1)
    centers = np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])
    centers -= centers.mean(axis=0)
    target = np.array([0.0, 0.0, float(np.mean(options.depth))])
    turns = _random_rotations(rng, n, options.max_rotation_deg)
    return turns @ _look_at(centers, target), centers


def _sequence_layout(rng: np.random.Generator, options: SceneOptions) -> tuple[np.ndarray, np.ndarray]:
    """A smooth path: heading and wobble are sinusoids of random phase and 0.5 to 1 periods."""
    n = options.n_cameras
    s = np.arange(n) / (n - 1)
    phases = rng.uniform(0.0, 2.0 * np.pi, 3)
    periods = rng.uniform(0.5, 1.0, 3)
    amplitude = np.radians([SEQUENCE_TURN_DEG, SEQUENCE_WOBBLE_DEG, SEQUENCE_WOBBLE_DEG])
    yaw, pitch, roll = (amplitude[:, None] * np.sin(2.0 * np.pi * periods[:, None] * s + phases[:, None]))
    zeros = np.zeros(n)
    heading = so3_exp(np.stack([zeros, yaw, zeros], -1))
    world_from_cam = heading @ so3_exp(np.stack([pitch, zeros, zeros], -1)) @ so3_exp(np.stack([zeros, zeros, roll], -1))
    direction = np.array([1.0, 0.0, 0.0]) if options.motion == "sideways" else np.array([0.0, 0.0, 1.0])
    steps = options.baseline * (heading[:-1] @ direction)
    centers = np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])
    return np.swapaxes(world_from_cam, -1, -2), centers


def _ring_layout(rng: np.random.Generator, options: SceneOptions) -> tuple[np.ndarray, np.ndarray]:
    """Centres on a horizontal circle of radius ``mean(depth)`` around the origin, looking at it."""
    n = options.n_cameras
    radius = float(np.mean(options.depth))
    step = min(2.0 * np.arcsin(min(options.baseline / (2.0 * radius), 1.0)), 2.0 * np.pi / n)
    angles = rng.uniform(0.0, 2.0 * np.pi) + step * np.arange(n)
    centers = radius * np.stack([np.sin(angles), np.zeros(n), -np.cos(angles)], -1)
    return _look_at(centers, np.zeros(3)), centers


_LAYOUTS: dict[str, Callable[[np.random.Generator, SceneOptions], tuple[np.ndarray, np.ndarray]]] = {
    "random": _random_layout,
    "sequence": _sequence_layout,
    "ring": _ring_layout,
}


def _random_world_frame(rng: np.random.Generator, R: np.ndarray, centers: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Move the rig ``R (V, 3, 3)`` cam_from_world, ``centers (V, 3)`` by a random rigid motion."""
    G = quaternion_to_rotation(rng.normal(size=4))
    shift = scale * rng.normal(size=3)
    return R @ G.T, centers @ G.T + shift


def _camera_rig(rng: np.random.Generator, options: SceneOptions) -> tuple[np.ndarray, np.ndarray]:
    """Rotations ``(V, 3, 3)`` cam_from_world and translations ``(V, 3)`` of the scene's cameras."""
    R, centers = _LAYOUTS[options.layout](rng, options)
    if options.kind == "rotation":
        centers = np.broadcast_to(centers.mean(axis=0), centers.shape)
    R, centers = _random_world_frame(rng, R, centers, float(np.mean(options.depth)))
    return R, -np.einsum("vij,vj->vi", R, centers)


def _tilted_normal(rng: np.random.Generator, axis: np.ndarray, max_tilt_deg: float) -> np.ndarray:
    """A unit vector at a uniform random angle in [0, max_tilt] from ``axis (3,)``, in a random direction."""
    perpendicular = _unit(np.cross(axis, _random_units(rng, 1)[0]))
    return so3_exp(perpendicular * np.radians(rng.uniform(0.0, max_tilt_deg))) @ _unit(axis)


def _scene_plane(rng: np.random.Generator, R: np.ndarray, t: np.ndarray, mean_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """A plane ``(point (3,), unit normal (3,))`` through the point the cameras look at.

    The point is the mean of the points at ``mean_depth`` on the optical axes; the normal
    is tilted from the mean optical axis (camera 0's if the axes nearly cancel, e.g. on a ring).
    """
    axes = R[:, 2, :]
    centers = -np.einsum("vji,vj->vi", R, t)
    point = np.mean(centers + mean_depth * axes, axis=0)
    mean_axis = axes.mean(axis=0)
    axis = mean_axis if np.linalg.norm(mean_axis) > 0.5 else axes[0]
    return point, _tilted_normal(rng, axis, PLANE_MAX_TILT_DEG)


def _project(R: np.ndarray, t: np.ndarray, camera: Camera, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project ``X (P, 3)`` into all views.

    Returns
    -------
    uv : (P, V, 2) pixels, NaN where not visible
    visible : (P, V) bool, in front of the camera and inside the image
    """
    x_cam = np.einsum("vij,pj->pvi", R, X) + t
    front = x_cam[..., 2] > 0.0
    safe = np.where(front[..., None], x_cam, np.array([0.0, 0.0, 1.0]))
    uv = camera.img_from_cam(safe.reshape(-1, 3)).reshape(*front.shape, 2)
    inside = (
        (uv[..., 0] >= -0.5) & (uv[..., 0] <= camera.width - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= camera.height - 0.5)
    )
    visible = front & inside
    return np.where(visible[..., None], uv, np.nan), visible


def _uniform_pixels(rng: np.random.Generator, count: int, camera: Camera) -> np.ndarray:
    """``(count, 2)`` pixels uniform over the image ``[-0.5, W - 0.5) x [-0.5, H - 0.5)``."""
    return rng.uniform([-0.5, -0.5], [camera.width - 0.5, camera.height - 0.5], size=(count, 2))


def _sample_points(
    rng: np.random.Generator,
    R: np.ndarray,
    t: np.ndarray,
    camera: Camera,
    depth: tuple[float, float],
    min_visible: int,
    count: int,
    plane: tuple[np.ndarray, np.ndarray] | None,
) -> np.ndarray:
    """``(count, 3)`` points seen in at least ``min_visible`` views, by rejection sampling.

    Each candidate lies on the ray of a uniform pixel of a uniform reference view, at a
    uniform depth in ``depth`` or where the ray meets ``plane`` (kept if that depth is in
    ``depth``). Candidates are drawn in batches of a fixed size, so the result depends
    only on the arguments and the state of ``rng``.
    """
    centers = -np.einsum("vji,vj->vi", R, t)
    batch = max(256, 4 * count)
    kept: list[np.ndarray] = []
    n_kept = 0
    for _ in range(_SAMPLING_ROUNDS):
        ref = rng.integers(len(R), size=batch)
        rays = np.hstack([camera.cam_from_img(_uniform_pixels(rng, batch, camera)), np.ones((batch, 1))])
        directions = np.einsum("bji,bj->bi", R[ref], rays)
        if plane is None:
            d = rng.uniform(depth[0], depth[1], batch)
        else:
            point, normal = plane
            denominator = directions @ normal
            d = np.full(batch, -1.0)
            np.divide((point - centers[ref]) @ normal, denominator, out=d, where=np.abs(denominator) > 1e-12)
        X = centers[ref] + d[:, None] * directions
        _, visible = _project(R, t, camera, X)
        ok = (d >= depth[0]) & (d <= depth[1]) & (visible.sum(axis=1) >= min_visible)
        kept.append(X[ok])
        n_kept += int(ok.sum())
        if n_kept >= count:
            return np.vstack(kept)[:count]
    raise ValueError(
        f"min_visible: only {n_kept} of {count} points could be placed in at least {min_visible} views "
        f"in {_SAMPLING_ROUNDS * batch} trials; lower min_visible or the baseline, or use fewer cameras"
    )


def _observe(
    rng: np.random.Generator, uv: np.ndarray, visible: np.ndarray, camera: Camera, noise_px: float, outlier_fraction: float
) -> tuple[np.ndarray, np.ndarray]:
    """Noisy observations ``(P, V, 2)`` and the outlier mask ``(P, V)``.

    Exactly ``round(outlier_fraction * visible.sum())`` visible observations, chosen
    uniformly without replacement, are replaced by uniform random pixels.
    """
    observed = uv + rng.normal(0.0, noise_px, uv.shape)
    candidates = np.flatnonzero(visible)
    chosen = rng.choice(candidates, size=int(round(outlier_fraction * candidates.size)), replace=False)
    outlier = np.zeros(visible.shape, dtype=bool)
    outlier.flat[chosen] = True
    observed.reshape(-1, 2)[chosen] = _uniform_pixels(rng, chosen.size, camera)
    return observed, outlier


def make_scene(options: SceneOptions | None = None, rng: int | np.random.Generator | None = None) -> SyntheticScene:
    """Build a synthetic scene (see the module docstring for how).

    Parameters
    ----------
    options : what to build (default ``SceneOptions()``)
    rng : a generator, or a seed for :func:`sfm.conventions.make_rng`

    Returns
    -------
    The scene; the same options and seed give the same scene bit for bit.
    """
    options = SceneOptions() if options is None else options
    if not isinstance(options, SceneOptions):
        raise ValueError(f"options: must be a SceneOptions, got {type(options).__name__}")
    rng = make_rng(rng)
    R, t = _camera_rig(rng, options)
    mean_depth = float(np.mean(options.depth))
    plane = _scene_plane(rng, R, t, mean_depth) if options.kind == "planar" else None
    X = _sample_points(rng, R, t, options.camera, options.depth, options.min_visible, options.n_points, plane)
    uv, visible = _project(R, t, options.camera, X)
    observed, outlier = _observe(rng, uv, visible, options.camera, options.noise_px, options.outlier_fraction)
    return SyntheticScene(
        camera=options.camera,
        cams_from_world=[Rigid3(R[k], t[k]) for k in range(len(R))],
        points3D=X,
        visible=visible,
        observations=observed,
        observations_true=uv,
        outlier=outlier,
    )


def make_pair(
    kind: str = "general",
    n_points: int = 200,
    noise_px: float = 1.0,
    outlier_fraction: float = 0.0,
    rng: int | np.random.Generator | None = None,
    camera: Camera | None = None,
    **kw,
) -> PairData:
    """Two views of a synthetic scene, for two-view tests.

    Parameters
    ----------
    kind : ``"general"`` (relative rotation of up to about 30 degrees, baseline in a random
        direction), ``"planar"`` (a plane seen by both cameras, with a translation) or
        ``"rotation"`` (zero baseline)
    n_points : number of correspondences (all points are seen by both views)
    noise_px : as in :class:`SceneOptions`
    outlier_fraction : fraction of the *correspondences* (not of the observations) that are
        outliers: exactly ``round(outlier_fraction * n_points)`` of them get a second point
        drawn uniformly inside image 2
    rng : a generator, or a seed for :func:`sfm.conventions.make_rng`
    camera : intrinsics (default :func:`default_camera`)
    **kw : further :class:`SceneOptions` fields (``depth``, ``baseline``, ``layout``, ...);
        ``max_rotation_deg`` defaults to :data:`PAIR_MAX_ROTATION_DEG`

    Returns
    -------
    The pair ``(view 0, view 1)`` of a two-camera scene.
    """
    in_range("outlier_fraction", outlier_fraction, 0.0, 1.0, hi_open=True)
    rng = make_rng(rng)
    settings = {"max_rotation_deg": PAIR_MAX_ROTATION_DEG, **kw}
    if camera is not None:
        settings["camera"] = camera
    options = SceneOptions(n_cameras=2, n_points=n_points, kind=kind, noise_px=noise_px, outlier_fraction=0.0, **settings)
    pair = make_scene(options, rng).pair(0, 1)
    n_out = int(round(outlier_fraction * len(pair.x2)))
    if n_out:
        out = rng.choice(len(pair.x2), size=n_out, replace=False)
        cam = options.camera
        pair.x2[out] = rng.uniform([-0.5, -0.5], [cam.width - 0.5, cam.height - 0.5], size=(n_out, 2))
        pair.inlier[out] = False
    return pair


def _minimal_motion(rng: np.random.Generator, kind: str, mean_depth: float, baseline_fraction: float) -> Rigid3:
    """``cam2_from_cam1`` for :func:`random_minimal_problem` (camera 1 at the origin, looking along +z)."""
    if kind == "forward":
        return Rigid3(np.eye(3), np.array([0.0, 0.0, -1.0]))
    if kind == "sideways":
        return Rigid3(np.eye(3), np.array([-1.0, 0.0, 0.0]))
    length = baseline_fraction * mean_depth if kind == "small_baseline" else 1.0
    center = length * _random_units(rng, 1)
    R = _random_rotations(rng, 1, PAIR_MAX_ROTATION_DEG)[0] @ _look_at(center, np.array([0.0, 0.0, mean_depth]))[0]
    return Rigid3.from_center(R, center[0])


def random_minimal_problem(
    rng: int | np.random.Generator | None, n: int = 5, kind: str = "general",
    baseline_fraction: float = SMALL_BASELINE_FRACTION,
) -> tuple[np.ndarray, np.ndarray, Rigid3]:
    """Noise-free correspondences of ``n`` points in two calibrated views, for minimal solvers.

    Camera 1 is at the origin looking along +z; the points are in front of both cameras,
    inside both fields of view of :func:`default_camera`, at depths 4 to 12 from camera 1
    (scene units; the unit baseline is 1 unless said otherwise).

    Parameters
    ----------
    rng : a generator, or a seed for :func:`sfm.conventions.make_rng`
    n : number of points, >= 1
    kind : ``"general"`` (baseline in a random direction, camera 2 looking at the points,
        turned by up to 15 degrees), ``"planar"`` (same motion, points on one plane tilted up
        to 45 degrees from the view), ``"near_planar"`` (planar points moved off the plane by
        up to :data:`NEAR_PLANAR_FRACTION` of the mean depth), ``"small_baseline"`` (general
        with a baseline of ``baseline_fraction`` of the mean depth), ``"forward"``
        (pure translation along the optical axis, R = I) or ``"sideways"`` (pure translation
        along the camera x axis, R = I)
    baseline_fraction : baseline / mean depth of ``"small_baseline"`` problems, in (0, 1]

    Returns
    -------
    x1n, x2n : (n, 2) normalized image coordinates in views 1 and 2
    cam2_from_cam1 : the true relative pose, ``x2 = R x1 + t``
    """
    n = _check_int("n", n, 1)
    _check_choice("kind", kind, MINIMAL_KINDS)
    in_range("baseline_fraction", baseline_fraction, 0.0, 1.0, lo_open=True)
    rng = make_rng(rng)
    camera = default_camera()
    depth = (4.0, 12.0)
    mean_depth = float(np.mean(depth))
    cam2_from_cam1 = _minimal_motion(rng, kind, mean_depth, baseline_fraction)
    R = np.stack([np.eye(3), cam2_from_cam1.rotation])
    t = np.stack([np.zeros(3), cam2_from_cam1.translation])
    plane = None
    if kind in ("planar", "near_planar"):
        plane = (np.array([0.0, 0.0, mean_depth]), _tilted_normal(rng, np.array([0.0, 0.0, 1.0]), PLANE_MAX_TILT_DEG))
    X = _sample_points(rng, R, t, camera, depth, 2, n, plane)
    if kind == "near_planar":
        X = X + plane[1] * rng.uniform(-1.0, 1.0, (n, 1)) * NEAR_PLANAR_FRACTION * mean_depth
    X2 = cam2_from_cam1.apply(X)
    return X[:, :2] / X[:, 2:], X2[:, :2] / X2[:, 2:], cam2_from_cam1
