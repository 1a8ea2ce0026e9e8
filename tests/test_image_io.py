"""Tests of image reading :mod:`matching.image_io`."""

from __future__ import annotations

import os
import re
import struct
import threading
from pathlib import Path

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


# ---------------------------------------------------------------------- damaged files that decode

def smooth_bgr(height: int = 96, width: int = 128, seed: int = 0) -> np.ndarray:
    """A blurred blocky texture, BGR uint8 (compresses like a photograph, not like noise)."""
    return cv2.GaussianBlur(blocky_bgr(height, width, seed), (5, 5), 2.0)


def scan_start(data: bytes) -> int:
    """Offset of the entropy-coded data after the first start-of-scan segment."""
    sos = data.index(b"\xff\xda")
    return sos + 2 + struct.unpack_from(">H", data, sos + 2)[0]


def jpeg_flipped(data: bytes, seed: int = 0, n: int = 6) -> bytes:
    """``n`` bytes of the scan data XOR-ed with random non-zero values (no new 0xFF bytes)."""
    rng = np.random.default_rng(seed)
    start = scan_start(data)
    out = bytearray(data)
    for pos in rng.choice(np.arange(start + 16, len(data) - 16), n, replace=False):
        value = out[pos] ^ int(rng.integers(1, 255))
        out[pos] = value if value != 0xFF and out[pos - 1] != 0xFF else out[pos]
    return bytes(out)


def damaged_jpegs() -> dict[str, tuple[bytes, str]]:
    """Kind of damage -> (JPEG bytes that still decode, regular expression of libjpeg's warning)."""
    data = jpeg_bytes(smooth_bgr())
    start = scan_start(data)
    restart = cv2.imencode(".jpg", smooth_bgr(), [cv2.IMWRITE_JPEG_QUALITY, 95, cv2.IMWRITE_JPEG_RST_INTERVAL, 2])[1].tobytes()
    rst = restart.index(b"\xff\xd0", scan_start(restart))
    progressive = cv2.imencode(".jpg", smooth_bgr(), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    return {
        "stray bytes before EOI": (data[:-2] + bytes(range(1, 41)) + data[-2:],
                                   r"Corrupt JPEG data: \d+ extraneous bytes before marker 0xd9"),
        "scan cut short": (data[: start + (len(data) - start) // 2] + b"\xff\xd9",
                           r"Corrupt JPEG data: premature end of data segment"),
        "restart marker changed": (restart[: rst + 1] + b"\xd5" + restart[rst + 2 :],
                                   r"Corrupt JPEG data: found marker 0xd5 instead of RST0"),
        "bytes flipped": (jpeg_flipped(data), r"Corrupt JPEG data: .+"),
        "progressive cut short": (progressive[: len(progressive) // 2] + b"\xff\xd9",
                                  r"Corrupt JPEG data: premature end of data segment"),
    }


def test_sound_files_are_not_damaged(tmp_path):
    bgr = smooth_bgr()
    for name, data in [("a.jpg", jpeg_bytes(bgr)), ("a.png", cv2.imencode(".png", bgr)[1].tobytes()),
                       ("a.tiff", cv2.imencode(".tiff", bgr)[1].tobytes()),
                       ("p.jpg", cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes())]:
        path = tmp_path / name
        path.write_bytes(data)
        assert load_image(path).damaged is None, name


@pytest.mark.parametrize("kind", sorted(damaged_jpegs()))
def test_damaged_jpeg_decodes_and_names_the_damage(tmp_path, capfd, kind):
    data, warning = damaged_jpegs()[kind]
    path = tmp_path / "damaged.jpg"
    path.write_bytes(data)
    image = load_image(path)
    assert image.damaged is not None and re.fullmatch(warning, image.damaged), image.damaged
    assert image.shape == (96, 128)
    assert "Corrupt JPEG" not in capfd.readouterr().err  # taken from standard error, not printed


def test_jpeg_cut_short_keeps_its_first_rows(tmp_path):
    bgr = smooth_bgr()
    data = jpeg_bytes(bgr)
    sound = tmp_path / "sound.jpg"
    sound.write_bytes(data)
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(damaged_jpegs()["scan cut short"][0])
    a, b = load_image(sound), load_image(cut)
    assert a.damaged is None and b.damaged == "Corrupt JPEG data: premature end of data segment"
    np.testing.assert_array_equal(b.color[:16], a.color[:16])  # the MCU rows before the cut
    assert np.abs(b.gray[-16:] - a.gray[-16:]).mean() > 0.01  # the rest made up by libjpeg


def test_other_stderr_output_in_the_window_is_kept(tmp_path, capfd, monkeypatch):
    from matching import image_io

    real = image_io._imdecode

    def noisy(buf):
        os.write(2, b"before the decoder\n")
        pixels = real(buf)
        os.write(2, b"after the decoder, no newline")
        return pixels

    monkeypatch.setattr(image_io, "_imdecode", noisy)
    path = tmp_path / "d.jpg"
    path.write_bytes(damaged_jpegs()["scan cut short"][0])
    image = load_image(path)
    assert image.damaged == "Corrupt JPEG data: premature end of data segment"
    err = capfd.readouterr().err
    assert "before the decoder\n" in err and "after the decoder, no newline" in err
    assert "Corrupt JPEG" not in err


def test_stderr_output_is_kept_when_the_decoder_raises(tmp_path, capfd, monkeypatch):
    from matching import image_io

    def failing(buf):
        os.write(2, b"decoder says why\n")
        raise cv2.error("simulated failure")

    monkeypatch.setattr(image_io, "_imdecode", failing)
    path = tmp_path / "f.jpg"
    path.write_bytes(jpeg_bytes(smooth_bgr()))
    assert_image_error(path, "OpenCV cannot decode it", "simulated failure")
    assert "decoder says why\n" in capfd.readouterr().err


def test_libjpeg_note_that_is_no_damage_goes_to_stderr(tmp_path, capfd):
    data = bytearray(jpeg_bytes(smooth_bgr()))
    data[data.index(b"JFIF\x00") + 5] = 3  # JFIF revision 3.01
    path = tmp_path / "jfif3.jpg"
    path.write_bytes(bytes(data))
    assert load_image(path).damaged is None
    assert "Warning: unknown JFIF revision number 3.01" in capfd.readouterr().err


def test_threads_decoding_at_once_get_their_own_warnings(tmp_path):
    files = {"sound": (jpeg_bytes(smooth_bgr(seed=1)), None)}
    for kind in ("stray bytes before EOI", "scan cut short", "restart marker changed"):
        files[kind] = damaged_jpegs()[kind]
    paths = {}
    for k, (kind, (data, _)) in enumerate(files.items()):
        paths[kind] = tmp_path / f"{k}.jpg"
        paths[kind].write_bytes(data)
    barrier = threading.Barrier(len(files))
    results: dict[str, list] = {kind: [] for kind in files}

    def work(kind):
        barrier.wait()
        for _ in range(15):
            results[kind].append(load_image(paths[kind]).damaged)

    threads = [threading.Thread(target=work, args=(kind,)) for kind in files]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for kind, (_, warning) in files.items():
        assert len(results[kind]) == 15
        for damaged in results[kind]:
            assert (damaged is None) if warning is None else re.fullmatch(warning, damaged or ""), (kind, damaged)


def test_writes_of_another_thread_during_decoding_are_not_lost(tmp_path, capfd):
    path = tmp_path / "d.jpg"
    path.write_bytes(damaged_jpegs()["scan cut short"][0])
    done = threading.Event()
    written, damaged = [], []

    def writer():  # writes all through the first ten decodes, and at least 2000 lines
        while len(written) < 2000 or len(damaged) < 10:
            line = f"writer line {len(written)}\n"
            os.write(2, line.encode())
            written.append(line)
        done.set()

    t = threading.Thread(target=writer)
    t.start()
    try:
        while not done.is_set():
            damaged.append(load_image(path).damaged)
    finally:
        t.join()
    assert set(damaged) == {"Corrupt JPEG data: premature end of data segment"}
    err = capfd.readouterr().err
    assert "Corrupt JPEG" not in err
    assert sorted(line for line in err.splitlines(keepends=True) if line.startswith("writer line")) == sorted(written)


def test_damaged_tiff_names_the_libtiff_error(tmp_path):
    bgr = smooth_bgr()
    data = bytearray(cv2.imencode(".tiff", bgr)[1].tobytes())  # LZW, strips of 21 rows
    (ifd,) = struct.unpack_from("<I", data, 4)
    (count,) = struct.unpack_from("<H", data, ifd)
    entries = {}
    for k in range(count):
        tag, kind, n, value = struct.unpack_from("<HHII", data, ifd + 2 + 12 * k)
        entries[tag] = (n, value)
    (rows,) = [v for t, (n, v) in entries.items() if t == 278]
    n_strips, table = entries[273]
    offsets = struct.unpack_from(f"<{n_strips}I", data, table)
    lengths = struct.unpack_from(f"<{n_strips}I", data, entries[279][1])
    pos = offsets[2] + lengths[2] // 3
    data[pos : pos + 16] = b"\xff" * 16  # codes LZW has not defined yet
    path = tmp_path / "d.tiff"
    path.write_bytes(bytes(data))
    image = load_image(path)
    assert image.damaged is not None and image.damaged.startswith("libtiff: "), image.damaged
    np.testing.assert_array_equal(image.color[: 2 * rows], bgr[: 2 * rows, :, ::-1])  # strips 0 and 1


def test_jpeg_header_claiming_more_pixels_than_its_data_holds(tmp_path):
    data = bytearray(jpeg_bytes(smooth_bgr()))
    sof = data.index(b"\xff\xc0")
    struct.pack_into(">HH", data, sof + 5, 8000, 8000)
    path = tmp_path / "big.jpg"
    path.write_bytes(bytes(data))
    assert_image_error(path, "8000 x 8000 pixels by its JPEG header", "scan data can hold")


def test_header_beyond_max_pixels(tmp_path, monkeypatch):
    from matching import image_io

    path = tmp_path / "a.png"
    path.write_bytes(cv2.imencode(".png", smooth_bgr())[1].tobytes())
    monkeypatch.setattr(image_io, "MAX_PIXELS", 128 * 96 - 1)
    assert_image_error(path, "128 x 96 pixels by its PNG header", f"more than the {128 * 96 - 1}")
    monkeypatch.setattr(image_io, "MAX_PIXELS", 128 * 96)
    assert load_image(path).shape == (96, 128)


def test_image_without_damaged_field_keeps_working():
    """Callers that build an Image with keywords (the feature store) need not pass ``damaged``."""
    gray = np.zeros((2, 3))
    image = Image(gray=gray, color=np.zeros((2, 3, 3), np.uint8), path=Path("x.png"), bit_depth=8, orientation_applied=1)
    assert image.damaged is None and image.shape == (2, 3)


@pytest.mark.parametrize("where", ["_imdecode", "_convert"])
def test_memory_error_is_an_image_error(tmp_path, monkeypatch, where):
    from matching import image_io

    def no_memory(*args):
        raise MemoryError()

    monkeypatch.setattr(image_io, where, no_memory)
    path = tmp_path / "a.png"
    path.write_bytes(cv2.imencode(".png", smooth_bgr())[1].tobytes())
    assert_image_error(path, "not enough memory")


def test_child_process_that_inherits_the_window_keeps_its_output(tmp_path, capfd, monkeypatch):
    """A child started by another thread while descriptor 2 is redirected inherits the pipe: what
    it writes later is passed on to the real standard error, and the damage is still seen."""
    import subprocess
    import sys

    from matching import image_io

    real, children = image_io._imdecode, []

    def with_child(buf):
        children.append(subprocess.Popen([sys.executable, "-c", "import sys, time; time.sleep(0.5); "
                                          "sys.stderr.write('child text\\n')"]))
        return real(buf)

    monkeypatch.setattr(image_io, "_imdecode", with_child)
    path = tmp_path / "d.jpg"
    path.write_bytes(damaged_jpegs()["scan cut short"][0])
    assert load_image(path).damaged == "Corrupt JPEG data: premature end of data segment"
    assert children[0].wait(timeout=60) == 0
    for t in threading.enumerate():
        if t.name == "image_io-stderr":
            t.join(timeout=60)
    assert "child text\n" in capfd.readouterr().err


def test_closed_stderr_decodes_without_capture(tmp_path):
    import subprocess
    import sys

    path = tmp_path / "d.jpg"
    path.write_bytes(damaged_jpegs()["scan cut short"][0])
    code = f"import os; os.close(2)\nfrom matching.image_io import load_image\nprint(load_image({str(path)!r}).shape)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == "(96, 128)", result
