"""``sfm undistort``: a model and its images without lens distortion, for dense matching and
Gaussian splatting.

Gaussian-splatting trainers (they read PINHOLE and SIMPLE_PINHOLE cameras only) and OpenMVS's
``InterfaceCOLMAP`` want undistorted images with pinhole cameras, as COLMAP's
``image_undistorter`` writes them. :func:`undistort_model` does that for a model of ours (or any
COLMAP model) and the folder of its images:

- every camera becomes a PINHOLE camera of the same size and principal point whose focal length
  is scaled so that every pixel of the undistorted image looks into the original image and as
  much of the original as possible is kept (:func:`undistorted_camera`; no blank borders, as
  COLMAP's default ``blank_pixels=0``);
- every registered image is resampled into it (``cv2.remap``, bilinear, through
  :meth:`sfm.geometry.camera.Camera.undistortion_maps`) and written under its name in
  ``OUT_DIR/images`` (JPEG quality 95, other formats as their extension says; 8 bits per
  sample; the EXIF orientation is applied, as the model's image sizes have it);
- the model goes to ``OUT_DIR/sparse/0`` (COLMAP binary, and text with ``text=True``): the
  same poses, points and colours, every observation moved to where the pinhole camera sees it.

Images that are not registered in the model are left out. Every file appears complete or not at
all (:func:`sfm.io_utils.atomic_path`).
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from sfm.bundle.colmap_io import from_pycolmap
from sfm.geometry.camera import Camera
from sfm.inputs import InputError, prepare_output_folder, read_model
from sfm.io_utils import atomic_path
from sfm.outputs import to_colmap_model
from sfm.validation import at_least

log = logging.getLogger("sfm")

#: Samples per image side on which the border of the undistorted image is checked.
_BORDER_SAMPLES = 512
#: Bisection steps of the focal-length scale (relative precision about 2**-40).
_BISECTIONS = 40


@dataclass(frozen=True)
class UndistortOptions:
    """Options of :func:`undistort_model`.

    Attributes
    ----------
    workers : threads resampling and writing the images (OpenCV releases the GIL)
    text : also write the model as COLMAP text files (``cameras.txt``, ``images.txt``,
        ``points3D.txt``) beside the binary ones, for readers of text models only
    jpeg_quality : quality of JPEG outputs, 1 to 100
    progress : show a progress bar (on stderr)
    """

    workers: int = 1
    text: bool = False
    jpeg_quality: int = 95
    progress: bool = True

    def __post_init__(self) -> None:
        at_least("workers", self.workers, 1)
        if not isinstance(self.jpeg_quality, int) or not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality: must be an integer in 1..100, got {self.jpeg_quality!r}")


def _border(width: int, height: int) -> np.ndarray:
    """(M, 2) pixels along the border of a ``width x height`` image (pixel centres), corners included."""
    xs = np.linspace(0.0, width - 1.0, _BORDER_SAMPLES)
    ys = np.linspace(0.0, height - 1.0, _BORDER_SAMPLES)
    return np.concatenate([np.c_[xs, np.zeros_like(xs)], np.c_[xs, np.full_like(xs, height - 1.0)],
                           np.c_[np.zeros_like(ys), ys], np.c_[np.full_like(ys, width - 1.0), ys]])


def _looks_inside(camera: Camera, scale: float, border: np.ndarray) -> bool:
    """Every border pixel of the pinhole camera with ``scale`` times the focal length maps into the
    image of ``camera``, and the distortion is monotone on the way there (a radial polynomial folds
    back beyond some radius, where an outside pixel would seem to be inside again)."""
    f, c = camera.focal * scale, camera.principal_point
    xn = (border - c) / f
    src = [camera.img_from_normalized(xn * t) for t in (0.25, 0.5, 0.75, 1.0)]
    if not all(np.isfinite(s).all() for s in src):
        return False
    radii = [np.linalg.norm((s - c) / camera.focal, axis=1) for s in src]
    if not all((b > a).all() for a, b in zip(radii, radii[1:])):  # the source must move outwards along each ray
        return False
    end = src[-1]
    return bool((end >= -0.5).all() and (end[:, 0] <= camera.width - 0.5).all() and (end[:, 1] <= camera.height - 0.5).all())


def undistorted_camera(camera: Camera) -> Camera:
    """The PINHOLE camera an image of ``camera`` is undistorted into (see the module docstring).

    Same size, principal point and id; focal lengths ``s * (fx, fy)`` with the smallest ``s`` for
    which every border pixel of the undistorted image maps inside the original image (all pixels
    then do, the distortion being monotone there). Without distortion: the camera's own pinhole
    form (``s = 1``).
    """
    if not camera.has_distortion:
        return camera.undistorted()
    border = _border(camera.width, camera.height)
    lo, hi = 1.0, 1.0
    while not _looks_inside(camera, hi, border):  # pincushion: zoom in
        hi *= 2.0
        if hi > 64.0:
            raise ValueError(f"camera: its distortion {camera.params} maps no undistorted image inside the original")
    while _looks_inside(camera, lo, border) and lo > 1.0 / 64.0:  # barrel: zoom out while no pixel is blank
        lo *= 0.5
    if _looks_inside(camera, lo, border):
        hi = lo
    for _ in range(_BISECTIONS):
        mid = 0.5 * (lo + hi)
        if _looks_inside(camera, mid, border):
            hi = mid
        else:
            lo = mid
    (fx, fy), (cx, cy) = camera.focal * hi, camera.principal_point
    return Camera.pinhole(fx, fy, cx, cy, camera.width, camera.height, camera.camera_id)


def _write_image(path: Path, rgb: np.ndarray, jpeg_quality: int) -> None:
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
            raise InputError(f"{path}: OpenCV cannot write an image of this format")


def undistort_model(model_dir: str | Path, images_dir: str | Path, out_dir: str | Path,
                    options: UndistortOptions | None = None) -> dict:
    """Undistort the model ``model_dir`` and its images in ``images_dir`` into ``out_dir``
    (``images/``, ``sparse/0``; see the module docstring).

    Returns a summary: images written, per camera its model before and the focal scale, seconds.
    Raises :class:`sfm.inputs.InputError` for a missing or broken model, a registered image that
    is missing or unreadable or whose size is not its camera's, an unwritable ``out_dir``.
    """
    from matching.image_io import ImageError, load_image

    options = UndistortOptions() if options is None else options
    t0 = time.perf_counter()
    model_dir, images_dir, out = Path(model_dir), Path(images_dir), Path(out_dir)
    rec = read_model(model_dir)
    if not images_dir.is_dir():
        raise InputError(f"{images_dir}: no such folder (images)")
    try:
        problem, ids = from_pycolmap(rec)
    except ValueError as exc:
        raise InputError(f"{model_dir}: {exc}") from None
    out = prepare_output_folder(out)
    names = [rec.images[int(i)].name for i in ids.image_ids]
    sources = [images_dir / name for name in names]
    for src in sources:  # all there before anything is written
        if not src.is_file():
            raise InputError(f"{src}: no such image (registered in {model_dir})")
    try:
        targets = tuple(undistorted_camera(cam) for cam in problem.cameras)
    except ValueError as exc:
        raise InputError(f"{model_dir}: {exc}") from None
    pixels = problem.pixels.copy()
    cam_of_obs = problem.image_camera[problem.image_index]
    for k, (cam, target) in enumerate(zip(problem.cameras, targets)):
        sel = cam_of_obs == k
        pixels[sel] = cam.cam_from_img(problem.pixels[sel]) * target.focal + target.principal_point
    undistorted = replace(problem, cameras=targets, pixels=pixels)
    colors = np.array([rec.points3D[int(p)].color for p in ids.point3D_ids], dtype=np.uint8).reshape(-1, 3)
    maps = {k: problem.cameras[k].undistortion_maps(targets[k]) for k in sorted(set(problem.image_camera.tolist()))}

    def one(v: int) -> None:
        src, cam = sources[v], problem.cameras[problem.image_camera[v]]
        try:
            image = load_image(src)
        except ImageError as exc:
            raise InputError(str(exc)) from None
        if image.shape != (cam.height, cam.width):
            raise InputError(f"{src}: {image.shape[1]}x{image.shape[0]} pixels, its camera in {model_dir} "
                             f"is {cam.width}x{cam.height}")
        map_x, map_y = maps[int(problem.image_camera[v])]
        rgb = cv2.remap(np.ascontiguousarray(image.color), map_x, map_y, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        _write_image(out / "images" / names[v], rgb, options.jpeg_quality)

    bar = tqdm(total=len(names), desc="undistort", disable=not options.progress, leave=False)
    try:
        with ThreadPoolExecutor(options.workers) as pool:
            for _ in pool.map(one, range(len(names))):
                bar.update()
    finally:
        bar.close()
    model = to_colmap_model(undistorted, names, colors)
    with atomic_path(out / "sparse" / "0", directory=True) as tmp:
        model.write_binary(str(tmp))
        if options.text:
            model.write_text(str(tmp))
    cams = {int(cid): {"model": cam.model, "focal_scale": float(t.focal[0] / cam.focal[0])}
            for cid, cam, t in zip(ids.camera_ids, problem.cameras, targets)}
    summary = {"out": str(out), "images": len(names), "points3D": undistorted.n_points, "cameras": cams,
               "seconds": round(time.perf_counter() - t0, 3)}
    log.info("undistort: %d images, cameras %s, %.1f s", len(names), cams, summary["seconds"])
    return summary
