"""The memory a run of ``sfm reconstruct`` needs, estimated before it starts, and what to do about it.

:func:`image_header` reads an image's size (and bits per sample) from its file header without
decoding it; :func:`estimate_run_memory` turns the sizes and the number of worker processes into
the peak memory of the run (:class:`MemoryEstimate`) from the measured per-pixel costs below;
:func:`available_memory` says how much the machine (or the cgroup the process runs in) has;
:func:`plan_memory` compares the two and lowers the number of worker processes until the estimate
fits, or raises :class:`InsufficientMemoryError` (an :class:`sfm.inputs.InputError`) naming the
largest image when not even one worker fits.

What is counted: the memory a process cannot do without, its anonymous pages (arrays decoded or
computed in it, which the kernel cannot drop), and the pages of the scratch files
(:mod:`sfm.feature_store`) that its current task reads (the kernel can drop them under pressure and
read them again, but a task that sweeps a 50-Mpixel pyramid needs them resident to run at memory
rather than disk speed). Pages of images mapped for earlier tasks stay in the page cache while there
is room, so a measured PSS (``tools/peak_memory.py``) can exceed the estimate on a machine with
memory to spare; the measured ``peak_anon_mb`` stays below it.

The stages, for ``P`` pixels of the largest image (8-bit samples):

* **load** (:func:`matching.image_io.load_image`, then :func:`sfm.feature_store.store_image`):
  :data:`LOAD_BYTES_PER_PIXEL` x ``P`` per task (16-bit samples: :data:`LOAD_BYTES_PER_PIXEL_16`).
* **features** (:func:`matching.pairs.prepare_image` on the mapped grey file):
  :data:`FEATURES_BYTES_PER_PIXEL` x ``P`` plus the band temporaries
  (:data:`FEATURE_TEMP_BYTES_PER_PIXEL` per pixel of a band) per task, and its mapped level 0 (8 B/px).
* **pairs** (:func:`matching.pairs.match_pair` of two mapped images): :data:`PAIR_BYTES_PER_PIXEL`
  x ``P`` per task, and each task's two mapped pyramids (:data:`PYRAMID_BYTES_PER_PIXEL` each; as
  many different images as there are).

A run's peak is the largest stage with ``min(workers, images)`` tasks at once, plus
:data:`PROCESS_BYTES` for the parent, :data:`WORKER_BYTES` for each worker process (with one worker
the parent works itself) and :data:`PER_IMAGE_BYTES` per image for what the parent holds.

Measured (``tools/peak_memory.py``; 2 cores, 24 GB, other jobs on the machine). An 8192 x 6144 JPEG
(50.3 Mpixel): load and store 708 MB anonymous in a bare process (13.3 B/px above its 40 MB; 898 MB
before the luma sum worked in bands);
``prepare_image`` on the stored image 620 MB anonymous, 1021 MB PSS with the mapped level 0 (1990 /
2395 MB before its pyramid and Förstner operator worked in bands). ``sfm reconstruct`` of three
9216 x 6144 JPEGs (56.6 Mpixel, with their camera): ``--workers 1`` 1081 MB anonymous, 2592 MB PSS
(the pages of all three images cached; estimate 1.9 GB); ``--workers 2`` 2106 and 2151 MB anonymous
(two loads at once, 1050 MB per worker), 2915 and 2981 MB PSS (the pairs: 490 to 630 MB anonymous per
worker and the three pyramids mapped; estimate 3.2 GB). The bundled six 1024 x 683 images: 177 /
319 MB (anonymous / PSS) with one worker (estimate 308 MB), 278 / 431 MB with two (estimate 542 MB).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

from matching.foerstner import IMAGE_BAND_PIXELS
from matching.pyramid import DEFAULT_TOP_SIZE, pyramid_shapes
from sfm.inputs import InputError

MB = 1 << 20
GB = 1 << 30

#: Anonymous bytes per pixel of loading an 8-bit image into the store: decoded samples 3, float64 grey 8,
#: the colours 3 (the luma sum works in bands of rows: its temporaries are a band's; measured 13.3 on
#: 50.3 Mpixel, 708 MB with the interpreter's 40 MB, against 17.1 before the bands; 15 with the
#: compressed file's bytes and a margin).
LOAD_BYTES_PER_PIXEL = 15.0
#: The same for 16-bit samples: decoded 6, grey 8 + 8, then the rounding of the colours to 8 bits in
#: uint32 (two temporaries of 12).
LOAD_BYTES_PER_PIXEL_16 = 40.0
#: Anonymous bytes per pixel of :func:`matching.pairs.prepare_image` on a stored image: pyramid levels 1..
#: (8 * (1/4 + 1/16 + ...) = 2.67) and the padded float32 gradients (8), with a margin (measured 11.3 on
#: 50.3 Mpixel, with the interpreter's 40 MB).
FEATURES_BYTES_PER_PIXEL = 11.0
#: Bytes per pixel of the temporaries of the banded Förstner operator, per pixel of a band of
#: :data:`matching.foerstner.IMAGE_BAND_PIXELS` (or of the whole image when it is smaller): float32 grey values
#: and gradients, the tensor's three products, ``w``, its dilation and mask.
FEATURE_TEMP_BYTES_PER_PIXEL = 32.0
#: Anonymous bytes per pixel of the larger image of a pair: LSM's float32 copy and coefficients of level 0
#: (4 + 4) and its finiteness mask (1), with a margin.
PAIR_BYTES_PER_PIXEL = 10.0
#: Bytes per pixel of a stored pyramid read by a task (float64 level 0 and the levels above it).
PYRAMID_BYTES_PER_PIXEL = 8.0 * 4.0 / 3.0
#: The parent process: the interpreter, numpy, OpenCV, SciPy, pycolmap and the pipeline's modules, their
#: libraries' pages included (90 MB PSS after the imports; a whole one-worker run of the bundled six
#: 1024 x 683 images peaks at 245 to 319 MB PSS, 177 MB anonymous, with about 100 MB of image arrays and
#: scratch pages).
PROCESS_BYTES = 250 * MB
#: A forked worker's own pages besides its task's arrays (copied on write, its caches of correlation
#: patches, the allocator's retained heap: 85 to 95 MB anonymous between the tasks of that run).
WORKER_BYTES = 100 * MB
#: The parent's growth per image: the points of every level, the matches, the orientation (about 3 MB per
#: image on fountain-P11 and KITTI, docs/BENCHMARKS.md, sixth session).
PER_IMAGE_BYTES = 4 * MB
#: Pixels of a band of the Förstner operator with its margins (rows of 2 x 8 more for an 8192-pixel width).
_BAND_PIXELS = IMAGE_BAND_PIXELS * 17 // 16
#: Bytes of a ``.npy`` header.
_NPY_HEADER = 128


class InsufficientMemoryError(InputError):
    """Not even one worker fits into the available memory; the message names the largest image."""


@dataclass(frozen=True)
class ImageHeader:
    """What an image file's header says: ``width`` x ``height`` as decoded (after an EXIF orientation
    that swaps them) and the bits per sample (8 or 16)."""

    width: int
    height: int
    bit_depth: int = 8

    @property
    def pixels(self) -> int:
        return self.width * self.height


def _png_bit_depth(head: bytes) -> int | None:
    # IHDR is the first chunk: length, "IHDR", width, height, bit depth
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR" and len(head) >= 25:
        return head[24]
    return None


def image_header(path: str | os.PathLike) -> ImageHeader | None:
    """The size of an image file from its header (Pillow reads headers lazily: nothing is decoded),
    ``None`` if it cannot be read that way (the load stage then reports the file).

    EXIF orientations 5 to 8 (JPEG, PNG ``eXIf``, the TIFF tag) swap width and height, as
    :func:`matching.image_io.load_image` applies them. The bit depth is 16 for 16-bit PNG and TIFF
    samples, else 8.
    """
    try:
        from PIL import Image as PILImage
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return None
    old = PILImage.MAX_IMAGE_PIXELS
    PILImage.MAX_IMAGE_PIXELS = None  # a header only: no decompression bomb to fear
    try:
        with PILImage.open(path) as im:
            width, height = im.size
            try:
                orientation = im.getexif().get(0x0112, 1)
            except Exception:  # a broken EXIF block: no orientation
                orientation = 1
            depth = 8
            if im.format == "PNG":
                with open(path, "rb") as fh:
                    depth = 16 if (_png_bit_depth(fh.read(32)) or 8) > 8 else 8
            elif im.format == "TIFF":
                bits = im.tag_v2.get(258, (8,))
                bits = bits if isinstance(bits, tuple) else (bits,)
                depth = 16 if max(int(b) for b in bits) > 8 else 8
            elif im.mode in ("I;16", "I;16B", "I;16L", "I"):
                depth = 16
    except Exception:
        return None
    finally:
        PILImage.MAX_IMAGE_PIXELS = old
    if orientation in (5, 6, 7, 8):
        width, height = height, width
    return ImageHeader(int(width), int(height), depth)


def scratch_bytes(width: int, height: int, top_size: float = DEFAULT_TOP_SIZE) -> int:
    """Disk bytes of one image in the scratch store: float64 grey values, 8-bit colours, float64 pyramid
    levels 1.. (:func:`matching.pyramid.pyramid_shapes`), one ``.npy`` file each."""
    try:
        shapes = pyramid_shapes((height, width), top_size=top_size)
    except ValueError:  # smaller than the top level: the features stage reports it
        shapes = ((height, width),)
    levels = sum(h * w for h, w in shapes[1:])
    return 8 * width * height + 3 * width * height + 8 * levels + _NPY_HEADER * (len(shapes) + 1)


def _stage_bytes(headers: Sequence[ImageHeader], tasks: int) -> dict[str, float]:
    """The bytes of each stage with ``tasks`` tasks at once (on the largest images), without the processes."""
    by_size = sorted((h.pixels for h in headers), reverse=True)
    largest = by_size[0]
    load = sorted(((LOAD_BYTES_PER_PIXEL_16 if h.bit_depth > 8 else LOAD_BYTES_PER_PIXEL) * h.pixels for h in headers),
                  reverse=True)
    # the features: the arrays of prepare_image and the mapped level 0 of each task's own image
    features = sum((FEATURES_BYTES_PER_PIXEL + 8.0) * p + FEATURE_TEMP_BYTES_PER_PIXEL * min(p, _BAND_PIXELS)
                   for p in by_size[:tasks])
    # the pairs: LSM's arrays of each task's larger image, and the mapped pyramids of each task's two
    # images (as many different images as there are; tasks at once often share one, which counts once)
    pairs = PAIR_BYTES_PER_PIXEL * largest * tasks + PYRAMID_BYTES_PER_PIXEL * sum(by_size[: 2 * tasks])
    return {"load": sum(load[:tasks]), "features": features, "pairs": pairs}


@dataclass(frozen=True)
class MemoryEstimate:
    """The memory a run needs (bytes; see the module docstring for what is counted).

    Attributes
    ----------
    peak_bytes : the whole run at its peak: the parent and ``workers`` worker processes
    per_worker_bytes : one worker at its peak (its largest stage on the largest images)
    parent_bytes : the parent process (with one worker, the parent does the work and this is the peak)
    scratch_bytes : disk of the scratch store for the length of the run
    workers : worker processes of the estimate
    images : images counted
    largest : ``(width, height)`` of the largest image (``None`` without images)
    stages : bytes of each stage's tasks at once (``min(workers, images)`` of them, on the largest
        images; without the processes themselves): ``load``, ``features``, ``pairs``
    """

    peak_bytes: int
    per_worker_bytes: int
    parent_bytes: int
    scratch_bytes: int
    workers: int
    images: int
    largest: tuple[int, int] | None
    stages: dict = field(default_factory=dict)

    def report(self) -> dict:
        """The estimate for report.json, in MB."""
        return {"peak_mb": round(self.peak_bytes / MB), "per_worker_mb": round(self.per_worker_bytes / MB),
                "parent_mb": round(self.parent_bytes / MB), "scratch_mb": round(self.scratch_bytes / MB),
                "workers": self.workers, "images": self.images,
                "largest": list(self.largest) if self.largest else None,
                "stages_mb": {k: round(v / MB) for k, v in self.stages.items()}}


def _as_header(size) -> ImageHeader:
    if isinstance(size, ImageHeader):
        return size
    width, height, *depth = size
    return ImageHeader(int(width), int(height), int(depth[0]) if depth else 8)


def estimate_run_memory(sizes: Iterable, workers: int, *, in_memory: bool = False) -> MemoryEstimate:
    """The peak memory of a run over images of ``sizes`` with ``workers`` worker processes.

    Parameters
    ----------
    sizes : one :class:`ImageHeader` or ``(width, height)`` (or ``(width, height, bit_depth)``) per image
    workers : worker processes (1: the parent works alone), >= 1
    in_memory : the images and their features are held in the parent's memory (an executor passed in to
        :func:`sfm.reconstruct.reconstruct`: no scratch store); the estimate is then the parent's

    Returns
    -------
    :class:`MemoryEstimate`
    """
    if isinstance(workers, bool) or int(workers) != workers or workers < 1:
        raise ValueError(f"workers: must be an integer >= 1, got {workers!r}")
    workers = int(workers)
    headers = [_as_header(s) for s in sizes]
    if not headers:
        return MemoryEstimate(PROCESS_BYTES, 0, PROCESS_BYTES, 0, workers, 0, None, {})
    largest = max(headers, key=lambda h: h.pixels)
    tasks = min(workers, len(headers))  # at most one task per image at once
    stages = _stage_bytes(headers, 1 if in_memory else tasks)
    results = PER_IMAGE_BYTES * len(headers)
    scratch = sum(scratch_bytes(h.width, h.height) for h in headers)
    one = _stage_bytes(headers, 1)
    if in_memory:  # every image, its colours and its pyramid in the parent; the tasks run elsewhere
        held = sum((3.0 + PYRAMID_BYTES_PER_PIXEL) * h.pixels for h in headers)
        parent = PROCESS_BYTES + results + held + max(one.values())
        return MemoryEstimate(int(parent), int(max(one.values())), int(parent), 0, workers, len(headers),
                              (largest.width, largest.height), {k: int(v) for k, v in one.items()})
    if workers == 1:  # the parent does the work itself
        per_worker = max(one.values())
        parent = PROCESS_BYTES + results + per_worker
        peak = parent
    else:
        parent = PROCESS_BYTES + results
        per_worker = WORKER_BYTES + max(one.values())
        peak = parent + workers * WORKER_BYTES + max(stages.values())
    return MemoryEstimate(int(peak), int(per_worker), int(parent), int(scratch), workers, len(headers),
                          (largest.width, largest.height), {k: int(v) for k, v in stages.items()})


def _read_int(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    if not text or text == "max":
        return None
    try:
        value = int(text)
    except ValueError:
        return None
    return value if 0 < value < (1 << 60) else None  # cgroup v1 says "no limit" with about 2^63


def _meminfo_available(meminfo: Path) -> int | None:
    try:
        for line in meminfo.read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _cgroup_stat(path: Path, key: str) -> int:
    try:
        for line in path.read_text().splitlines():
            name, _, value = line.partition(" ")
            if name == key:
                return int(value)
    except (OSError, ValueError):
        pass
    return 0


def _cgroup_available(root: Path, proc_cgroup: Path) -> int | None:
    """The memory left under the cgroup limits of this process (the smallest over its cgroup and the
    cgroups above it): ``limit - usage`` plus the inactive file pages the kernel would reclaim first."""
    try:
        lines = proc_cgroup.read_text().splitlines()
    except OSError:
        lines = []
    found: list[int] = []
    for line in lines:
        _, controllers, rel = (line.split(":", 2) + ["", ""])[:3]
        if controllers == "":  # cgroup v2: memory.max, memory.current, memory.stat
            base, limit_name, usage_name, inactive_key = root, "memory.max", "memory.current", "inactive_file"
        elif "memory" in controllers.split(","):  # cgroup v1
            base, limit_name, usage_name, inactive_key = root / "memory", "memory.limit_in_bytes", \
                "memory.usage_in_bytes", "total_inactive_file"
        else:
            continue
        parts = [p for p in rel.strip().split("/") if p]
        for k in range(len(parts), -1, -1):
            folder = base.joinpath(*parts[:k])
            limit = _read_int(folder / limit_name)
            if limit is None:
                continue
            usage = _read_int(folder / usage_name) or 0
            inactive = _cgroup_stat(folder / "memory.stat", inactive_key)
            found.append(max(0, min(limit, limit - usage + inactive)))
    return min(found) if found else None


def available_memory(meminfo: str | os.PathLike = "/proc/meminfo",
                     cgroup_root: str | os.PathLike = "/sys/fs/cgroup",
                     proc_cgroup: str | os.PathLike = "/proc/self/cgroup") -> int | None:
    """Bytes of memory available to this process: Linux's ``MemAvailable`` (free memory and the page
    cache it can reclaim), or less where a cgroup limit (v2 ``memory.max``, v1 ``memory.limit_in_bytes``)
    leaves less; ``None`` where neither can be read (not Linux)."""
    values = [v for v in (_meminfo_available(Path(meminfo)), _cgroup_available(Path(cgroup_root), Path(proc_cgroup)))
              if v is not None]
    return min(values) if values else None


@dataclass(frozen=True)
class MemoryPlan:
    """What :func:`plan_memory` decided: the workers to use, the estimate for them, what was available."""

    workers: int
    requested_workers: int
    estimate: MemoryEstimate
    available: int | None
    largest_file: str | None
    unknown_sizes: tuple[str, ...]
    message: str

    @property
    def lowered(self) -> bool:
        return self.workers < self.requested_workers

    def report(self) -> dict:
        """For report.json's ``memory``."""
        return {**self.estimate.report(), "available_mb": None if self.available is None else round(self.available / MB),
                "requested_workers": self.requested_workers, "workers_lowered": self.lowered,
                "largest_file": self.largest_file, "unknown_sizes": list(self.unknown_sizes), "message": self.message}


def _gb(n: float) -> str:
    return f"{n / GB:.1f} GB"


def plan_memory(paths: Sequence[str | os.PathLike], workers: int, *, available: int | None = -1,
                headers: Sequence[ImageHeader | None] | None = None, in_memory: bool = False) -> MemoryPlan:
    """The number of worker processes the memory allows for the images ``paths`` (at most ``workers``).

    The estimate (:func:`estimate_run_memory`) with ``workers`` is compared with the available memory
    (:func:`available_memory` unless ``available`` is given; ``None``: unknown, nothing is lowered).
    Where it does not fit, the largest number of workers that fits is used (at least 1; the decision
    is in the message, which the caller logs); ``in_memory`` (an executor's workers, not ours) is only
    estimated, never lowered.

    ``headers``: the images' :func:`image_header` results, if already read (else they are read here).

    Raises
    ------
    InsufficientMemoryError
        If even one worker does not fit: the message names the largest image, its size, the memory
        needed and the memory available.
    """
    paths = [Path(p) for p in paths]
    heads = [image_header(p) for p in paths] if headers is None else list(headers)
    known = [(p, h) for p, h in zip(paths, heads) if h is not None]
    unknown = tuple(p.name for p, h in zip(paths, heads) if h is None)
    if available == -1:
        available = available_memory()
    sizes = [h for _, h in known]
    largest_file = max(known, key=lambda ph: ph[1].pixels)[0] if known else None
    estimate = estimate_run_memory(sizes, workers, in_memory=in_memory)
    used = estimate.workers
    what = (f"{estimate.images} images of up to {estimate.largest[0]} x {estimate.largest[1]}" if estimate.largest
            else "no images of known size")
    avail_text = "unknown available" if available is None else f"{_gb(available)} available"
    if available is not None and estimate.peak_bytes > available and not in_memory:
        fits = [k for k in range(used - 1, 0, -1) if estimate_run_memory(sizes, k).peak_bytes <= available]
        if not fits:
            one = estimate_run_memory(sizes, 1)
            size = f"{estimate.largest[0]} x {estimate.largest[1]}" if estimate.largest else "?"
            raise InsufficientMemoryError(
                f"{largest_file}: this image of {size} pixels ({estimate.largest[0] * estimate.largest[1] / 1e6:.1f} "
                f"Mpixel) needs about {_gb(one.peak_bytes)} of memory even with one worker, and only "
                f"{_gb(available)} is available; free memory or use smaller images")
        lowered = estimate_run_memory(sizes, fits[0])
        message = (f"memory: about {_gb(estimate.peak_bytes)} for {what} on {used} workers, more than the "
                   f"{avail_text}: using {fits[0]} worker{'s' if fits[0] > 1 else ''} (about {_gb(lowered.peak_bytes)})")
        estimate, used = lowered, fits[0]
    else:
        message = (f"memory: about {_gb(estimate.peak_bytes)} for {what} on {used} worker{'s' if used > 1 else ''}; "
                   f"{avail_text}")
    if estimate.scratch_bytes:
        message += f"; scratch files about {_gb(estimate.scratch_bytes)}"
    if unknown:
        message += f" ({len(unknown)} file(s) of unknown size not counted: {', '.join(unknown[:3])}{', ...' if len(unknown) > 3 else ''})"
    return MemoryPlan(used, int(workers), estimate, available, None if largest_file is None else str(largest_file),
                      unknown, message)
