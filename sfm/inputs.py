"""The inputs of a reconstruction: the image folder, the intrinsics, the output folder.

Every problem with them ends in :class:`InputError` with a message naming the file or folder
and what is wrong, checked before any work starts.
"""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from sfm.geometry.camera import Camera, read_cameras_txt

log = logging.getLogger("sfm")

#: File endings taken as images (case-insensitive); other files are listed as skipped.
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp")
#: Focal length in pixels, as a multiple of the larger image side, when EXIF gives none.
DEFAULT_FOCAL_FACTOR = 1.2
#: Width of the 35 mm film frame, millimetres (for EXIF FocalLengthIn35mmFilm).
FILM_35MM_WIDTH = 36.0


class InputError(ValueError):
    """Bad user input: the message names the file or folder and the problem."""


@dataclass(frozen=True)
class ImageList:
    """The images of a folder, sorted by file name, and the files that are not images."""

    folder: Path
    images: tuple[Path, ...]
    skipped: tuple[Path, ...]


def list_images(folder: str | Path) -> ImageList:
    """The image files of ``folder`` (not recursive), sorted by name.

    Raises :class:`InputError` when the folder does not exist, is not a folder, or holds no
    image file.
    """
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    images = tuple(p for p in files if p.suffix.lower() in IMAGE_SUFFIXES)
    skipped = tuple(p for p in files if p.suffix.lower() not in IMAGE_SUFFIXES)
    if not images:
        what = f"{len(files)} file(s), none with an image ending ({', '.join(IMAGE_SUFFIXES)})" if files else "it is empty"
        raise InputError(f"{folder}: no images ({what})")
    return ImageList(folder, images, skipped)


def exif_focal_px(path: str | Path, width: int, height: int) -> tuple[float | None, str]:
    """The focal length in pixels from a file's EXIF data, and where it came from.

    Uses ``FocalLengthIn35mmFilm`` (``f35 / 36 mm * max(width, height)``), else ``FocalLength``
    with ``FocalPlaneXResolution`` (scaled by the image width over ``ExifImageWidth`` when the
    image was resized after the EXIF was written). Returns ``(None, reason)`` when neither is there.
    """
    try:
        from PIL import Image as PILImage
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return None, "Pillow is not installed"
    try:
        with PILImage.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(0x8769)
    except Exception as exc:  # any decoder problem only means: no EXIF focal length
        return None, f"no EXIF ({type(exc).__name__})"
    f35 = sub.get(0xA405)
    if f35:
        return float(f35) / FILM_35MM_WIDTH * max(width, height), f"EXIF FocalLengthIn35mmFilm {float(f35):g} mm"
    f_mm, res, unit = sub.get(0x920A), sub.get(0xA20E), sub.get(0xA210, 2)
    if f_mm and res:
        per_mm = float(res) / {2: 25.4, 3: 10.0, 4: 1.0}.get(int(unit), 25.4)
        exif_width = sub.get(0xA002)
        scale = width / float(exif_width) if exif_width else 1.0
        return float(f_mm) * per_mm * scale, f"EXIF FocalLength {float(f_mm):g} mm and FocalPlaneXResolution"
    return None, "no focal length in EXIF"


def initial_camera(path: str | Path, width: int, height: int, camera_id: int = 1) -> tuple[Camera, str]:
    """A SIMPLE_RADIAL camera for an image without known intrinsics, and how its focal was chosen.

    Focal length from EXIF (:func:`exif_focal_px`) or ``1.2 * max(width, height)``, principal
    point at the image centre, no distortion; all of it is refined by the bundle adjustment.
    """
    f, source = exif_focal_px(path, width, height)
    if f is None or not f > 0:
        f, source = DEFAULT_FOCAL_FACTOR * max(width, height), f"{source}: {DEFAULT_FOCAL_FACTOR} x the larger side"
    cam = Camera("SIMPLE_RADIAL", int(width), int(height), [f, (width - 1) / 2.0, (height - 1) / 2.0, 0.0], camera_id)
    return cam, source


def read_known_cameras(path: str | Path) -> dict[int, Camera]:
    """The cameras of a COLMAP ``cameras.txt``, errors as :class:`InputError`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        return read_cameras_txt(path)
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    except ValueError as exc:
        raise InputError(str(exc)) from None


def check_camera_fits(camera: Camera, image: Path, width: int, height: int, source: Path) -> None:
    """The camera of ``source`` is for images of this size, else :class:`InputError` naming both."""
    if (camera.width, camera.height) != (width, height):
        raise InputError(
            f"{source}: camera {camera.camera_id} is for {camera.width}x{camera.height} images, "
            f"but {image.name} is {width}x{height}"
        )


def prepare_output_folder(folder: str | Path) -> Path:
    """Create ``folder`` if needed and check that files can be written in it."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{folder}: cannot create the output folder ({exc.strerror or exc})") from None
    if not folder.is_dir():
        raise InputError(f"{folder}: exists and is not a folder")
    try:
        fd, name = tempfile.mkstemp(dir=folder, prefix=".write-test-")
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise InputError(f"{folder}: cannot write in the output folder ({exc.strerror or exc})") from None
    return folder


def read_model(path: str | Path, what: str = "model"):
    """The ``pycolmap.Reconstruction`` in the folder ``path`` (binary or text), errors as
    :class:`InputError` naming the folder and ``what`` it was meant to be."""
    import pycolmap

    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: no such folder ({what})")
    names = {p.name for p in path.iterdir()}
    if not ({"cameras.bin", "images.bin"} <= names or {"cameras.txt", "images.txt"} <= names):
        raise InputError(f"{path}: not a COLMAP model (no cameras and images .bin or .txt) ({what})")
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as exc:  # pycolmap raises its own error types for broken files
        raise InputError(f"{path}: cannot read the COLMAP model ({what}): {exc}") from None
