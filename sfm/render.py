"""Rendered image sequences with exact ground truth: textured planes seen by a moving camera.

The scene is the inside corner of a room: a back wall, a side wall and a floor, three planes
with different real textures (grey photographs used as :class:`matching.synthetic_images.RasterTexture`).
A calibrated pinhole camera moves sideways and slightly forwards past the corner, turning to keep
it in view, as a photographer walking along a facade would. Each pixel's ray is intersected with
the planes exactly; the nearest hit inside a plane's extent gives the texture coordinate, and the
grey value is the mean of ``supersample x supersample`` rays per pixel (a box-filtered pixel), plus
white noise. Pixels that see no plane show a constant grey.

World frame: metres, ``z`` up, the camera path near the origin looking along ``+y``. Poses are
``cam_from_world`` (``x_cam = R x_world + t``), pixels with the centre of the top-left pixel at
(0, 0) (:mod:`sfm.conventions`).

:func:`render_sequence` returns a :class:`RenderedSequence`; :meth:`RenderedSequence.write` writes
it as an image folder with ``cameras.txt`` and the ground truth as a COLMAP text model in ``gt/``,
the layout of the sets in ``../shared/datasets``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from matching.synthetic_images import RasterTexture
from sfm.conventions import make_rng
from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3
from sfm.validation import at_least, in_range, positive


@dataclass(frozen=True)
class RenderOptions:
    """Options of :func:`render_sequence`.

    Attributes
    ----------
    images : number of images (>= 2)
    width, height : image size, pixels
    focal_px : focal length, pixels (principal point at the image centre)
    step_m : distance between consecutive camera centres, metres
    turn_deg : total turn of the viewing direction over the sequence, degrees (about the vertical)
    wall_distance_m : distance of the back wall from the first camera, metres
    texel_m : size of one texture pixel on the planes, metres (about one image pixel at 5 m with
        the default focal length)
    supersample : rays per pixel along each axis (box filter)
    noise_sigma : standard deviation of the image noise, grey levels of 255
    """

    images: int = 6
    width: int = 640
    height: int = 480
    focal_px: float = 600.0
    step_m: float = 0.35
    turn_deg: float = 12.0
    wall_distance_m: float = 6.0
    texel_m: float = 0.008
    supersample: int = 2
    noise_sigma: float = 1.0

    def __post_init__(self) -> None:
        at_least("images", self.images, 2)
        at_least("width", self.width, 32)
        at_least("height", self.height, 32)
        positive("focal_px", self.focal_px)
        positive("step_m", self.step_m)
        in_range("turn_deg", self.turn_deg, -90.0, 90.0)
        positive("wall_distance_m", self.wall_distance_m)
        positive("texel_m", self.texel_m)
        at_least("supersample", self.supersample, 1)
        in_range("noise_sigma", self.noise_sigma, 0.0, 255.0)
        for name in ("images", "width", "height", "supersample"):
            if int(getattr(self, name)) != getattr(self, name):
                raise ValueError(f"{name}: must be an integer, got {getattr(self, name)!r}")


@dataclass(frozen=True, eq=False)
class Plane:
    """A textured rectangle: ``origin + u * axis_u + v * axis_v`` for ``0 <= u < extent[0]``,
    ``0 <= v < extent[1]`` (metres); the texture pixel of ``(u, v)`` is ``(u, v) / texel_m``."""

    origin: np.ndarray  # (3,) metres
    axis_u: np.ndarray  # (3,) unit
    axis_v: np.ndarray  # (3,) unit, orthogonal to axis_u
    extent: tuple[float, float]  # metres
    texture: RasterTexture
    texel_m: float  # metres per texture pixel

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.axis_u, self.axis_v)


@dataclass(frozen=True, eq=False)
class RenderedSequence:
    """Images and their exact cameras.

    Attributes
    ----------
    images : (H, W) float64 grey images in [0, 1], in sequence order
    camera : the shared pinhole camera
    cam_from_world : one pose per image
    names : file names of the images (``0000.png`` ...)
    """

    images: tuple[np.ndarray, ...]
    camera: Camera
    cam_from_world: tuple[Rigid3, ...]
    names: tuple[str, ...]

    def poses(self) -> dict[str, Rigid3]:
        """``{name: cam_from_world}``."""
        return dict(zip(self.names, self.cam_from_world))

    def write(self, folder: str | Path) -> Path:
        """Write ``folder/images/*.png`` (8-bit grey), ``folder/cameras.txt`` and the ground truth
        ``folder/gt/{cameras,images,points3D}.txt`` (COLMAP text, no points); returns ``folder``."""
        import pycolmap

        from sfm.geometry.camera import write_cameras_txt

        root = Path(folder)
        (root / "images").mkdir(parents=True, exist_ok=True)
        for name, img in zip(self.names, self.images):
            if not cv2.imwrite(str(root / "images" / name), np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)):
                raise OSError(f"{root / 'images' / name}: cannot write")
        write_cameras_txt(root / "cameras.txt", {1: self.camera})
        rec = pycolmap.Reconstruction()
        rec.add_camera_with_trivial_rig(self.camera.to_pycolmap())
        for image_id, (name, pose) in enumerate(zip(self.names, self.cam_from_world), start=1):
            rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=image_id),
                                             pose.to_pycolmap())
        (root / "gt").mkdir(exist_ok=True)
        rec.write_text(str(root / "gt"))
        return root


def _look(center: np.ndarray, forward: np.ndarray) -> Rigid3:
    """``cam_from_world`` of a level camera at ``center`` looking along ``forward`` (x right, y down)."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return Rigid3.from_center(R, center)


def _scene(options: RenderOptions, textures: list[np.ndarray]) -> list[Plane]:
    """Back wall (``y = wall``), side wall (``x = -2.5``) and floor (``z = -1.6``), metres."""
    d = options.wall_distance_m
    tex = [RasterTexture.from_image(t, 1.0) for t in textures]

    def extent(t: RasterTexture) -> tuple[float, float]:
        h, w = t.raster.shape
        return w * options.texel_m, h * options.texel_m

    x, y, z = np.eye(3)
    m = options.texel_m
    back = Plane(np.array([-2.5, d, 2.0]), x, -z, extent(tex[0]), tex[0], m)
    side = Plane(np.array([-2.5, d - extent(tex[1])[0], 2.0]), y, -z, extent(tex[1]), tex[1], m)
    floor = Plane(np.array([-2.5, d, -1.6]), x, -y, extent(tex[2]), tex[2], m)
    return [back, side, floor]


def _trace(planes: list[Plane], origin: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Grey values (M,) seen along ``rays (M, 3)`` (world directions) from ``origin (3,)``; 0.5 where
    no plane is hit."""
    best = np.full(len(rays), np.inf)
    value = np.full(len(rays), 0.5)
    for plane in planes:
        denom = rays @ plane.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = ((plane.origin - origin) @ plane.normal) / denom
        hit = np.isfinite(depth) & (depth > 1e-6) & (depth < best)
        p = origin + depth[hit, None] * rays[hit] - plane.origin
        u, v = p @ plane.axis_u, p @ plane.axis_v
        inside = (u >= 0) & (u < plane.extent[0]) & (v >= 0) & (v < plane.extent[1])
        idx = np.flatnonzero(hit)[inside]
        if idx.size:
            best[idx] = depth[idx]
            texel = np.stack([u[inside], v[inside]], axis=1) / plane.texel_m
            value[idx] = plane.texture.sample(texel)
    return value


def render_sequence(textures: list[np.ndarray], options: RenderOptions | None = None,
                    rng: np.random.Generator | int | None = 0) -> RenderedSequence:
    """Render the sequence (see the module docstring).

    Parameters
    ----------
    textures : three (H, W) grey images in [0, 1] for the back wall, the side wall and the floor
    options : :class:`RenderOptions`
    rng : seed or generator of the image noise
    """
    opt = options or RenderOptions()
    if not isinstance(opt, RenderOptions):
        raise ValueError(f"options: expected RenderOptions, got {type(opt).__name__}")
    if len(textures) != 3:
        raise ValueError(f"textures: expected 3 grey images, got {len(textures)}")
    rng = make_rng(rng)
    planes = _scene(opt, [np.asarray(t, dtype=np.float64) for t in textures])
    w, h, s = int(opt.width), int(opt.height), int(opt.supersample)
    camera = Camera("PINHOLE", w, h, np.array([opt.focal_px, opt.focal_px, (w - 1) / 2.0, (h - 1) / 2.0]), camera_id=1)
    sub = (np.arange(s) + 0.5) / s - 0.5  # ray offsets inside a pixel
    xs = (np.arange(w)[:, None] + sub[None, :]).ravel()
    ys = (np.arange(h)[:, None] + sub[None, :]).ravel()
    px, py = np.meshgrid(xs, ys)
    K_inv = np.linalg.inv(camera.K)
    dirs_cam = np.stack([px.ravel(), py.ravel(), np.ones(px.size)], axis=1) @ K_inv.T
    images, poses = [], []
    n = int(opt.images)
    for k in range(n):
        frac = k / max(n - 1, 1)
        center = np.array([-0.5 * (n - 1) * opt.step_m + k * opt.step_m, 0.15 * k * opt.step_m, 0.0])
        angle = np.radians(-0.5 * opt.turn_deg + frac * opt.turn_deg)
        pose = _look(center, np.array([np.sin(angle) - 0.25, np.cos(angle), -0.12]))
        rays = dirs_cam @ pose.rotation  # R^T d: camera directions to world
        grey = _trace(planes, center, rays).reshape(h * s, w * s)
        grey = grey.reshape(h, s, w, s).mean(axis=(1, 3))
        grey = grey + rng.normal(0.0, opt.noise_sigma / 255.0, grey.shape)
        images.append(np.clip(grey, 0.0, 1.0))
        poses.append(pose)
    names = tuple(f"{k:04d}.png" for k in range(n))
    return RenderedSequence(tuple(images), camera, tuple(poses), names)
