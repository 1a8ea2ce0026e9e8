"""The reference reconstruction: COLMAP (pycolmap 4.2) on an image folder, for comparison only.

COLMAP is what we measure the engine against, never a stage of it. :func:`colmap_reconstruct`
runs its standard incremental pipeline on the same images and, when they are known, the same
intrinsics as :func:`sfm.reconstruct.reconstruct`:

1. ``extract_features``: SIFT (``ColmapOptions.max_num_features`` per image, COLMAP's other
   defaults). With a known camera every image gets that one camera (``CameraMode.SINGLE``, its
   parameters given); without, COLMAP's own choice (``CameraMode.AUTO``, SIMPLE_RADIAL, focal
   length from EXIF or 1.2 x the larger side).
2. Matching: ``match_exhaustive`` (every pair) for at most ``exhaustive_max_images`` images,
   else ``match_sequential`` (each image with its next ``sequential_overlap`` images in file-name
   order, no loop detection, which would need a vocabulary tree).
3. ``incremental_mapping`` seeded with ``seed``; with a known camera the focal length, principal
   point and distortion are held fixed (in the bundle adjustments and the absolute pose
   refinements), else refined as COLMAP does by default.

Files in ``out_dir``: ``database.db``, ``sparse/<k>/`` (COLMAP binary models as COLMAP numbers
them), ``colmap_run.json`` (:meth:`ColmapRun.record`: success, message, timings, the options
used, the model folders largest first) and, with ``log_to_file``, ``colmap.log`` (COLMAP's own
log, which otherwise goes to stderr). ``sfm compare --colmap out_dir`` reads all of it back.
COLMAP's threads make reruns differ slightly even with one seed.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator, Sequence

from sfm.geometry.camera import Camera
from sfm.inputs import list_images, natural_key
from sfm.outputs import write_report
from sfm.validation import at_least

log = logging.getLogger("sfm")

#: The file in a run's folder that records how it was made.
RUN_RECORD = "colmap_run.json"


@dataclass(frozen=True)
class ColmapOptions:
    """Options of :func:`colmap_reconstruct`.

    Attributes
    ----------
    max_num_features : SIFT features per image at most (COLMAP's default 8192)
    max_image_size : images are downscaled for SIFT to this many pixels on the longer side
        (COLMAP's default 3200)
    exhaustive_max_images : exhaustive matching up to this many images, sequential matching
        above (COLMAP's automatic reconstructor also matches small sets exhaustively)
    sequential_overlap : sequential matching pairs each image with the next this many images
    seed : random seed of the mapper
    num_threads : threads of extraction, matching and mapping (-1: all cores)
    log_to_file : send COLMAP's log to ``out_dir/colmap.log`` instead of stderr
    """

    max_num_features: int = 8192
    max_image_size: int = 3200
    exhaustive_max_images: int = 100
    sequential_overlap: int = 10
    seed: int = 0
    num_threads: int = -1
    log_to_file: bool = True

    def __post_init__(self) -> None:
        at_least("max_num_features", self.max_num_features, 1)
        at_least("max_image_size", self.max_image_size, 16)
        at_least("exhaustive_max_images", self.exhaustive_max_images, 2)
        at_least("sequential_overlap", self.sequential_overlap, 1)
        at_least("seed", self.seed, 0)
        if self.num_threads == 0 or self.num_threads < -1:
            raise ValueError(f"num_threads: must be -1 (all cores) or >= 1, got {self.num_threads!r}")


@dataclass(frozen=True, eq=False)
class ColmapRun:
    """What :func:`colmap_reconstruct` made.

    Attributes
    ----------
    success : at least one model was reconstructed
    message : what went wrong (empty on success)
    models : ``pycolmap.Reconstruction`` objects, most registered images first
    model_dirs : the folder of each model (``out_dir/sparse/<k>``), same order
    timings : seconds of ``feature_extraction``, ``matching``, ``mapping`` (the stages that
        ran) and ``total``
    options : the options used: the :class:`ColmapOptions` fields, the matcher chosen, the
        camera and what is refined, and pycolmap's own option values
    """

    success: bool
    message: str
    models: list
    model_dirs: list[Path]
    timings: dict[str, float]
    options: dict

    def record(self) -> dict:
        """The JSON-ready content of ``colmap_run.json``."""
        return {"success": self.success, "message": self.message, "model_dirs": [str(p) for p in self.model_dirs],
                "registered": [int(m.num_reg_images()) for m in self.models], "timings": self.timings,
                "options": self.options}


def _plain(value):
    """pycolmap option values (enums, paths, nested dicts) as JSON values."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    if isinstance(value, (Path, enum.Enum)):
        return str(value)
    return str(value)


def _flush_c_stdio() -> None:
    """Flush the C library's stdout and stderr buffers (where COLMAP's ``std::cout`` text waits)."""
    import ctypes

    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to flush: nothing buffered there
        pass


@contextlib.contextmanager
def output_to(path: Path | None) -> Iterator[None]:
    """Append what is written to file descriptors 1 and 2 (COLMAP's glog and ``std::cout``) to ``path``.

    Python's own ``sys.stdout``/``sys.stderr`` are flushed first and after; nothing is
    redirected when ``path`` is None.
    """
    if path is None:
        yield
        return
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = (os.dup(1), os.dup(2))
    try:
        with open(path, "ab") as fh:
            os.dup2(fh.fileno(), 1)
            os.dup2(fh.fileno(), 2)
            try:
                yield
            finally:
                for stream in (sys.stdout, sys.stderr):
                    stream.flush()
                _flush_c_stdio()
                os.dup2(saved[0], 1)
                os.dup2(saved[1], 2)
    finally:
        os.close(saved[0])
        os.close(saved[1])


def database_summary(database: Path) -> dict:
    """Counts of a COLMAP database: images, SIFT keypoints, matched pairs, geometrically verified matches."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        return {"images": int(db.num_images()), "keypoints": int(db.num_keypoints()),
                "matched_pairs": int(db.num_matched_image_pairs()), "matches": int(db.num_matches()),
                "inlier_matches": int(db.num_inlier_matches())}
    finally:
        db.close()


def _clear(out: Path) -> None:
    """Remove what an earlier run left in ``out`` (only the files this module writes)."""
    for name in ("database.db", "database.db-wal", "database.db-shm", RUN_RECORD, "colmap.log"):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / "sparse", ignore_errors=True)


def colmap_reconstruct(images_dir: str | Path, out_dir: str | Path, camera: Camera | None = None,
                       options: ColmapOptions | None = None, image_names: Sequence[str] | None = None) -> ColmapRun:
    """COLMAP's incremental reconstruction of ``images_dir`` into ``out_dir`` (see the module docstring).

    Parameters
    ----------
    images_dir : folder of the images
    out_dir : output folder, created if needed; files of an earlier run in it are replaced
    camera : known intrinsics of every image, held fixed; None lets COLMAP choose and refine them
    options : :class:`ColmapOptions` (defaults if None)
    image_names : file names in ``images_dir`` to use (default: the images of
        :func:`sfm.inputs.list_images`, as ``sfm reconstruct`` takes them)

    Returns
    -------
    ColmapRun; a failure of COLMAP (no model, or an exception from pycolmap) is returned with
    ``success=False`` and the reason in ``message``, and ``colmap_run.json`` is written either way.
    """
    import pycolmap

    options = ColmapOptions() if options is None else options
    images_dir, out = Path(images_dir), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _clear(out)
    names = (sorted(image_names, key=natural_key) if image_names is not None
             else [p.name for p in list_images(images_dir).images])
    exhaustive = len(names) <= options.exhaustive_max_images
    database = out / "database.db"

    reader = pycolmap.ImageReaderOptions()
    camera_mode = pycolmap.CameraMode.AUTO
    if camera is not None:
        cam = camera.to_pycolmap()
        reader.camera_model = cam.model.name
        reader.camera_params = ",".join(repr(float(p)) for p in cam.params)
        camera_mode = pycolmap.CameraMode.SINGLE
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.num_threads
    extraction.use_gpu = False
    extraction.max_image_size = options.max_image_size
    extraction.sift.max_num_features = options.max_num_features
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    matching.use_gpu = False
    if exhaustive:
        pairing = pycolmap.ExhaustivePairingOptions()
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = options.sequential_overlap
        pairing.loop_detection = False
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.random_seed = options.seed
    mapping.num_threads = options.num_threads
    fixed = camera is not None
    if fixed:
        mapping.ba_refine_focal_length = False
        mapping.ba_refine_principal_point = False
        mapping.ba_refine_extra_params = False
        mapping.mapper.abs_pose_refine_focal_length = False
        mapping.mapper.abs_pose_refine_extra_params = False
    used = {
        **asdict(options),
        "pycolmap": pycolmap.__version__,
        "images": len(names),
        "matcher": "exhaustive" if exhaustive else "sequential",
        "camera_mode": camera_mode.name,
        "camera": None if camera is None else {"model": camera.model, "width": camera.width, "height": camera.height,
                                               "params_colmap": [float(p) for p in camera.to_pycolmap().params]},
        "intrinsics": "known, held fixed" if fixed else "COLMAP's estimate (EXIF or 1.2 x the larger side), refined",
        "extraction": _plain(extraction.todict()),
        "matching": _plain(matching.todict()),
        "pairing": _plain(pairing.todict()),
        "mapping": {k: _plain(v) for k, v in mapping.todict().items() if k not in ("image_names",)},
    }
    timings: dict[str, float] = {}
    models: list = []
    dirs: list[Path] = []
    message = ""
    t_start = time.perf_counter()
    log_path = out / "colmap.log" if options.log_to_file else None
    stage = "feature_extraction"
    log.info("COLMAP: %d images, SIFT, %s matching, incremental mapping%s ...", len(names), used["matcher"],
             f" (its log: {log_path})" if log_path else "")
    try:
        with output_to(log_path):
            t0 = time.perf_counter()
            log.info("COLMAP: SIFT features of %d images ...", len(names))
            pycolmap.extract_features(database, images_dir, image_names=list(names), camera_mode=camera_mode,
                                      reader_options=reader, extraction_options=extraction,
                                      device=pycolmap.Device.cpu)
            timings[stage] = round(time.perf_counter() - t0, 3)
            stage = "matching"
            t0 = time.perf_counter()
            log.info("COLMAP: %s matching ...", used["matcher"])
            if exhaustive:
                pycolmap.match_exhaustive(database, matching_options=matching, pairing_options=pairing,
                                          device=pycolmap.Device.cpu)
            else:
                pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                                          device=pycolmap.Device.cpu)
            timings[stage] = round(time.perf_counter() - t0, 3)
            stage = "mapping"
            t0 = time.perf_counter()
            log.info("COLMAP: incremental mapping ...")
            (out / "sparse").mkdir(exist_ok=True)
            maps = pycolmap.incremental_mapping(database, images_dir, out / "sparse", mapping)
            timings[stage] = round(time.perf_counter() - t0, 3)
        order = sorted(maps, key=lambda k: -maps[k].num_reg_images())
        models = [maps[k] for k in order]
        dirs = [out / "sparse" / str(k) for k in order]
    except Exception as exc:  # pycolmap raises its own exception types; any of them means: no reference
        message = f"{stage} failed: {type(exc).__name__}: {exc}"
    timings["total"] = round(time.perf_counter() - t_start, 3)
    try:
        used["database"] = database_summary(database) if database.is_file() else None
    except Exception as exc:  # a broken database only loses the counts
        used["database"] = {"error": str(exc)}
    if not models and not message:
        db = used["database"] or {}
        message = ("incremental mapping returned no model (the database holds "
                   f"{db.get('images', '?')} images, {db.get('keypoints', '?')} SIFT features, "
                   f"{db.get('inlier_matches', '?')} verified matches)")
    run = ColmapRun(bool(models), message, models, dirs, timings, used)
    if message:
        log.warning("COLMAP: %s", message)
    else:
        log.info("COLMAP: %d model(s), %s registered images, %.1f s", len(models),
                 "/".join(str(m.num_reg_images()) for m in models), timings["total"])
    write_report(out / RUN_RECORD, run.record())
    return run
