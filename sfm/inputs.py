"""The inputs of a reconstruction: the image folder, the intrinsics, the output folder.

Every problem with them ends in :class:`InputError` with a message naming the file or folder
and what is wrong, checked before any work starts.
"""

from __future__ import annotations

import logging
import os
import re
import stat
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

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


def natural_key(name: str) -> tuple:
    """Sort key of file names in natural order: runs of digits compare as numbers, the rest
    case-insensitively (``img2`` before ``img10``, ``r_9.png`` before ``r_10.png``); names that
    differ only in case or leading zeros keep a fixed order (the name itself breaks the tie)."""
    parts = re.split(r"(\d+)", name)
    return tuple((0, int(p), "") if k % 2 else (1, 0, p.casefold()) for k, p in enumerate(parts) if p), name


@dataclass(frozen=True)
class ImageList:
    """The images of a folder in natural file-name order (:func:`natural_key`), and the entries
    that are not used, with the reason for each (``why``: file name -> reason)."""

    folder: Path
    images: tuple[Path, ...]
    skipped: tuple[Path, ...]
    why: dict = field(default_factory=dict)


def _skip_reason(entry: Path) -> str | None:
    """Why the folder entry ``entry`` is not taken as an image (None: it is an image file)."""
    suffix = entry.suffix.lower()
    try:
        if entry.is_symlink() and not entry.exists():
            return f"broken symbolic link (to {os.readlink(entry)})"
        st = entry.stat()
    except OSError as exc:
        return f"cannot be read ({exc.strerror or exc})"
    if stat.S_ISDIR(st.st_mode):
        return "a folder, not an image file (sub-folders are not searched)"
    if not stat.S_ISREG(st.st_mode):
        return "not a regular file (a device, pipe or socket)"
    if suffix not in IMAGE_SUFFIXES:
        return f"not an image ending ({suffix or 'none'})"
    if st.st_size == 0:
        return "empty file (0 bytes)"
    if not os.access(entry, os.R_OK):
        return "cannot be read (permission denied)"
    return None


def list_images(folder: str | Path) -> ImageList:
    """The image files of ``folder`` (not recursive) in natural name order, and what is skipped.

    Hidden entries (names starting with ``.``) are passed over. Every other entry that is not a
    readable, non-empty file with an image ending (:data:`IMAGE_SUFFIXES`) is listed in
    ``skipped`` with its reason in ``why``: sub-folders (also one named like an image), broken
    symbolic links, special files, other endings, empty files, files without read permission.
    Raises :class:`InputError` when the folder does not exist, is not a folder, cannot be listed,
    or holds no usable image file.
    """
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    try:
        entries = [p for p in folder.iterdir() if not p.name.startswith(".")]
    except OSError as exc:
        raise InputError(f"{folder}: cannot list the folder ({exc.strerror or exc})") from None
    entries.sort(key=lambda p: natural_key(p.name))
    why = {p.name: r for p in entries if (r := _skip_reason(p)) is not None}
    images = tuple(p for p in entries if p.name not in why)
    skipped = tuple(p for p in entries if p.name in why)
    for p in skipped:
        if p.suffix.lower() in IMAGE_SUFFIXES:
            log.warning("%s: skipped: %s", p, why[p.name])
    if not images:
        if not entries:
            what = "it is empty"
        elif all(r.startswith("not an image ending") for r in why.values()):
            what = f"{len(entries)} entries, none with an image ending ({', '.join(IMAGE_SUFFIXES)})"
        else:
            what = "; ".join(f"{name}: {r}" for name, r in list(why.items())[:5]) + ("; ..." if len(why) > 5 else "")
        raise InputError(f"{folder}: no images ({what})")
    return ImageList(folder, images, skipped, why)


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


def read_camera_list(path: str | Path, cameras: dict[int, Camera]) -> dict[str, int]:
    """An image-to-camera list: one ``IMAGE_NAME CAMERA_ID`` per line (``#`` comments; the id is
    the last field, so names may hold spaces), as COLMAP's ``images.txt`` maps images to cameras.

    Returns ``{image name: camera id}``; raises :class:`InputError` naming the file and line for a
    line without an id, an id that is not a whole number or not among ``cameras``, or an image
    named twice with different cameras."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file (camera list)")
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the camera list ({getattr(exc, 'strerror', None) or exc})") from None
    out: dict[str, int] = {}
    for number, line in enumerate(lines, 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        fields = text.rsplit(None, 1)
        if len(fields) != 2:
            raise InputError(f"{path}:{number}: expected 'IMAGE_NAME CAMERA_ID', got {text!r}")
        name, ident = fields
        try:
            camera_id = int(ident)
        except ValueError:
            raise InputError(f"{path}:{number}: camera id {ident!r} is not a whole number") from None
        if camera_id not in cameras:
            raise InputError(f"{path}:{number}: camera id {camera_id} is not in the cameras file "
                             f"(ids {', '.join(map(str, sorted(cameras)))})")
        if out.get(name, camera_id) != camera_id:
            raise InputError(f"{path}:{number}: {name} is given cameras {out[name]} and {camera_id}")
        out[name] = camera_id
    if not out:
        raise InputError(f"{path}: no 'IMAGE_NAME CAMERA_ID' line (camera list)")
    return out


def assign_known_cameras(images: Sequence[tuple[Path, int, int]], cameras: dict[int, Camera], source: Path,
                         camera_list: dict[str, int] | None = None,
                         list_source: Path | None = None) -> list[Camera]:
    """The known camera of each image ``(path, width, height)``: the one ``camera_list`` names for it,
    else the only camera of ``cameras`` (from the file ``source``) whose size is the image's.

    Raises :class:`InputError` naming the image and the file when the named camera has another
    size, when no camera has the image's size, or when several do and the list does not say which
    (it is needed then: the lowest id is never taken silently)."""
    out = []
    for path, width, height in images:
        if camera_list is not None and path.name in camera_list:
            cam = cameras[camera_list[path.name]]
            check_camera_fits(cam, path, width, height, list_source or source)
            out.append(cam)
            continue
        fits = [cameras[k] for k in sorted(cameras) if (cameras[k].width, cameras[k].height) == (width, height)]
        if len(fits) == 1:
            out.append(fits[0])
        elif not fits:
            if len(cameras) == 1:
                check_camera_fits(next(iter(cameras.values())), path, width, height, source)
            sizes = ", ".join(f"{c.camera_id}: {c.width}x{c.height}" for c in cameras.values())
            raise InputError(f"{source}: no camera is for {width}x{height} images like {path.name} ({sizes})")
        else:
            ids = ", ".join(str(c.camera_id) for c in fits)
            where = f"; {list_source} does not name it" if list_source is not None else ""
            raise InputError(f"{source}: cameras {ids} all fit {path.name} ({width}x{height}){where}: give an "
                             f"image-to-camera list (--camera-list FILE, lines 'IMAGE_NAME CAMERA_ID')")
    return out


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
