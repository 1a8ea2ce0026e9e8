"""Reading images for the matching chain: grey values for the operators, 8-bit colour for the points.

:func:`load_image` reads 8- and 16-bit grey, RGB and RGBA images (PNG, JPEG, TIFF, and whatever
else OpenCV decodes) with ``cv2.imdecode(..., IMREAD_ANYDEPTH | IMREAD_ANYCOLOR)``, which keeps
16-bit samples, drops alpha, and applies the EXIF orientation (JPEG and PNG ``eXIf``; the TIFF
decoder applies the TIFF orientation tag itself), so the pixels come out as the camera meant
them to be seen. The orientation tag is read by our own small EXIF/TIFF parser and reported as
:attr:`Image.orientation_applied`.

Grey values are the luma ``0.299 R + 0.587 G + 0.114 B`` of the samples scaled to [0, 1]
(divided by 255 or 65535); a grey image is used as it is.

Every failure (missing, unreadable, empty, truncated or non-image file, unsupported sample
type) raises :class:`ImageError` naming the file and the problem. A JPEG without an end-of-image
marker after its scan data and a PNG whose chunks stop before ``IEND`` are reported as truncated
before decoding (OpenCV would either fail or return a half-decoded image).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

#: Luma weights of R, G, B (ITU-R BT.601).
LUMA_WEIGHTS = (0.299, 0.587, 0.114)
#: EXIF/TIFF tag of the orientation.
_ORIENTATION_TAG = 0x0112
_JPEG_MAGIC = b"\xff\xd8\xff"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_TIFF_MAGICS = (b"II*\x00", b"MM\x00*")
_EXIF_HEADER = b"Exif\x00\x00"
_JPEG_EOI = b"\xff\xd9"
_JPEG_SOS, _JPEG_APP1 = 0xDA, 0xE1
#: JPEG markers without a length field: TEM, RST0-7, SOI, EOI.
_JPEG_STANDALONE = {0x01, *range(0xD0, 0xDA)}


class ImageError(ValueError):
    """An image file that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True, eq=False)
class Image:
    """A decoded image.

    Attributes
    ----------
    gray : (H, W) float64 luma in [0, 1] (read-only)
    color : (H, W, 3) uint8 RGB, 16-bit samples rounded to 8 bits (read-only)
    path : the file
    bit_depth : 8 or 16, bits per sample of the file
    orientation_applied : EXIF orientation tag value (1 to 8) that was applied; 1 when the file
        has none
    """

    gray: np.ndarray
    color: np.ndarray
    path: Path
    bit_depth: int
    orientation_applied: int

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` after the orientation."""
        return self.gray.shape


def _image_format(data: bytes) -> str:
    if data.startswith(_JPEG_MAGIC):
        return "JPEG"
    if data.startswith(_PNG_MAGIC):
        return "PNG"
    if data[:4] in _TIFF_MAGICS:
        return "TIFF"
    return "unknown"


def _tiff_orientation(tiff: bytes) -> int | None:
    """The orientation tag of the first IFD of TIFF-structured bytes (EXIF or a TIFF file)."""
    if tiff[:2] == b"II":
        order = "<"
    elif tiff[:2] == b"MM":
        order = ">"
    else:
        return None
    try:
        magic, ifd = struct.unpack_from(order + "HI", tiff, 2)
        if magic != 42:
            return None
        (count,) = struct.unpack_from(order + "H", tiff, ifd)
        for k in range(count):
            tag, kind, n = struct.unpack_from(order + "HHI", tiff, ifd + 2 + 12 * k)
            if tag == _ORIENTATION_TAG and kind == 3 and n == 1:  # one SHORT, stored in the entry
                (value,) = struct.unpack_from(order + "H", tiff, ifd + 2 + 12 * k + 8)
                return value if 1 <= value <= 8 else None
    except struct.error:
        return None
    return None


def _scan_jpeg(data: bytes) -> tuple[int | None, int | None]:
    """(orientation from the EXIF APP1 segment, offset of the first start-of-scan marker)."""
    orientation = None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return orientation, None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _JPEG_STANDALONE:
            i += 2
            continue
        if marker == _JPEG_SOS:
            return orientation, i
        (length,) = struct.unpack_from(">H", data, i + 2)
        payload = data[i + 4 : i + 2 + length]
        if marker == _JPEG_APP1 and payload.startswith(_EXIF_HEADER) and orientation is None:
            orientation = _tiff_orientation(payload[len(_EXIF_HEADER) :])
        i += 2 + length
    return orientation, None


def _scan_png(data: bytes) -> tuple[int | None, bool]:
    """(orientation from an ``eXIf`` chunk, whether the chunks reach ``IEND`` within the file)."""
    orientation = None
    i = len(_PNG_MAGIC)
    while i + 8 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, i)
        end = i + 12 + length
        if end > len(data):
            return orientation, False
        if kind == b"eXIf":
            orientation = _tiff_orientation(data[i + 8 : i + 8 + length])
        if kind == b"IEND":
            return orientation, True
        i = end
    return orientation, False


def _orientation_and_check(data: bytes, fmt: str, name: str) -> int:
    """The orientation tag value (1 if none); raises :class:`ImageError` for a truncated file."""
    if fmt == "JPEG":
        orientation, sos = _scan_jpeg(data)
        if sos is None:
            raise ImageError(f"{name}: truncated or corrupt JPEG (no scan data found)")
        if data.find(_JPEG_EOI, sos) < 0:
            raise ImageError(f"{name}: truncated JPEG (no end-of-image marker after the scan data)")
    elif fmt == "PNG":
        orientation, complete = _scan_png(data)
        if not complete:
            raise ImageError(f"{name}: truncated PNG (the chunks stop before IEND)")
    elif fmt == "TIFF":
        orientation = _tiff_orientation(data)
    else:
        orientation = None
    return 1 if orientation is None else orientation


def _read_bytes(p: Path) -> bytes:
    if not p.exists():
        raise ImageError(f"{p}: no such file")
    if p.is_dir():
        raise ImageError(f"{p}: is a directory, not an image file")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ImageError(f"{p}: cannot be read ({exc.strerror or exc})") from exc
    if not data:
        raise ImageError(f"{p}: empty file (0 bytes)")
    return data


def _decode(data: bytes, fmt: str, name: str) -> np.ndarray:
    try:
        pixels = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    except cv2.error as exc:
        raise ImageError(f"{name}: OpenCV cannot decode it ({fmt} by its first bytes): {str(exc).strip()}") from exc
    if pixels is None or pixels.size == 0:
        what = "not an image format OpenCV reads" if fmt == "unknown" else f"a corrupt or unsupported {fmt} file"
        raise ImageError(f"{name}: cannot be decoded ({what})")
    return pixels


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def load_image(path: str | Path) -> Image:
    """Read an image file (see the module docstring).

    Parameters
    ----------
    path : the file

    Returns
    -------
    Image with ``gray`` in [0, 1], 8-bit RGB ``color``, the bit depth and the applied orientation.

    Raises
    ------
    ImageError
        If the file is missing, unreadable, empty, truncated, not an image, or has samples other
        than 8- or 16-bit unsigned integers.
    """
    p = Path(path)
    data = _read_bytes(p)
    fmt = _image_format(data)
    orientation = _orientation_and_check(data, fmt, str(p))
    pixels = _decode(data, fmt, str(p))
    if pixels.dtype == np.uint8:
        bit_depth, full_scale = 8, 255.0
    elif pixels.dtype == np.uint16:
        bit_depth, full_scale = 16, 65535.0
    else:
        raise ImageError(f"{p}: unsupported sample type {pixels.dtype} (only 8- and 16-bit unsigned integers)")
    if pixels.ndim == 3 and pixels.shape[2] == 1:
        pixels = pixels[:, :, 0]
    if pixels.ndim == 2:
        rgb = np.repeat(pixels[:, :, None], 3, axis=2)
        gray = pixels / full_scale
    elif pixels.ndim == 3 and pixels.shape[2] in (3, 4):
        rgb = pixels[:, :, 2::-1]  # BGR(A) -> RGB, alpha dropped
        gray = rgb[:, :, 0] * (LUMA_WEIGHTS[0] / full_scale)  # channel by channel: no (H, W, 3) float copy
        for c in (1, 2):
            gray += rgb[:, :, c] * (LUMA_WEIGHTS[c] / full_scale)
    else:
        raise ImageError(f"{p}: unsupported channel layout {pixels.shape}")
    if bit_depth == 16:
        color = ((rgb.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)  # round(v * 255 / 65535)
    else:
        color = np.ascontiguousarray(rgb)
    return Image(
        gray=_readonly(np.ascontiguousarray(gray, dtype=np.float64)),
        color=_readonly(np.ascontiguousarray(color)),
        path=p,
        bit_depth=bit_depth,
        orientation_applied=orientation,
    )
