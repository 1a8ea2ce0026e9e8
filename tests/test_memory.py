"""The memory estimate of a run (sfm.memory) and the memory-saving bands of the pyramid and Förstner operator."""

import cv2
import numpy as np
import pytest
from PIL import Image as PILImage

import matching.foerstner as foerstner
import matching.pyramid as pyramid
import sfm.memory as memory
import sfm.reconstruct as reconstruct_module
from matching.foerstner import FoerstnerOptions, detect, detect_pyramid
from matching.pyramid import build_pyramid
from matching.synthetic_images import make_texture, render
from sfm.inputs import InputError
from sfm.memory import (MB, ImageHeader, InsufficientMemoryError, available_memory, estimate_run_memory, image_header,
                        plan_memory, scratch_bytes)

MP50 = (8192, 6144)


# ---------------------------------------------------------------------------- the estimate


def test_estimate_grows_with_the_images_and_the_workers():
    sizes = [(640, 480), (1024, 683), (3072, 2048), (6000, 4000), MP50, (12000, 8000)]
    for workers in (1, 2, 4):
        peaks = [estimate_run_memory([s] * 5, workers).peak_bytes for s in sizes]
        assert peaks == sorted(peaks) and len(set(peaks)) == len(peaks)
    for size in sizes:
        peaks = [estimate_run_memory([size] * 8, w).peak_bytes for w in (1, 2, 3, 4, 8)]
        assert peaks == sorted(peaks) and len(set(peaks)) == len(peaks)
        counts = [estimate_run_memory([size] * n, 2).peak_bytes for n in (2, 10, 100)]
        assert counts == sorted(counts)  # the parent's results grow with the images
    # more workers than images: no more tasks at once than images
    assert estimate_run_memory([MP50] * 2, 2).stages == estimate_run_memory([MP50] * 2, 8).stages


def test_estimate_of_a_50_mpixel_run_is_within_the_documented_costs():
    """Two-sided: the heaviest stage, the pairs, costs the LSM arrays of one image and two mapped pyramids
    per task; the parent and each worker their process bytes."""
    p = MP50[0] * MP50[1]
    pair = memory.PAIR_BYTES_PER_PIXEL * p + 2 * memory.PYRAMID_BYTES_PER_PIXEL * p
    one = estimate_run_memory([MP50] * 10, 1)
    assert one.stages["pairs"] == pytest.approx(pair, rel=1e-6)
    assert one.stages["pairs"] == max(one.stages.values())
    assert one.peak_bytes == pytest.approx(memory.PROCESS_BYTES + 10 * memory.PER_IMAGE_BYTES + pair, rel=1e-6)
    assert 25 * p < one.peak_bytes < 40 * p  # about 1.9 GB: "a few GB at most" per worker
    two = estimate_run_memory([MP50] * 10, 2)
    fixed = memory.PROCESS_BYTES + 10 * memory.PER_IMAGE_BYTES + 2 * memory.WORKER_BYTES
    assert two.peak_bytes == pytest.approx(fixed + 2 * pair, rel=1e-6)
    assert two.per_worker_bytes == pytest.approx(memory.WORKER_BYTES + pair, rel=1e-6)
    # the load stage of 16-bit images costs more than that of 8-bit ones
    assert estimate_run_memory([ImageHeader(*MP50, 16)] * 2, 1).stages["load"] == \
        pytest.approx(memory.LOAD_BYTES_PER_PIXEL_16 * p, rel=1e-6)
    assert estimate_run_memory([MP50] * 2, 1).stages["load"] == pytest.approx(memory.LOAD_BYTES_PER_PIXEL * p, rel=1e-6)
    # the features: the pyramid and padded gradients, the mapped level 0, a band of temporaries
    features = estimate_run_memory([MP50] * 2, 1).stages["features"]
    assert (memory.FEATURES_BYTES_PER_PIXEL + 8) * p < features < (memory.FEATURES_BYTES_PER_PIXEL + 8) * p + 80 * MB


def test_estimate_of_small_images_is_mostly_the_processes():
    e = estimate_run_memory([(1024, 683)] * 4, 2)
    assert memory.PROCESS_BYTES + 2 * memory.WORKER_BYTES < e.peak_bytes < memory.PROCESS_BYTES + 2 * memory.WORKER_BYTES + 100 * MB
    assert e.largest == (1024, 683) and e.images == 4 and e.workers == 2
    rep = e.report()
    assert rep["peak_mb"] == round(e.peak_bytes / MB) and set(rep["stages_mb"]) == {"load", "features", "pairs"}
    with pytest.raises(ValueError, match="workers"):
        estimate_run_memory([(100, 100)], 0)


def test_in_memory_estimate_holds_every_image_in_the_parent():
    small = estimate_run_memory([(3072, 2048)] * 2, 2, in_memory=True)
    large = estimate_run_memory([(3072, 2048)] * 20, 2, in_memory=True)
    assert large.peak_bytes - small.peak_bytes > 18 * (3 + memory.PYRAMID_BYTES_PER_PIXEL) * 3072 * 2048
    assert large.scratch_bytes == 0


def test_scratch_bytes_are_the_stored_files():
    w, h = 3072, 2048
    levels = sum(a * b for a, b in pyramid.pyramid_shapes((h, w))[1:])
    assert scratch_bytes(w, h) == 11 * w * h + 8 * levels + 128 * 7
    assert abs(scratch_bytes(w, h) / (w * h) - (11 + 8 / 3)) < 0.01
    assert estimate_run_memory([(w, h)] * 3, 1).scratch_bytes == 3 * scratch_bytes(w, h)


# ---------------------------------------------------------------------------- headers


def test_image_header_reads_the_size_without_decoding(tmp_path):
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (30, 50, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), rgb)
    cv2.imwrite(str(tmp_path / "b.jpg"), rgb)
    cv2.imwrite(str(tmp_path / "c.tif"), rgb)
    cv2.imwrite(str(tmp_path / "d16.png"), (rgb.astype(np.uint16) * 257))
    cv2.imwrite(str(tmp_path / "e16.tif"), (rgb[:, :, 0].astype(np.uint16) * 257))
    for name in ("a.png", "b.jpg", "c.tif"):
        assert image_header(tmp_path / name) == ImageHeader(50, 30, 8), name
    assert image_header(tmp_path / "d16.png") == ImageHeader(50, 30, 16)
    assert image_header(tmp_path / "e16.tif") == ImageHeader(50, 30, 16)
    (tmp_path / "bad.jpg").write_bytes(b"not an image at all")
    assert image_header(tmp_path / "bad.jpg") is None
    assert image_header(tmp_path / "missing.png") is None


def test_image_header_swaps_for_a_rotating_exif_orientation(tmp_path):
    im = PILImage.fromarray(np.zeros((30, 50, 3), dtype=np.uint8))
    for orientation, size in ((1, (50, 30)), (3, (50, 30)), (6, (30, 50)), (8, (30, 50))):
        exif = PILImage.Exif()
        exif[0x0112] = orientation
        im.save(tmp_path / f"o{orientation}.jpg", exif=exif.tobytes())
        head = image_header(tmp_path / f"o{orientation}.jpg")
        assert (head.width, head.height) == size, orientation


def test_image_header_of_a_huge_image_is_no_decompression_bomb(tmp_path):
    """A header of 20000 x 12000 pixels (240 Mpixel, above Pillow's bomb limit) is read, not refused."""
    # a PNG with a valid IHDR and no data: Pillow opens it lazily
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", 20000, 12000, 8, 2, 0, 0, 0)
    (tmp_path / "huge.png").write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))
    assert image_header(tmp_path / "huge.png") == ImageHeader(20000, 12000, 8)
    assert PILImage.MAX_IMAGE_PIXELS is not None  # restored


# ---------------------------------------------------------------------------- available memory


def test_available_memory_reads_meminfo_and_the_lower_cgroup_limit(tmp_path):
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       24000000 kB\nMemFree:  100 kB\nMemAvailable:   20000000 kB\n")
    root = tmp_path / "cg"
    (root / "job").mkdir(parents=True)
    proc = tmp_path / "cgroup"
    proc.write_text("0::/job\n")
    # no limit: MemAvailable
    (root / "job" / "memory.max").write_text("max\n")
    assert available_memory(meminfo, root, proc) == 20000000 * 1024
    # a cgroup v2 limit below it: limit - usage + inactive file pages
    (root / "job" / "memory.max").write_text(str(4 << 30))
    (root / "job" / "memory.current").write_text(str(1 << 30))
    (root / "job" / "memory.stat").write_text(f"anon 123\ninactive_file {256 << 20}\n")
    assert available_memory(meminfo, root, proc) == (3 << 30) + (256 << 20)
    # cgroup v1
    v1 = tmp_path / "v1"
    (v1 / "memory" / "a" / "b").mkdir(parents=True)
    proc.write_text("4:memory:/a/b\n1:cpu:/\n")
    (v1 / "memory" / "a" / "b" / "memory.limit_in_bytes").write_text("9223372036854771712\n")  # unlimited
    (v1 / "memory" / "a" / "memory.limit_in_bytes").write_text(str(2 << 30))
    (v1 / "memory" / "a" / "memory.usage_in_bytes").write_text(str(1 << 30))
    assert available_memory(meminfo, v1, proc) == 1 << 30
    # nothing readable: unknown
    assert available_memory(tmp_path / "none", tmp_path / "none", tmp_path / "none") is None
    assert available_memory() is None or available_memory() > 0  # this machine


# ---------------------------------------------------------------------------- the policy


def _files(tmp_path, sizes):
    paths = []
    for k, (w, h) in enumerate(sizes):
        path = tmp_path / f"{k:03d}.png"
        cv2.imwrite(str(path), np.zeros((h, w), dtype=np.uint8))
        paths.append(path)
    return paths


def test_plan_keeps_the_workers_that_fit(tmp_path):
    paths = _files(tmp_path, [(400, 300)] * 3)
    plan = plan_memory(paths, 2, available=64 << 30)
    assert plan.workers == 2 and not plan.lowered
    assert "3 images of up to 400 x 300 on 2 workers" in plan.message and "64.0 GB available" in plan.message
    rep = plan.report()
    assert rep["available_mb"] == 64 << 10 and rep["requested_workers"] == 2 and rep["workers_lowered"] is False
    unknown = plan_memory(paths, 2, available=None)
    assert unknown.workers == 2 and "unknown available" in unknown.message


def test_plan_lowers_the_workers_where_the_estimate_does_not_fit(tmp_path):
    paths = _files(tmp_path, [(400, 300)] * 6)
    headers = [ImageHeader(8192, 6144)] * 6  # as if they were 50-Mpixel images
    need = {w: estimate_run_memory(headers, w).peak_bytes for w in (1, 2, 3, 4)}
    plan = plan_memory(paths, 4, available=(need[2] + need[3]) // 2, headers=headers)
    assert plan.workers == 2 and plan.lowered and plan.requested_workers == 4
    assert plan.estimate.peak_bytes == need[2]
    assert "on 4 workers" in plan.message and "using 2 workers" in plan.message
    assert plan_memory(paths, 4, available=need[1], headers=headers).workers == 1
    # an executor's workers are not ours: estimated only
    assert plan_memory(paths, 4, available=need[1], headers=headers, in_memory=True).workers == 4


def test_plan_stops_where_not_even_one_worker_fits(tmp_path):
    paths = _files(tmp_path, [(400, 300), (500, 300), (400, 300)])
    headers = [ImageHeader(4000, 3000), ImageHeader(12000, 9000), ImageHeader(4000, 3000)]
    need = estimate_run_memory(headers, 1).peak_bytes
    with pytest.raises(InsufficientMemoryError) as info:
        plan_memory(paths, 2, available=need - 1, headers=headers)
    assert isinstance(info.value, InputError)
    text = str(info.value)
    assert str(paths[1]) in text and "12000 x 9000" in text and "108.0 Mpixel" in text
    assert f"{need / (1 << 30):.1f} GB" in text and "available" in text


def test_plan_counts_files_of_unknown_size_apart(tmp_path):
    paths = _files(tmp_path, [(400, 300)] * 2)
    (tmp_path / "x.jpg").write_bytes(b"garbage")
    plan = plan_memory(paths + [tmp_path / "x.jpg"], 1, available=64 << 30)
    assert plan.estimate.images == 2 and plan.unknown_sizes == ("x.jpg",) and "x.jpg" in plan.message


def test_reconstruct_stops_before_any_work_when_memory_is_short(tmp_path, monkeypatch):
    images = tmp_path / "images"
    images.mkdir()
    _files(images, [(400, 300)] * 3)
    monkeypatch.setattr(memory, "available_memory", lambda: 1 << 20)
    out = tmp_path / "out"
    with pytest.raises(InsufficientMemoryError, match="400 x 300"):
        reconstruct_module.reconstruct(images, out)
    assert not out.exists() or not [p for p in out.iterdir() if not p.name.startswith(".")]


def test_reconstruct_creates_its_pool_with_the_lowered_workers(tmp_path, monkeypatch):
    images = tmp_path / "images"
    images.mkdir()
    paths = _files(images, [(400, 300)] * 4)
    headers = [image_header(p) for p in paths]
    need = {w: estimate_run_memory(headers, w).peak_bytes for w in (2, 3)}
    monkeypatch.setattr(memory, "available_memory", lambda: (need[2] + need[3]) // 2)
    seen = []

    class Stop(Exception):
        pass

    def own_pool(workers, *args, **kwargs):
        seen.append(workers)
        raise Stop

    monkeypatch.setattr(reconstruct_module, "_own_pool", own_pool)
    with pytest.raises(Stop):
        reconstruct_module.reconstruct(images, tmp_path / "out", options=reconstruct_module.ReconstructOptions(workers=3))
    assert seen == [2]


# ---------------------------------------------------------------------------- the bands are bit-identical


@pytest.fixture(scope="module")
def textured():
    shape = (203, 257)  # odd sizes: an odd last row and column, a short last band
    image = render(make_texture((-32.0, -32.0, 290.0, 236.0), 21), shape) + np.random.default_rng(22).normal(0.0, 0.01, shape)
    image.flags.writeable = False
    return image


def test_pyramid_in_bands_is_the_whole_image_filter(textured, monkeypatch):
    whole = build_pyramid(textured, top_size=20)
    monkeypatch.setattr(pyramid, "_BAND_PIXELS", 3 * 257)  # a band of one output row and a half
    banded = build_pyramid(textured, top_size=20)
    assert len(whole) == len(banded) >= 3
    for a, b in zip(whole, banded):
        np.testing.assert_array_equal(a, b)
    # the whole-image filter as it was: a blur, then the 2 x 2 means
    sigma_gauss, size = pyramid._gaussian_size(whole.sigma)
    blurred = cv2.GaussianBlur(whole[0], (size, size), sigma_gauss, sigmaY=sigma_gauss, borderType=cv2.BORDER_REFLECT_101)
    h, w = whole[1].shape
    np.testing.assert_array_equal(whole[1], cv2.resize(blurred[: 2 * h, : 2 * w], (w, h), interpolation=cv2.INTER_AREA))


def test_pyramid_keeps_a_read_only_image_as_level_0(textured):
    assert build_pyramid(textured)[0] is textured  # read-only float64: no copy
    writable = np.array(textured)
    level0 = build_pyramid(writable)[0]
    assert level0 is not writable and not np.shares_memory(level0, writable)
    view = writable[:]
    view.flags.writeable = False  # read-only, but its owner is not
    assert not np.shares_memory(build_pyramid(view)[0], writable)
    with pytest.raises(ValueError, match="NaN or infinite"):
        bad = np.array(textured)
        bad[5, 5] = np.inf
        build_pyramid(bad)


@pytest.mark.parametrize("band", [257 * 9, 257 * 40])
def test_foerstner_in_bands_is_the_whole_image_operator(textured, monkeypatch, band):
    """Gradients, structure tensor, w, the maxima and so the points: the same bits in bands of rows."""
    options = FoerstnerOptions(border=3)
    whole = detect(textured, options)
    whole_pyramid = detect_pyramid(build_pyramid(textured, top_size=20))
    monkeypatch.setattr(foerstner, "IMAGE_BAND_PIXELS", band)
    banded = detect(textured, options)
    assert len(whole) > 50
    for name in ("xy", "cov", "orientation", "w", "q"):
        np.testing.assert_array_equal(getattr(whole, name), getattr(banded, name))
    for a, b in zip(whole_pyramid, detect_pyramid(build_pyramid(textured, top_size=20))):
        np.testing.assert_array_equal(a.xy, b.xy)
        np.testing.assert_array_equal(a.cov, b.cov)
    # the padded gradients themselves
    pad = foerstner._patch_reach(options)
    banded_grads = foerstner._level_gradients(textured, options.sigma_d, pad)
    gray32 = textured.astype(np.float32)
    gx, gy = np.empty_like(gray32), np.empty_like(gray32)
    foerstner._gradients_into(gray32, options.sigma_d, gx, gy)
    np.testing.assert_array_equal(banded_grads.pairs, foerstner._padded_gradients(gx, gy, pad).pairs)


@pytest.mark.parametrize("border", [0, 1, 3])
def test_candidates_in_bands_are_those_of_the_whole_map(monkeypatch, border):
    """Noise gradients: a maximum every few pixels, also in the rows at the bands' and the image's edges."""
    rng = np.random.default_rng(23)
    gx, gy = rng.normal(size=(2, 203, 257)).astype(np.float32)
    options = FoerstnerOptions(border=border, q_min=0.0, sigma_i=1.0, nms_radius=1)
    whole = foerstner._candidates(gx, gy, 1e-6, options)
    monkeypatch.setattr(foerstner, "IMAGE_BAND_PIXELS", 257 * 7)
    banded = foerstner._candidates(gx, gy, 1e-6, options)
    assert len(whole[0]) > 1000
    for a, b in zip(whole, banded):
        np.testing.assert_array_equal(a, b)
    rows = whole[0]
    assert rows.min() == border and rows.max() == 202 - border  # maxima next to the image's edges too
