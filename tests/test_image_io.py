"""Tests of image reading :mod:`matching.image_io`."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from matching.image_io import LUMA_WEIGHTS, Image, ImageError, load_image


def exif_app1(orientation: int, byte_order: str = "<") -> bytes:
    """A minimal JPEG APP1 segment: EXIF header, TIFF header, IFD0 with one Orientation entry."""
    mark = b"II" if byte_order == "<" else b"MM"
    ifd = struct.pack(byte_order + "H", 1) + struct.pack(byte_order + "HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(byte_order + "I", 0)
    payload = b"Exif\x00\x00" + mark + struct.pack(byte_order + "HI", 42, 8) + ifd
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def blocky_bgr(height: int = 48, width: int = 80, seed: int = 0, block: int = 8) -> np.ndarray:
    """``block`` x ``block`` squares of random colours, BGR uint8 (16 survives JPEG's chroma subsampling)."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 256, (height // block, width // block, 3), dtype=np.uint8)
    return np.repeat(np.repeat(blocks, block, axis=0), block, axis=1)


def jpeg_bytes(bgr: np.ndarray, orientation: int | None = None, byte_order: str = "<") -> bytes:
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    data = buf.tobytes()
    if orientation is None:
        return data
    return data[:2] + exif_app1(orientation, byte_order) + data[2:]


def expected_luma(bgr: np.ndarray, full_scale: float) -> np.ndarray:
    rgb = bgr[..., 2::-1].astype(np.float64)
    return rgb @ np.array(LUMA_WEIGHTS) / full_scale


#: What the EXIF orientation asks for, applied to the stored pixels (rows, columns, channels).
ORIENT = {
    1: lambda a: a,
    2: lambda a: a[:, ::-1],
    3: lambda a: a[::-1, ::-1],
    4: lambda a: a[::-1],
    5: lambda a: a.transpose(1, 0, 2),
    6: lambda a: np.rot90(a, -1),  # 90 degrees clockwise
    7: lambda a: a.transpose(1, 0, 2)[::-1, ::-1],
    8: lambda a: np.rot90(a, 1),
}


@pytest.mark.parametrize("ext", ["png", "tiff"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("channels", [1, 3, 4])
def test_lossless_round_trip(tmp_path, ext, dtype, channels):
    rng = np.random.default_rng(channels + 10 * (dtype == np.uint16))
    full = np.iinfo(dtype).max
    shape = (23, 31) if channels == 1 else (23, 31, channels)
    written = rng.integers(0, full + 1, shape, dtype=dtype)
    path = tmp_path / f"img.{ext}"
    assert cv2.imwrite(str(path), written)
    image = load_image(path)
    assert isinstance(image, Image)
    assert image.path == path
    assert image.bit_depth == (8 if dtype == np.uint8 else 16)
    assert image.orientation_applied == 1
    assert image.shape == (23, 31)
    assert image.gray.dtype == np.float64 and image.color.dtype == np.uint8
    assert image.color.shape == (23, 31, 3)
    assert not image.gray.flags.writeable and not image.color.flags.writeable
    if channels == 1:
        np.testing.assert_allclose(image.gray, written / full, rtol=0, atol=1e-15)
        rgb = np.repeat(written[:, :, None], 3, axis=2)
    else:
        np.testing.assert_allclose(image.gray, expected_luma(written[..., :3], full), rtol=0, atol=1e-12)
        rgb = written[..., 2::-1]
    assert image.gray.min() >= 0.0 and image.gray.max() <= 1.0
    expected_color = rgb if dtype == np.uint8 else np.round(rgb.astype(np.float64) * 255.0 / 65535.0).astype(np.uint8)
    np.testing.assert_array_equal(image.color, expected_color)


def test_sixteen_bit_colour_is_rounded_to_eight_bits(tmp_path):
    values = np.array([[0, 128, 129, 257, 385, 386, 65535, 65407]], dtype=np.uint16)
    path = tmp_path / "g16.png"
    cv2.imwrite(str(path), values)
    image = load_image(path)
    np.testing.assert_array_equal(image.color[0, :, 0], [0, 0, 1, 1, 1, 2, 255, 255])
    np.testing.assert_allclose(image.gray[0], values[0] / 65535.0)


def test_jpeg_round_trip(tmp_path):
    bgr = blocky_bgr(block=16)
    path = tmp_path / "a.jpg"
    path.write_bytes(jpeg_bytes(bgr))
    image = load_image(path)
    assert image.bit_depth == 8 and image.orientation_applied == 1 and image.shape == bgr.shape[:2]
    assert np.abs(image.color.astype(int) - bgr[..., ::-1].astype(int)).mean() < 4.0
    assert np.abs(image.gray - expected_luma(bgr, 255.0)).mean() < 0.003


@pytest.mark.parametrize("byte_order", ["<", ">"])
def test_jpeg_exif_orientation_6_is_rotated_clockwise(tmp_path, byte_order):
    bgr = np.full((48, 80, 3), 40, dtype=np.uint8)
    bgr[:16, :24] = (0, 0, 255)  # red block at the top left of the stored pixels
    path = tmp_path / "o6.jpg"
    path.write_bytes(jpeg_bytes(bgr, 6, byte_order))
    image = load_image(path)
    assert image.orientation_applied == 6
    assert image.shape == (80, 48)  # W x H swapped
    # rotated 90 degrees clockwise: the top-left block is now at the top right
    red = (image.color[..., 0] > 200) & (image.color[..., 2] < 60)
    rows, cols = np.nonzero(red)
    assert rows.min() == 0 and rows.max() <= 24
    assert cols.max() == 47 and cols.min() >= 47 - 16
    assert red.sum() > 0.8 * 16 * 24


@pytest.mark.parametrize("orientation", range(1, 9))
def test_every_jpeg_orientation_matches_its_definition(tmp_path, orientation):
    data = jpeg_bytes(blocky_bgr(seed=orientation), orientation)
    path = tmp_path / f"o{orientation}.jpg"
    path.write_bytes(data)
    stored = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    expected = np.ascontiguousarray(ORIENT[orientation](stored[..., ::-1]))
    image = load_image(path)
    assert image.orientation_applied == orientation
    np.testing.assert_array_equal(image.color, expected)


@pytest.mark.parametrize("ext", ["png", "tiff"])
def test_png_and_tiff_orientation_written_by_pillow(tmp_path, ext):
    pil = pytest.importorskip("PIL.Image")
    rgb = blocky_bgr(seed=3)[..., ::-1].copy()
    exif = pil.Exif()
    exif[0x0112] = 6
    path = tmp_path / f"o6.{ext}"
    pil.fromarray(rgb).save(path, exif=exif.tobytes())
    image = load_image(path)
    assert image.orientation_applied == 6
    np.testing.assert_array_equal(image.color, np.rot90(rgb, -1))


def test_grey_jpeg(tmp_path):
    grey = blocky_bgr()[..., 0]
    path = tmp_path / "g.jpg"
    ok, buf = cv2.imencode(".jpg", grey, [cv2.IMWRITE_JPEG_QUALITY, 95])
    path.write_bytes(buf.tobytes())
    image = load_image(path)
    assert image.shape == grey.shape
    np.testing.assert_array_equal(image.color[..., 0], image.color[..., 1])
    np.testing.assert_allclose(image.gray, image.color[..., 0] / 255.0)


def assert_image_error(path, *fragments):
    with pytest.raises(ImageError) as info:
        load_image(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message
    assert isinstance(info.value, ValueError)


def test_zero_size_file(tmp_path):
    path = tmp_path / "empty.jpg"
    path.write_bytes(b"")
    assert_image_error(path, "empty file")


def test_text_file_named_jpg(tmp_path):
    path = tmp_path / "notes.jpg"
    path.write_text("this is not an image\n" * 20)
    assert_image_error(path, "cannot be decoded")


@pytest.mark.parametrize("keep", [0.3, 0.7, -2])
def test_truncated_jpeg(tmp_path, keep):
    data = jpeg_bytes(blocky_bgr(96, 128))
    cut = data[:keep] if isinstance(keep, int) else data[: int(len(data) * keep)]
    path = tmp_path / "cut.jpg"
    path.write_bytes(cut)
    assert_image_error(path, "truncated")


def test_jpeg_cut_inside_its_headers(tmp_path):
    data = jpeg_bytes(blocky_bgr(), 6)
    path = tmp_path / "head.jpg"
    path.write_bytes(data[:40])
    assert_image_error(path, "JPEG")


def test_corrupt_jpeg_scan_is_an_image_error(tmp_path):
    data = jpeg_bytes(blocky_bgr(96, 128))
    sos = data.index(b"\xff\xda")
    rng = np.random.default_rng(0)
    garbage = bytes(rng.integers(0, 255, len(data) - sos - 2, dtype=np.uint8))  # no 0xFF: no markers
    path = tmp_path / "garbage.jpg"
    path.write_bytes(data[: sos - 200] + data[sos : sos + 2] + garbage + b"\xff\xd9")
    assert_image_error(path)


@pytest.mark.parametrize("keep", [0.5, -5])
def test_truncated_png(tmp_path, keep):
    ok, buf = cv2.imencode(".png", blocky_bgr())
    data = buf.tobytes()
    path = tmp_path / "cut.png"
    path.write_bytes(data[:keep] if isinstance(keep, int) else data[: int(len(data) * keep)])
    assert_image_error(path, "truncated PNG")


def test_truncated_tiff(tmp_path):
    ok, buf = cv2.imencode(".tiff", blocky_bgr())
    data = buf.tobytes()
    path = tmp_path / "cut.tiff"
    path.write_bytes(data[: len(data) // 2])
    assert_image_error(path, "TIFF")


def test_float_tiff_is_unsupported(tmp_path):
    path = tmp_path / "f.tiff"
    assert cv2.imwrite(str(path), np.random.default_rng(0).random((20, 20)).astype(np.float32))
    assert_image_error(path, "unsupported sample type float32")


def test_missing_file_and_directory(tmp_path):
    assert_image_error(tmp_path / "missing.png", "no such file")
    assert_image_error(tmp_path, "is a directory")
