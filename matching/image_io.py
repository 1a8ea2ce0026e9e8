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
type, an image too large) raises :class:`ImageError` naming the file and the problem, and nothing
else escapes. A JPEG without an end-of-image marker after its scan data and a PNG whose chunks
stop before ``IEND`` are reported as truncated before decoding (OpenCV would either fail or return
a half-decoded image). The width and height in a JPEG's, PNG's or TIFF's header are read before
decoding: an image of more than :data:`MAX_PIXELS` pixels is refused then, before the decoder
allocates its pixels (a damaged header can claim gigapixels for a file of a few kilobytes; OpenCV
itself only refuses more than 2**30), and so is a Huffman-coded JPEG whose header claims more
pixels than its scan data can hold at one bit per 8 x 8 block (libjpeg would make up all of them:
a 2.5 kB file whose header says 8000 x 8000 took 0.4 s and 430 MB to decode).

Damaged files that still decode are reported in :attr:`Image.damaged`. A JPEG whose entropy-coded
data is corrupt decodes with a libjpeg warning (``Corrupt JPEG data: 79 extraneous bytes before
marker 0xd9``, ``... premature end of data segment``, ``... bad Huffman code``, ``... found marker
0xd5 instead of RST0``, ``Premature end of JPEG file``), what could not be decoded made up; a TIFF
whose compressed strips are corrupt decodes after a libtiff error (``Using code not yet in
table``). libjpeg prints its warnings itself on the process's standard error (file descriptor 2),
and OpenCV logs libtiff's errors there; neither has a hook to receive them. So JPEGs and TIFFs are
decoded with descriptor 2 redirected into a pipe that a thread empties, under a module-level lock:
one such window at a time in the process (threads decoding JPEGs and TIFFs wait for each other
there, about 20 ms for 3 Mpixel, while the rest of :func:`load_image` runs in parallel; the window
itself adds about 0.5 ms), and ``os.fork`` waits for the window to close. What the decoders wrote
about damage becomes ``damaged``; everything else written to descriptor 2 in the window (libjpeg's
notes that are no damage, such as an unknown JFIF revision, OpenCV's other messages, other
threads' output, even a line being written just as the window closes) is written back to the
real standard error right after it, and the output of a child process that another thread
started during the window (and that inherited the pipe) is passed on as it comes.

Caveats: libjpeg sees only some damage (bits flipped inside the scan data often decode to wrong
pixels without a warning, and up to 5 stray bytes before the end-of-image marker are read ahead
unnoticed); with OpenCV's log level below warnings (``OPENCV_LOG_LEVEL``) the TIFF errors are not
seen; with descriptor 2 closed nothing is seen (the images load, ``damaged`` is None).
"""

from __future__ import annotations

import os
import re
import struct
import sys
import threading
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
#: JPEG start-of-frame markers (baseline, extended, progressive, lossless; Huffman and arithmetic).
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
#: TIFF tags of the image width and height.
_TIFF_WIDTH_TAG, _TIFF_HEIGHT_TAG = 0x0100, 0x0101
#: Largest image accepted, in pixels (width x height as the file's header gives them): 268
#: Mpixel, beyond the largest camera sensors; decoded, such an image takes about 3 GB.
MAX_PIXELS = 2**28
_IMREAD_FLAGS = cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR

#: The warnings libjpeg(-turbo) prints (``JWRN_*`` of its ``jerror.h``) that say the file's data
#: is damaged: the decoder skipped or made up some of it.
_LIBJPEG_DAMAGE = re.compile(
    r"Corrupt JPEG data: .*|Premature end of JPEG file|Inconsistent progression sequence for component "
    r"\d+ coefficient \d+|Invalid SOS parameters for sequential JPEG"
)
#: OpenCV's log lines (on standard error) of its TIFF decoder that say the pixels are not all the
#: file's: an error of libtiff (e.g. ``LZWDecode: Not enough data at scanline 0``, ``Using code not
#: yet in table``), after which OpenCV may still return the image, or a strip it failed to read.
_OPENCV_TIFF_DAMAGE = re.compile(
    r"\[\s*(?:WARN|ERROR)[^\]]*\]\s+global\s+grfmt_tiff\.cpp:\d+\s+"
    r"(?:TIFF_Error\s+(?P<error>.+)|readData\s+(?P<read>.*\bfailed\b.*))"
)
#: Bytes of Huffman-coded JPEG scan data that ``width x height`` pixels need at least, per pixel:
#: every 8 x 8 block of every component costs at least one bit in the first scan that holds it
#: (its DC code), and a component has at least 1 / 16 of the blocks of the full image (sampling
#: factors 1 to 4), so ``width * height <= 8 * 64 * 16 * scan_bytes``.
_JPEG_PIXELS_PER_SCAN_BYTE = 8 * 64 * 16
#: Start-of-frame markers of Huffman-coded JPEGs (baseline, extended, progressive, lossless).
_JPEG_SOF_HUFFMAN = {0xC0, 0xC1, 0xC2, 0xC3}
#: Different damage messages kept in :attr:`Image.damaged` (libtiff may repeat itself per strip).
_DAMAGE_REASONS_MAX = 4
#: Seconds to wait for the end of the captured output once the window is closed (it comes at
#: once unless a child process inherited the pipe, see :func:`_imdecode_capturing`).
_DRAIN_WAIT_S = 0.2
#: Held while descriptor 2 is redirected (:func:`_imdecode_capturing`).
_STDERR_LOCK = threading.Lock()


def _reset_lock_in_child() -> None:
    global _STDERR_LOCK
    _STDERR_LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):  # a fork waits for the window to close; the child gets a free lock
    os.register_at_fork(before=lambda: _STDERR_LOCK.acquire(), after_in_parent=lambda: _STDERR_LOCK.release(),
                        after_in_child=_reset_lock_in_child)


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
    damaged : why the decoded pixels are not all the file's: the decoder's messages about a
        JPEG or TIFF it found corrupt and decoded nevertheless (e.g. ``Corrupt JPEG data:
        premature end of data segment``, ``libtiff: Using code not yet in table``); None when
        the file decoded cleanly
    """

    gray: np.ndarray
    color: np.ndarray
    path: Path
    bit_depth: int
    orientation_applied: int
    damaged: str | None = None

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


def _tiff_ifd0(tiff: bytes) -> dict[int, int]:
    """Tag -> value of the entries of the first IFD of TIFF-structured bytes (EXIF or a TIFF file)
    that hold one SHORT or LONG in the entry itself (an empty dict where the structure is broken)."""
    if tiff[:2] == b"II":
        order = "<"
    elif tiff[:2] == b"MM":
        order = ">"
    else:
        return {}
    tags: dict[int, int] = {}
    try:
        magic, ifd = struct.unpack_from(order + "HI", tiff, 2)
        if magic != 42:
            return {}
        (count,) = struct.unpack_from(order + "H", tiff, ifd)
        for k in range(count):
            tag, kind, n = struct.unpack_from(order + "HHI", tiff, ifd + 2 + 12 * k)
            if n == 1 and kind in (3, 4) and tag not in tags:
                (value,) = struct.unpack_from(order + ("H" if kind == 3 else "I"), tiff, ifd + 2 + 12 * k + 8)
                tags[tag] = value
    except struct.error:
        pass
    return tags


def _tiff_orientation(tiff: bytes) -> int | None:
    """The orientation tag of the first IFD of TIFF-structured bytes (EXIF or a TIFF file)."""
    value = _tiff_ifd0(tiff).get(_ORIENTATION_TAG)
    return value if value is not None and 1 <= value <= 8 else None


def _scan_jpeg(data: bytes) -> tuple[int | None, int | None, tuple[int, int, int] | None]:
    """(orientation from the EXIF APP1 segment, offset of the first start-of-scan marker,
    (width, height, marker) of the first start-of-frame segment)."""
    orientation = size = None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return orientation, None, size
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _JPEG_STANDALONE:
            i += 2
            continue
        if marker == _JPEG_SOS:
            return orientation, i, size
        (length,) = struct.unpack_from(">H", data, i + 2)
        payload = data[i + 4 : i + 2 + length]
        if marker == _JPEG_APP1 and payload.startswith(_EXIF_HEADER) and orientation is None:
            orientation = _tiff_orientation(payload[len(_EXIF_HEADER) :])
        if marker in _JPEG_SOF and size is None and len(payload) >= 5:
            height, width = struct.unpack_from(">HH", payload, 1)  # precision, lines, samples per line
            size = (width, height, marker)
        i += 2 + length
    return orientation, None, size


def _scan_png(data: bytes) -> tuple[int | None, bool, tuple[int, int] | None]:
    """(orientation from an ``eXIf`` chunk, whether the chunks reach ``IEND`` within the file,
    (width, height) of the ``IHDR`` chunk)."""
    orientation = size = None
    i = len(_PNG_MAGIC)
    while i + 8 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, i)
        end = i + 12 + length
        if end > len(data):
            return orientation, False, size
        if kind == b"IHDR" and size is None and length >= 8:
            size = struct.unpack_from(">II", data, i + 8)
        if kind == b"eXIf":
            orientation = _tiff_orientation(data[i + 8 : i + 8 + length])
        if kind == b"IEND":
            return orientation, True, size
        i = end
    return orientation, False, size


def _orientation_and_check(data: bytes, fmt: str, name: str) -> int:
    """The orientation tag value (1 if none); raises :class:`ImageError` for a truncated file, one
    whose header gives more than :data:`MAX_PIXELS` pixels, and a Huffman-coded JPEG whose header
    gives more pixels than its scan data can hold (libjpeg would make up all of them)."""
    size = frame = None
    if fmt == "JPEG":
        orientation, sos, frame = _scan_jpeg(data)
        if sos is None:
            raise ImageError(f"{name}: truncated or corrupt JPEG (no scan data found)")
        if data.find(_JPEG_EOI, sos) < 0:
            raise ImageError(f"{name}: truncated JPEG (no end-of-image marker after the scan data)")
        size = None if frame is None else frame[:2]
    elif fmt == "PNG":
        orientation, complete, size = _scan_png(data)
        if not complete:
            raise ImageError(f"{name}: truncated PNG (the chunks stop before IEND)")
    elif fmt == "TIFF":
        tags = _tiff_ifd0(data)
        orientation = _tiff_orientation(data)
        if _TIFF_WIDTH_TAG in tags and _TIFF_HEIGHT_TAG in tags:
            size = (tags[_TIFF_WIDTH_TAG], tags[_TIFF_HEIGHT_TAG])
    else:
        orientation = None
    if size is not None and size[0] * size[1] > MAX_PIXELS:
        raise ImageError(
            f"{name}: {size[0]} x {size[1]} pixels by its {fmt} header, more than the {MAX_PIXELS} "
            f"(2**{MAX_PIXELS.bit_length() - 1}) accepted (a damaged header or an image too large to use)"
        )
    if frame is not None and frame[2] in _JPEG_SOF_HUFFMAN:
        scan_bytes = len(data) - sos
        if frame[0] * frame[1] > _JPEG_PIXELS_PER_SCAN_BYTE * scan_bytes:
            raise ImageError(
                f"{name}: {frame[0]} x {frame[1]} pixels by its JPEG header, more than its {scan_bytes} bytes "
                f"of scan data can hold (a damaged header or a file cut short)"
            )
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


def _imdecode(buf: np.ndarray) -> np.ndarray | None:
    return cv2.imdecode(buf, _IMREAD_FLAGS)


def _write_fd(fd: int, data: bytes) -> None:
    """All of ``data`` to the descriptor ``fd`` (dropped if it cannot be written)."""
    view = memoryview(data)
    try:
        while view:
            view = view[os.write(fd, view) :]
    except OSError:
        pass


def _damage(line: str) -> str | None:
    """The reason a line the decoders printed gives for damage (None: it says none)."""
    if _LIBJPEG_DAMAGE.fullmatch(line):
        return line
    tiff = _OPENCV_TIFF_DAMAGE.fullmatch(line)
    if tiff:
        return f"libtiff: {tiff['error']}" if tiff["error"] else tiff["read"]
    return None


class _Drain(threading.Thread):
    """Reads the read end of a pipe until end-of-file: keeps what arrives until :meth:`take`,
    then writes what still arrives to a descriptor (the real standard error) and closes both."""

    def __init__(self, fd: int) -> None:
        super().__init__(name="image_io-stderr", daemon=True)
        self.fd = fd
        self.chunks: list[bytes] = []
        self.forward_to: int | None = None
        self.finished = False
        self.lock = threading.Lock()

    def run(self) -> None:
        try:
            while True:
                try:
                    chunk = os.read(self.fd, 65536)
                except OSError:
                    break
                if not chunk:
                    break
                with self.lock:
                    target = self.forward_to
                    if target is None:
                        self.chunks.append(chunk)
                if target is not None and target >= 0:
                    _write_fd(target, chunk)
        finally:
            os.close(self.fd)
            with self.lock:
                self.finished = True
                if self.forward_to is not None and self.forward_to >= 0:
                    os.close(self.forward_to)

    def take(self, forward_to: int | None) -> bytes:
        """What was read so far; what is read from now on goes to ``forward_to`` (closed at the
        end; None: dropped)."""
        with self.lock:
            data = b"".join(self.chunks)
            self.chunks = []
            if self.finished:
                if forward_to is not None:
                    os.close(forward_to)
            else:
                self.forward_to = -1 if forward_to is None else forward_to
        return data


def _imdecode_capturing(buf: np.ndarray) -> tuple[np.ndarray | None, list[str]]:
    """``cv2.imdecode`` with descriptor 2 redirected into a pipe (see the module docstring): the
    pixels and the damage the decoders reported (:func:`_damage`), each reason once, in the order
    printed. The rest of what was written there is written back to the real descriptor 2, also
    when the decoder raises.

    A thread (:class:`_Drain`) empties the pipe while the decoder runs (it never fills up) and
    reads it to its end: the end comes once no descriptor and no ``write`` in progress refers to
    the pipe any more, so a line another thread was writing just as the window closed is not
    lost. A child process that inherited the pipe keeps it open: after :data:`_DRAIN_WAIT_S`
    the text so far is used and the rest is passed on to the real standard error as it comes."""
    with _STDERR_LOCK:
        try:
            sys.stderr.flush()  # text that Python holds goes to the real standard error first
        except (AttributeError, OSError, ValueError):
            pass
        try:
            saved = os.dup(2)
        except OSError:  # no standard error (descriptor 2 closed): nothing the decoders print is seen
            return _imdecode(buf), []
        try:
            r, w = os.pipe()
        except OSError:
            os.close(saved)
            return _imdecode(buf), []
        drain, started = _Drain(r), False
        try:
            drain.start()
            started = True
            os.dup2(w, 2)
        except (OSError, RuntimeError):  # no thread or no redirection: decoded unobserved
            os.close(w)  # a started drain then reads the end of the pipe and closes it
            if not started:
                os.close(r)
            os.close(saved)
            return _imdecode(buf), []
        os.close(w)  # descriptor 2 holds the pipe's write end alone
        try:
            pixels = _imdecode(buf)
        finally:
            os.dup2(saved, 2)
            drain.join(_DRAIN_WAIT_S)
            try:
                forward_to = os.dup(saved) if drain.is_alive() else None
            except OSError:
                forward_to = None
            captured = drain.take(forward_to)
            damage, other = [], []
            for line in captured.splitlines(keepends=True):
                reason = _damage(line.rstrip(b"\r\n").decode("utf-8", "replace").strip())
                if reason is None:
                    other.append(line)
                elif reason not in damage:
                    damage.append(reason)
            if other:
                _write_fd(saved, b"".join(other))
            os.close(saved)
    return pixels, damage


def _decode(data: bytes, fmt: str, name: str) -> tuple[np.ndarray, str | None]:
    """The decoded pixels and, for a JPEG or TIFF, the damage its decoder reported (None if none)."""
    buf = np.frombuffer(data, dtype=np.uint8)
    damage: list[str] = []
    try:
        if fmt in ("JPEG", "TIFF"):
            pixels, damage = _imdecode_capturing(buf)
        else:
            pixels = _imdecode(buf)
    except cv2.error as exc:
        raise ImageError(f"{name}: OpenCV cannot decode it ({fmt} by its first bytes): {str(exc).strip()}") from exc
    except MemoryError as exc:
        raise ImageError(f"{name}: not enough memory to decode it ({fmt} by its first bytes)") from exc
    if pixels is None or pixels.size == 0:
        what = "not an image format OpenCV reads" if fmt == "unknown" else f"a corrupt or unsupported {fmt} file"
        reason = f": {'; '.join(damage)}" if damage else ""
        raise ImageError(f"{name}: cannot be decoded ({what}){reason}")
    if len(damage) > _DAMAGE_REASONS_MAX:
        damage = [*damage[:_DAMAGE_REASONS_MAX], f"and {len(damage) - _DAMAGE_REASONS_MAX} more"]
    return pixels, ("; ".join(damage) if damage else None)


#: Rows of the luma sum at a time (:func:`_luma`): its float64 temporaries stay a band's size.
_LUMA_BAND_ROWS = 256


def _luma(rgb: np.ndarray, full_scale: float) -> np.ndarray:
    """(H, W) float64 luma of (H, W, 3) RGB samples, channel by channel in bands of rows (the same
    values as the whole-image sum, without an (H, W, 3) float copy or a full-size temporary)."""
    gray = np.empty(rgb.shape[:2], dtype=np.float64)
    for r in range(0, rgb.shape[0], _LUMA_BAND_ROWS):
        band = gray[r:r + _LUMA_BAND_ROWS]
        np.multiply(rgb[r:r + _LUMA_BAND_ROWS, :, 0], LUMA_WEIGHTS[0] / full_scale, out=band)
        for c in (1, 2):
            band += rgb[r:r + _LUMA_BAND_ROWS, :, c] * (LUMA_WEIGHTS[c] / full_scale)
    return gray


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _convert(pixels: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray, int]:
    """Decoded samples -> (grey values in [0, 1], 8-bit RGB, bits per sample), both read-only."""
    if pixels.dtype == np.uint8:
        bit_depth, full_scale = 8, 255.0
    elif pixels.dtype == np.uint16:
        bit_depth, full_scale = 16, 65535.0
    else:
        raise ImageError(f"{name}: unsupported sample type {pixels.dtype} (only 8- and 16-bit unsigned integers)")
    if pixels.ndim == 3 and pixels.shape[2] == 1:
        pixels = pixels[:, :, 0]
    if pixels.ndim == 2:
        rgb = np.repeat(pixels[:, :, None], 3, axis=2)
        gray = pixels / full_scale
    elif pixels.ndim == 3 and pixels.shape[2] in (3, 4):
        rgb = pixels[:, :, 2::-1]  # BGR(A) -> RGB, alpha dropped
        gray = _luma(rgb, full_scale)
    else:
        raise ImageError(f"{name}: unsupported channel layout {pixels.shape}")
    if bit_depth == 16:
        color = ((rgb.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)  # round(v * 255 / 65535)
    else:
        color = np.ascontiguousarray(rgb)
    return (_readonly(np.ascontiguousarray(gray, dtype=np.float64)), _readonly(np.ascontiguousarray(color)),
            bit_depth)


def load_image(path: str | Path) -> Image:
    """Read an image file (see the module docstring).

    Parameters
    ----------
    path : the file

    Returns
    -------
    Image with ``gray`` in [0, 1], 8-bit RGB ``color``, the bit depth, the applied orientation and,
    for a JPEG or TIFF that decoded although its decoder found it corrupt, why it is ``damaged``.

    Raises
    ------
    ImageError
        If the file is missing, unreadable, empty, truncated, not an image, larger than
        :data:`MAX_PIXELS` (or than a JPEG's data can hold), too large for the memory, or has
        samples other than 8- or 16-bit unsigned integers.
    """
    p = Path(path)
    data = _read_bytes(p)
    fmt = _image_format(data)
    orientation = _orientation_and_check(data, fmt, str(p))
    pixels, damaged = _decode(data, fmt, str(p))
    try:
        gray, color, bit_depth = _convert(pixels, str(p))
    except MemoryError:
        raise ImageError(f"{p}: not enough memory for its {pixels.shape[1]} x {pixels.shape[0]} pixels") from None
    return Image(
        gray=gray,
        color=color,
        path=p,
        bit_depth=bit_depth,
        orientation_applied=orientation,
        damaged=damaged,
    )
