"""Fuzz tests of the input loaders (issue 14): :func:`matching.image_io.load_image` and
:func:`sfm.inputs.read_known_cameras` on damaged files.

Small source files are made here (JPEG, PNG, TIFF; grey and colour, 8 and 16 bits, with and
without EXIF orientation, progressive and with restart markers) and mutated by seeded
:class:`numpy.random.Generator` draws: truncated at random offsets, 1 to 20 bytes flipped, bytes
inserted or deleted, the width and height in the header set to huge or zero values; and valid
``cameras.txt`` files edited at random (fields deleted, duplicated or replaced by random tokens,
NaN, inf, negative or huge numbers, unknown models, lines duplicated, binary garbage, non-UTF-8
bytes, CRLF line endings, a byte-order mark). Every case must end in a clean load (sane shape,
type and values) or in the loader's own error naming the file; nothing else may escape.
"""

from __future__ import annotations

import collections
import functools
import re
import struct
import zlib

import cv2
import numpy as np
import pytest

from matching.image_io import MAX_PIXELS, Image, ImageError, load_image
from sfm.geometry.camera import CAMERA_MODELS, Camera
from sfm.inputs import InputError, read_known_cameras

SEED = 14
#: Seeded cases of each kind (images: per source file; cameras: in all).
IMAGE_CASES_PER_SOURCE = 36
CAMERA_CASES = 240


# ---------------------------------------------------------------------- source images

def _texture(height: int, width: int, channels: int, dtype, seed: int) -> np.ndarray:
    """Smooth random texture with edges, ``(H, W)`` or ``(H, W, C)`` of ``dtype``, full range."""
    rng = np.random.default_rng(seed)
    coarse = rng.random((height // 8 + 1, width // 8 + 1, channels))
    field = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC).reshape(height, width, channels)
    field += 0.25 * (rng.random((height, width, channels)) > 0.9)
    field = np.clip(field, 0.0, 1.0) * np.iinfo(dtype).max
    out = np.round(field).astype(dtype)
    return out[:, :, 0] if channels == 1 else out


def _exif_app1(orientation: int) -> bytes:
    ifd = struct.pack("<H", 1) + struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack("<I", 0)
    payload = b"Exif\x00\x00" + b"II" + struct.pack("<HI", 42, 8) + ifd
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def _encode(ext: str, pixels: np.ndarray, params: tuple = ()) -> bytes:
    ok, buf = cv2.imencode(ext, pixels, list(params))
    assert ok
    return buf.tobytes()


@functools.lru_cache(maxsize=1)
def sources() -> dict[str, bytes]:
    """Name (ending in the file type) -> the bytes of a valid 64 x 48 image file."""
    h, w = 48, 64
    grey8, colour8 = _texture(h, w, 1, np.uint8, 1), _texture(h, w, 3, np.uint8, 2)
    grey16, colour16, rgba8 = _texture(h, w, 1, np.uint16, 3), _texture(h, w, 3, np.uint16, 4), _texture(h, w, 4, np.uint8, 5)
    jpeg = _encode(".jpg", colour8, (cv2.IMWRITE_JPEG_QUALITY, 90))
    return {
        "grey8.jpg": _encode(".jpg", grey8, (cv2.IMWRITE_JPEG_QUALITY, 90)),
        "colour8.jpg": jpeg,
        "exif6.jpg": jpeg[:2] + _exif_app1(6) + jpeg[2:],
        "progressive.jpg": _encode(".jpg", colour8, (cv2.IMWRITE_JPEG_PROGRESSIVE, 1)),
        "restart.jpg": _encode(".jpg", colour8, (cv2.IMWRITE_JPEG_RST_INTERVAL, 2)),
        "grey8.png": _encode(".png", grey8),
        "colour8.png": _encode(".png", colour8),
        "grey16.png": _encode(".png", grey16),
        "colour16.png": _encode(".png", colour16),
        "rgba8.png": _encode(".png", rgba8),
        "grey8.tif": _encode(".tiff", grey8),
        "colour8.tif": _encode(".tiff", colour8),
        "colour16.tif": _encode(".tiff", colour16),
    }


# ---------------------------------------------------------------------- image mutations

def _truncate(data: bytes, rng: np.random.Generator) -> bytes:
    return data[: int(rng.integers(1, len(data)))]


def _cut_closed(data: bytes, rng: np.random.Generator) -> bytes:
    """Cut at a random offset and closed with the format's end marker, as a broken copy may be."""
    end = {b"\xff\xd8": b"\xff\xd9", b"\x89P": b"\x00\x00\x00\x00IEND\xaeB`\x82"}.get(data[:2], b"")
    return data[: int(rng.integers(1, len(data)))] + end


def _flip(data: bytes, rng: np.random.Generator) -> bytes:
    out = bytearray(data)
    for pos in rng.integers(0, len(data), int(rng.integers(1, 21))):
        out[pos] ^= int(rng.integers(1, 256))
    return bytes(out)


def _insert(data: bytes, rng: np.random.Generator) -> bytes:
    pos = int(rng.integers(0, len(data) + 1))
    return data[:pos] + rng.integers(0, 256, int(rng.integers(1, 17)), dtype=np.uint8).tobytes() + data[pos:]


def _delete(data: bytes, rng: np.random.Generator) -> bytes:
    pos = int(rng.integers(0, len(data)))
    return data[:pos] + data[pos + int(rng.integers(1, 17)) :]


#: (width, height) written into headers; None keeps the value.
_HUGE_SIZES = ((65535, 65535), (65535, None), (None, 65535), (0, None), (None, 0), (2**31 - 1, None),
               (2**16, 2**16), (2**14, 2**14 + 1), (2**32 - 1, 2**32 - 1), (8000, 8000), (20000, None), (None, 20000))


def _with_size(data: bytes, name: str, size: tuple[int | None, int | None]) -> bytes:
    """``data`` with the width and height of its header replaced (clipped to the field's range)."""
    out = bytearray(data)
    if name.endswith(".jpg"):
        i = 2
        while out[i + 1] not in (0xC0, 0xC1, 0xC2):
            i += 2 + struct.unpack_from(">H", out, i + 2)[0]
        height, width = struct.unpack_from(">HH", out, i + 5)
        w, h = (min(v, 65535) if v is not None else old for v, old in zip(size, (width, height)))
        struct.pack_into(">HH", out, i + 5, h, w)
    elif name.endswith(".png"):
        width, height = struct.unpack_from(">II", out, 16)
        w, h = (min(v, 2**32 - 1) if v is not None else old for v, old in zip(size, (width, height)))
        struct.pack_into(">II", out, 16, w, h)
        struct.pack_into(">I", out, 29, zlib.crc32(bytes(out[12:29])))  # a valid IHDR CRC
    else:  # TIFF, little-endian as OpenCV writes it
        order = "<" if out[:2] == b"II" else ">"
        (ifd,) = struct.unpack_from(order + "I", out, 4)
        (count,) = struct.unpack_from(order + "H", out, ifd)
        for k in range(count):
            entry = ifd + 2 + 12 * k
            tag, kind = struct.unpack_from(order + "HH", out, entry)
            value = {0x0100: size[0], 0x0101: size[1]}.get(tag)
            if value is None:
                continue
            if kind == 3:  # SHORT: made a LONG to hold any value
                struct.pack_into(order + "HI", out, entry + 2, 4, 1)
            struct.pack_into(order + "I", out, entry + 8, min(value, 2**32 - 1))
    return bytes(out)


MUTATIONS = ("truncate", "cut_closed", "flip", "insert", "delete", "header")


def mutate(name: str, data: bytes, kind: str, rng: np.random.Generator) -> bytes:
    if kind == "header":
        return _with_size(data, name, _HUGE_SIZES[int(rng.integers(len(_HUGE_SIZES)))])
    return {"truncate": _truncate, "cut_closed": _cut_closed, "flip": _flip, "insert": _insert,
            "delete": _delete}[kind](data, rng)


def image_cases() -> list[tuple[str, str, int]]:
    """(source name, mutation, case seed): every mutation on every source, seeded."""
    rng = np.random.default_rng(SEED)
    names = sorted(sources())
    kinds = [MUTATIONS[k % len(MUTATIONS)] for k in range(IMAGE_CASES_PER_SOURCE)]
    return [(name, kind, int(rng.integers(2**31))) for name in names for kind in kinds]


def check_image(image: Image, path, name: str) -> None:
    """What a clean load gives: sane shape, types and value range."""
    assert isinstance(image, Image) and image.path == path
    h, w = image.shape
    assert h >= 1 and w >= 1 and h * w <= MAX_PIXELS
    assert image.gray.dtype == np.float64 and image.gray.shape == (h, w)
    assert image.color.dtype == np.uint8 and image.color.shape == (h, w, 3)
    assert np.isfinite(image.gray).all() and image.gray.min() >= 0.0 and image.gray.max() <= 1.0
    assert image.bit_depth in (8, 16) and 1 <= image.orientation_applied <= 8
    if name.endswith(".jpg"):
        assert image.bit_depth == 8
    assert image.damaged is None or (isinstance(image.damaged, str) and image.damaged)


def load_or_clean_error(path, name: str) -> str:
    """``load_image(path)``: "loaded", "damaged" (loaded, with a reason) or "error" (an ImageError
    naming the file); anything else escapes and fails the test."""
    try:
        image = load_image(path)
    except ImageError as exc:
        assert str(path) in str(exc), str(exc)
        return "error"
    check_image(image, path, name)
    return "damaged" if image.damaged else "loaded"


@pytest.mark.parametrize("name", sorted(sources()))
def test_sources_load_cleanly(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(sources()[name])
    image = load_image(path)
    check_image(image, path, name)
    assert image.damaged is None
    assert image.shape == ((64, 48) if name == "exif6.jpg" else (48, 64))


_IMAGE_CASES = image_cases()
#: Outcomes each file type must reach at least this often: the mutations neither all fail early
#: nor all pass (JPEGs load sound, damaged or not at all; TIFFs damaged or not at all; PNGs, whose
#: chunks have CRCs, fail).
_IMAGE_OUTCOMES_AT_LEAST = {
    "jpg": {"loaded": 5, "damaged": 20, "error": 20},
    "png": {"error": 50},
    "tif": {"damaged": 3, "error": 20},
}


@pytest.mark.parametrize("ext", sorted(_IMAGE_OUTCOMES_AT_LEAST))
def test_mutated_images_load_or_fail_cleanly(tmp_path, ext):
    """Every seeded case of one file type: a clean load or an ImageError naming the file."""
    outcomes: collections.Counter = collections.Counter()
    for name, kind, seed in _IMAGE_CASES:
        if not name.endswith("." + ext):
            continue
        data = mutate(name, sources()[name], kind, np.random.default_rng(seed))
        path = tmp_path / f"{kind}-{seed}-{name}"
        path.write_bytes(data)
        try:
            outcomes[load_or_clean_error(path, name)] += 1
        except Exception as exc:  # name the case, keep the traceback
            raise AssertionError(f"case {name} {kind} seed {seed}: {type(exc).__name__}: {exc}") from exc
        path.unlink()
    for outcome, least in _IMAGE_OUTCOMES_AT_LEAST[ext].items():
        assert outcomes[outcome] >= least, outcomes


def test_cases_cover_every_source_and_mutation():
    assert len(_IMAGE_CASES) >= 400
    assert {kind for _, kind, _ in _IMAGE_CASES} == set(MUTATIONS)
    assert {name for name, _, _ in _IMAGE_CASES} == set(sources())


@pytest.mark.parametrize("name", ["colour8.jpg", "grey8.png", "colour16.tif"])
def test_header_beyond_the_pixel_limit_is_refused_before_decoding(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(_with_size(sources()[name], name, (65535, 65535)))
    with pytest.raises(ImageError, match=re.escape(str(path)) + r".*65535 x 65535 pixels.*header"):
        load_image(path)


# ---------------------------------------------------------------------- cameras.txt

CAMERAS_TXT = (
    "# Camera list with one line of data per camera:\n"
    "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
    "# Number of cameras: 4\n"
    "1 PINHOLE 640 480 500.5 501.25 320.5 240.5\n"
    "2 SIMPLE_RADIAL 1024 768 800 512 384 -0.01\n"
    "3 OPENCV 3072 2048 2759.5 2764.2 1520.7 1006.8 -0.05 0.02 0.001 -0.0005\n"
    "\n"
    "7 SIMPLE_PINHOLE 64 48 60 32 24\n"
)

_TOKENS = ("nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e309", "-1e309", "1e308", "0", "-0", "-1", "-500",
           "0.0", "1e-320", "99999999999999999999", "-99999999999999999999", "4294967295", "4294967296",
           "3.5", "1,5", "0x10", "1_000", "٣", "", "PINHOLE", "pinhole", "FISHEYE", "SIMPLE_RADIAL_FISHEYE",
           "OPENCV", "RADIAL", "#", "\x00", "é", "1" * 5000, "--1", "+7", "1e", ".", "e5")


def _edit_line(tokens: list[str], rng: np.random.Generator) -> list[str]:
    kind = int(rng.integers(4))
    if not tokens:
        return [str(rng.choice(_TOKENS))]
    pos = int(rng.integers(len(tokens)))
    if kind == 0:  # a field deleted
        return tokens[:pos] + tokens[pos + 1 :]
    if kind == 1:  # a field duplicated
        return tokens[: pos + 1] + tokens[pos:]
    if kind == 2:  # a field replaced by a token
        return tokens[:pos] + [str(rng.choice(_TOKENS))] + tokens[pos + 1 :]
    return tokens[:pos] + [rng.integers(33, 127, int(rng.integers(1, 8)), dtype=np.uint8).tobytes().decode()] + tokens[pos + 1 :]


def mutate_cameras(rng: np.random.Generator) -> bytes:
    """A seeded random edit of :data:`CAMERAS_TXT`, as bytes."""
    lines = CAMERAS_TXT.splitlines()
    for _ in range(int(rng.integers(1, 4))):
        kind = int(rng.integers(8))
        k = int(rng.integers(len(lines))) if lines else 0
        if kind <= 2 and lines:  # fields of a line edited
            lines[k] = " ".join(_edit_line(lines[k].split(), rng))
        elif kind == 3 and lines:  # a line duplicated
            lines.insert(k, lines[k])
        elif kind == 4 and lines:  # a line deleted
            del lines[k]
        elif kind == 5:  # a line of random printable text
            lines.insert(k, rng.integers(32, 127, int(rng.integers(0, 40)), dtype=np.uint8).tobytes().decode())
        elif kind == 6 and lines:  # the separators changed
            lines[k] = lines[k].replace(" ", str(rng.choice(["\t", "  ", " \t ", ",", ";"])))
        elif kind == 7 and lines:  # the id of a line made that of another
            tokens = lines[k].split()
            if tokens and not tokens[0].startswith("#"):
                lines[k] = " ".join([str(rng.choice(["1", "2", "3", "7", "01", "-3"])), *tokens[1:]])
    data = ("\r\n" if rng.random() < 0.2 else "\n").join(lines).encode("utf-8")
    if rng.random() < 0.15:
        data = b"\xef\xbb\xbf" + data
    if rng.random() < 0.15:  # binary garbage, often not UTF-8
        pos = int(rng.integers(len(data) + 1))
        data = data[:pos] + rng.integers(0, 256, int(rng.integers(1, 30)), dtype=np.uint8).tobytes() + data[pos:]
    return data


def check_cameras(cameras) -> None:
    assert isinstance(cameras, dict) and cameras
    for key, cam in cameras.items():
        assert isinstance(cam, Camera) and cam.camera_id == key
        assert cam.model in CAMERA_MODELS and len(cam.params) == len(CAMERA_MODELS[cam.model])
        assert np.isfinite(cam.params).all() and (cam.focal > 0).all()
        assert cam.width >= 1 and cam.height >= 1


def read_or_clean_error(path, n_lines: int) -> str:
    """``read_known_cameras(path)``: "loaded" (sane cameras) or "error" (an InputError starting with
    the file, and a line number of it where it names one); anything else escapes."""
    try:
        cameras = read_known_cameras(path)
    except InputError as exc:
        message = str(exc)
        assert message.startswith(str(path)), message
        line = re.match(re.escape(str(path)) + r":(\d+):", message)
        if line:
            assert 1 <= int(line.group(1)) <= max(n_lines, 1), message
        return "error"
    check_cameras(cameras)
    return "loaded"


def test_valid_cameras_txt_reads(tmp_path):
    path = tmp_path / "cameras.txt"
    path.write_text(CAMERAS_TXT)
    cameras = read_known_cameras(path)
    assert sorted(cameras) == [1, 2, 3, 7]
    np.testing.assert_allclose(cameras[1].params, [500.5, 501.25, 320.0, 240.0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("variant", ["crlf", "bom", "bom_crlf", "cr", "tabs", "trailing_blanks"])
def test_harmless_variants_of_cameras_txt_read_the_same(tmp_path, variant):
    path = tmp_path / "cameras.txt"
    path.write_text(CAMERAS_TXT)
    expected = read_known_cameras(path)
    data = CAMERAS_TXT.encode()
    data = {
        "crlf": data.replace(b"\n", b"\r\n"),
        "bom": b"\xef\xbb\xbf" + data,
        "bom_crlf": b"\xef\xbb\xbf" + data.replace(b"\n", b"\r\n"),
        "cr": data.replace(b"\n", b"\r"),
        "tabs": data.replace(b" ", b"\t"),
        "trailing_blanks": data.replace(b"\n", b"  \n") + b"\n\n   \n",
    }[variant]
    path.write_bytes(data)
    assert read_known_cameras(path) == expected


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("", "no cameras"),
        ("# only\n# comments\n", "no cameras"),
        ("\ufeff", "no cameras"),
        ("\ufeff# c\r\n\r\n", "no cameras"),
        ("1 PINHOLE 640 480 nan 500 320 240\n", ":1: params must be finite: fx is 'nan'"),
        ("1 PINHOLE 640 480 500 500 inf 240\n", ":1: params must be finite: cx is 'inf'"),
        ("1 PINHOLE 640 480 1e999 500 320 240\n", ":1: params must be finite: fx is '1e999', beyond the float64 range"),
        ("1 PINHOLE 640 480 -500 500 320 240\n", ":1: camera: focal length must be > 0"),
        ("1 PINHOLE 0 480 500 500 320 240\n", ":1: WIDTH 0 is out of range (1 to 2147483647)"),
        ("1 PINHOLE 640 -480 500 500 320 240\n", ":1: HEIGHT -480 is out of range"),
        ("-1 PINHOLE 640 480 500 500 320 240\n", ":1: CAMERA_ID -1 is out of range (0 to 4294967294)"),
        ("4294967295 PINHOLE 640 480 500 500 320 240\n", ":1: CAMERA_ID 4294967295 is out of range"),
        ("1 PINHOLE 99999999999 480 500 500 320 240\n", ":1: WIDTH 99999999999 is out of range"),
        ("1 PINHOLE " + "9" * 5000 + " 480 500 500 320 240\n", ":1: WIDTH '99999"),
        ("1 PINHOLE 1_000 480 500 500 320 240\n", ":1: WIDTH is not an integer: '1_000'"),
        ("1 PINHOLE 640 480 5_00 500 320 240\n", ":1: param fx is not a number: '5_00'"),
        ("1 PINHOLE 640 480 \u0665\u0660\u0660 500 320 240\n", ":1: param fx is not a number"),
        ("1 FISHEYE 640 480 500 500 320 240\n", ":1: unknown model 'FISHEYE'"),
        ("# c\n1 PINHOLE 640 480 500 500 320 240\n1 PINHOLE 640 480 500 500 320 240\n", ":3: camera id 1 appears twice"),
        ("# c\n1 PINHOLE 640 480 500 500 320\n", ":2: model PINHOLE needs 4 params"),
        ("# c\n\n1 PINHOLE 640 480 500 \xff 320 240\n", ":3: not UTF-8 text"),
    ],
)
def test_bad_cameras_txt_names_file_and_line(tmp_path, text, fragment):
    path = tmp_path / "cameras.txt"
    path.write_bytes(text.encode("latin-1") if "\xff" in text else text.encode("utf-8"))
    with pytest.raises(InputError) as info:
        read_known_cameras(path)
    message = str(info.value)
    assert message.startswith(str(path)) and fragment in message, message


def test_mutated_cameras_txt_load_or_fail_cleanly(tmp_path):
    """Every seeded case: cameras with finite params and positive sizes, or an InputError naming
    the file (and a line of it); both outcomes reached."""
    outcomes: collections.Counter = collections.Counter()
    for case in range(CAMERA_CASES):
        data = mutate_cameras(np.random.default_rng([SEED, case]))
        path = tmp_path / f"cameras-{case}.txt"
        path.write_bytes(data)
        try:
            outcomes[read_or_clean_error(path, len(data.splitlines()))] += 1
        except Exception as exc:
            raise AssertionError(f"case {case}: {data[:200]!r}: {type(exc).__name__}: {exc}") from exc
    assert outcomes["loaded"] >= 20 and outcomes["error"] >= 60, outcomes
