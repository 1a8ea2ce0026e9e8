"""``sfm reconstruct``: from a folder of photographs to oriented cameras and points.

The stages, each timed and recorded in the report:

1. **Inputs** (:mod:`sfm.inputs`): the images sorted by file name, the output folder checked
   for writing, the intrinsics from ``--camera`` (one COLMAP camera shared by all images, held
   fixed) or per image from EXIF (shared by images of equal size and focal length, refined).
2. **Features**: per image its pyramid and the Förstner points of every level
   (:func:`matching.pairs.prepare_image`).
3. **Order** (:mod:`sfm.orientation.ordering`, ``order``): the file-name order (``"name"``),
   the path through the images that maximizes the overlap of neighbours, scored on a coarse
   pyramid level for every pair (``"overlap"``), or (``"auto"``, the default) the overlap path
   where the file names get the order clearly wrong, for at most ``ordering.max_images``
   images (above that the all-pairs scoring is not done and the name order is kept). An order
   that closes into a ring is cut at its weakest link. The images are reordered for all that
   follows; the outputs keep their file names.
4. **Pairs** ``(i, i + 1)`` and ``(i, i + 2)`` of that order (and, on a ring, the pairs as
   close across the cut, whose points close the ring in the densification and the final
   adjustment): matched down the pyramid and oriented on every level, tracked to full
   resolution with LSM (:func:`matching.pairs.match_pair`). Where a triplet's pair ``(i, i + 2)``
   failed or is weak (wide baselines: on the Middlebury rings most of them), camera ``i + 2`` will
   be chained through image ``i + 1``; the pair ``(i, i + 1)`` is then also matched the other way
   round, seeded by its own matches and pose (``ReconstructOptions.reverse_below``), so that the
   Förstner points of ``i + 1`` are matched in both pairs of the chain (the temple ring: 16
   images instead of 13).
5. **Orientation** (:func:`sfm.orientation.orient_sequence`): calibrated triplets, hierarchical
   linking over two common images, a robust bundle adjustment after each link; a link that fails
   leaves separate models.
6. **Densification** (:func:`sfm.orientation.densify.densify_block`): every model's points
   rebuilt from all correspondences of the pairs among its images (tracks over any number of
   pairs and triplets, one physical point per track, triangulated and checked with the poses
   held fixed), so that points seen in two images only are kept too.
7. **Final bundle adjustment** of every model, robust with outlier removal and a last round of
   least squares, intrinsics refined unless they were given, with sigma_0 and the covariances
   of poses and points.
8. **Outputs** (:mod:`sfm.outputs`): ``sparse/0``, ``sparse/1``, ... (COLMAP binary, largest
   model first), ``points.ply`` (the points of all models, coloured), ``report.json`` and
   ``reconstruct.log``; each file appears complete or not at all.

Work that is independent (loading, features, pairs, triplets, links) goes through one
``concurrent.futures`` executor (``--workers N`` processes; a Dask ``distributed`` client's
executor can be passed in); every random choice is seeded from ``seed`` and the images concerned,
so the result is the same for any number of workers. With our own workers (and serially) the
images and their features live in a scratch folder for the length of the run
(:mod:`sfm.feature_store`; ``scratch_dir``, by default a hidden folder in the output folder,
removed at the end): a worker decodes an image and writes it there, another computes its features
from the mapped file and writes them beside it, and a pair task names its two images by their
store entries, so that no process holds more than the images it works on (the operating system
keeps the files' pages in memory while there is room). An executor passed in instead gets the
image or the features with every task, and the images are held in memory.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import shutil
import tempfile
import time
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from matching.image_io import Image, ImageError, load_image
from matching.pairs import FeatureOptions, ImageFeatures, PairMatches, PairOptions, PairSeed, match_pair, prepare_image
from matching.pyramid import Pyramid
from sfm.bundle import BundleOptions, BundleProblem, bundle_adjust
from sfm.bundle.covariance import center_covariance
from sfm.feature_store import StoredFeatures, StoredImage, forget, opened, store_features, store_image
from sfm.geometry.camera import Camera
from sfm.inputs import InputError, check_camera_fits, initial_camera, list_images, prepare_output_folder, read_known_cameras
from sfm.io_utils import atomic_path
from sfm.orientation import Block, SequenceOptions, TripletOptions, from_pair_matches, orient_sequence
from sfm.orientation.block import blas_limit, block_problem, one_blas_thread
from sfm.orientation.densify import DensifyOptions, densify_block
from sfm.orientation.ordering import OrderOptions, check_mode, choose_order, ring_pairs
from sfm.orientation.triplets import mutual_nearest
from sfm.outputs import point_colors, write_colmap_model, write_ply, write_report
from sfm.validation import at_least

log = logging.getLogger("sfm")


@dataclass(frozen=True)
class ReconstructOptions:
    """Options of :func:`reconstruct`.

    Attributes
    ----------
    workers : processes for the independent work (1: serially)
    seed : base seed of every random choice
    neighbours : each image is matched with the next this many images (Mayer's triplets need 2)
    order : ``"name"``, ``"overlap"`` or ``"auto"``: the sequence order (:mod:`sfm.orientation.ordering`)
    ordering : options of the overlap scoring and of the choice of the order
    features, pairs, sequence, densify : options of the stages (:mod:`matching.pairs`,
        :mod:`sfm.orientation`, :mod:`sfm.orientation.densify`); the triplets keep their two-view
        points (``TripletOptions.two_view_points="all"``), which the links between weakly
        textured triplets need (the Middlebury dino ring: two models of six images instead of
        four of three to five)
    reverse_below : a triplet ``(i, i+1, i+2)`` whose pair ``(i, i+2)`` has fewer matches than this
        (failed, as under the wide baselines of a ring, or weak) is likely to need camera ``i+2``
        chained through image ``i+1`` (:mod:`sfm.orientation.triplets`), whose common points are
        the Förstner points of ``i+1`` matched in both of its pairs. ``i+1`` is the second image
        of the pair ``(i, i+1)``, so that pair is also matched the other way round, seeded by its
        own matches and pose (:class:`matching.pairs.PairSeed`, no all-against-all start), and the
        matches of both directions go to the orientation together
        (:func:`sfm.orientation.inputs.from_pair_matches`); 0: never
    reverse_margin : ... where the chain would find fewer than this many times the common points it
        needs by snapping the keypoints of ``i+1`` alone (:func:`reverse_pairs`; 0: never)
    final_loss, final_loss_scale : robust loss of the final bundle adjustment (scale in units of
        the observations' standard deviations)
    final_outlier_threshold : observations beyond this many robust standard deviations are removed
    covariances : compute the covariances of poses and points in the final adjustment
    second_pass : without known intrinsics (no ``camera_file``): where the first pass leaves images
        out or the sequence in several models, and the focal length the largest model refined
        differs from the initial guess (EXIF, or 1.2 times the larger image side) by more than
        ``second_pass_min_change`` (relative), match and orient the pairs again starting from the
        refined intrinsics (a wrong focal length makes the essential matrix fit worse, so that GRIC
        may take a pair for a planar scene); the pass that orients more images in its largest
        model (then in all) is kept, both are summarized in the report (``second_pass``)
    second_pass_min_change : see ``second_pass`` (0.02: 2 %)
    progress : show progress bars (on stderr)
    """

    workers: int = 1
    seed: int = 0
    neighbours: int = 2
    order: str = "auto"
    ordering: OrderOptions = field(default_factory=OrderOptions)
    features: FeatureOptions = field(default_factory=FeatureOptions)
    pairs: PairOptions = field(default_factory=PairOptions)
    sequence: SequenceOptions = field(
        default_factory=lambda: SequenceOptions(triplet=TripletOptions(two_view_points="all")))
    densify: DensifyOptions = field(default_factory=DensifyOptions)
    reverse_below: int = 50
    reverse_margin: float = 2.0
    final_loss: str = "cauchy"
    final_loss_scale: float = 2.0
    final_outlier_threshold: float = 4.0
    covariances: bool = True
    second_pass: bool = True
    second_pass_min_change: float = 0.02
    progress: bool = True

    def __post_init__(self) -> None:
        at_least("workers", self.workers, 1)
        at_least("second_pass_min_change", self.second_pass_min_change, 0.0)
        at_least("neighbours", self.neighbours, 1)
        at_least("reverse_below", self.reverse_below, 0)
        at_least("reverse_margin", self.reverse_margin, 0.0)
        at_least("final_outlier_threshold", self.final_outlier_threshold, 0.0)
        check_mode(self.order)
        for name, kind in (("sequence", SequenceOptions), ("densify", DensifyOptions), ("ordering", OrderOptions)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name}: expected {kind.__name__}, got {type(getattr(self, name)).__name__}")
        BundleOptions(loss=self.final_loss, loss_scale=self.final_loss_scale)


@dataclass(frozen=True, eq=False)
class ReconstructResult:
    """What :func:`reconstruct` wrote and found: models (largest first), the report, the files."""

    models: list[Block]
    image_names: list[str]
    report: dict
    files: dict


class _Stage:
    """Times a stage into the report and logs its start and end."""

    def __init__(self, report: dict, name: str) -> None:
        self.report, self.name = report, name

    def __enter__(self) -> dict:
        self.t0 = time.perf_counter()
        log.info("%s ...", self.name)
        self.entry = self.report["stages"].setdefault(self.name, {})
        return self.entry

    def __exit__(self, *exc) -> None:
        self.entry["seconds"] = round(time.perf_counter() - self.t0, 3)
        log.info("%s done in %.1f s", self.name, self.entry["seconds"])


def _map(executor: Executor | None, fn: Callable, items: Sequence, desc: str, progress: bool) -> list:
    """``[fn(x) for x in items]`` through the executor, in order, with a progress bar."""
    bar = tqdm(total=len(items), desc=desc, disable=not progress, leave=False)
    try:
        if executor is None:
            out = []
            for item in items:
                out.append(fn(item))
                bar.update()
            return out
        futures = [executor.submit(fn, item) for item in items]
        out = []
        for fut in futures:
            out.append(fut.result())
            bar.update()
        return out
    finally:
        bar.close()


#: The loaded images, inherited by the forked worker processes of :func:`prepare_images`' own pool
#: (see :func:`_own_pool`): a features task names its image by index instead of carrying it through
#: a pipe (a 6-Mpixel image is 69 MB; sending it takes 0.4 to 0.6 s of the parent's time).
_INHERITED_IMAGES: list[Image] = []


def _features_task(task: tuple) -> tuple:
    """The features of one image (by index into the inherited images, or the image itself), returned
    without pyramid level 0: that is the image's own grey values, which the caller holds already
    (see :func:`_attach`), so only a third of the pyramid goes back through the pipe."""
    image, options = task
    if isinstance(image, int):
        image = _INHERITED_IMAGES[image]
    f = prepare_image(image, options)
    return f.pyramid.levels[1:], f.pyramid.sigma, f.points, f.seconds


def _attach(image: Image, detached: tuple) -> ImageFeatures:
    """The :class:`ImageFeatures` of ``image`` from what :func:`_features_task` returned: level 0 is
    ``image.gray`` itself (the values :func:`matching.pyramid.build_pyramid` copies), held once."""
    levels, sigma, points, seconds = detached
    gray = np.ascontiguousarray(image.gray, dtype=np.float64)
    if gray is not image.gray:
        gray.flags.writeable = False
    return ImageFeatures(Pyramid((gray, *levels), sigma), tuple(points), seconds)


def _load_task(task: tuple) -> StoredImage | ImageError:
    """Decode one image into the scratch store (or say why it cannot be read)."""
    path, folder, key = task
    try:
        image = load_image(path)
    except ImageError as exc:
        return exc
    return store_image(folder, key, image)


def _stored_features_task(task: tuple) -> StoredFeatures:
    """The features of one stored image, written beside it."""
    stored, options = task
    return store_features(stored, prepare_image(stored.open(), options))


def _match_task(task: tuple) -> PairMatches:
    f1, f2, cam1, cam2, pair_options, seed, *start = task
    if isinstance(f1, StoredFeatures):  # the two images mapped from the scratch store
        f1, f2 = opened(f1), opened(f2)
    return match_pair(f1, f2, cam1, cam2, pair_options, np.random.default_rng(list(seed)),
                      seed=start[0] if start else None)


def _pair_entry(m: PairMatches, **extra) -> dict:
    """A pair's line in the report: its matches, ``extra``, its seconds and why it failed (if it did)."""
    return {"matches": len(m), **extra, "seconds": m.report.get("seconds"),
            **({"reason": m.report["reason"]} if "reason" in m.report else {})}


def chain_points(ab: PairMatches, bc: PairMatches, tolerance_px: float) -> int:
    """The common points a triplet chained through image b finds by snapping: the matches of ``ab``
    (LSM positions in b) and of ``bc`` (Förstner points of b) whose positions in b are mutual
    nearest neighbours within ``tolerance_px`` (as :func:`sfm.orientation.triplets.snap_keypoints`)."""
    return len(mutual_nearest(np.asarray(ab.x2).reshape(-1, 2), np.asarray(bc.x1).reshape(-1, 2), tolerance_px)[0])


def reverse_pairs(matches: dict[tuple[int, int], PairMatches], n: int, below: int,
                  triplet: TripletOptions | None = None, margin: float = 2.0) -> list[tuple[int, int]]:
    """The pairs ``(i, i+1)`` to match the other way round (see ``ReconstructOptions.reverse_below``):
    those of the triplets ``(i, i+1, i+2)`` whose pair ``(i, i+2)`` has fewer than ``below`` matches
    while ``(i, i+1)`` is oriented (with at least 5 matches, the seed) and ``(i+1, i+2)`` has matches,
    and whose chain through ``i+1`` would find fewer than ``margin`` times the common points it needs
    by snapping alone (:func:`chain_points`; ``triplet.chain_min_points`` where ``(i, i+2)`` failed,
    else ``triplet.min_common_points``)."""
    triplet = TripletOptions() if triplet is None else triplet
    out = []
    for i in range(n - 2):
        ab, bc, ac = matches.get((i, i + 1)), matches.get((i + 1, i + 2)), matches.get((i, i + 2))
        if ab is None or bc is None or len(bc) == 0 or len(ab) < 5 or ab.two_view is None \
                or ab.two_view.cam2_from_cam1 is None:
            continue
        if ac is not None and len(ac) >= below:
            continue
        need = triplet.min_common_points if ac is not None and len(ac) else \
            min(triplet.chain_min_points, triplet.min_common_points)
        if chain_points(ab, bc, triplet.chain_tolerance_px) < margin * need:
            out.append((i, i + 1))
    return out


def prepare_images(images: Sequence[Image], options: FeatureOptions | None = None, workers: int = 1,
                   executor: Executor | None = None, progress: bool = False) -> list[ImageFeatures]:
    """:func:`matching.pairs.prepare_image` of every image, in order: through ``executor`` if given
    (each task carries its image), else in ``workers`` processes forked for the purpose, which
    inherit the images (serially for one worker). The features come back without pyramid level 0
    (:func:`_features_task`); level 0 of each is the image's own ``gray`` array."""
    opt = FeatureOptions() if options is None else options
    if executor is None and workers > 1:
        pool, inherited = _own_pool(workers, images=images)
        refs: Sequence = range(len(images)) if inherited else images
        try:
            detached = _map(pool, _features_task, [(ref, opt) for ref in refs], "features", progress)
        finally:
            pool.shutdown()
            _INHERITED_IMAGES.clear()
    else:
        detached = _map(executor, _features_task, [(image, opt) for image in images], "features", progress)
    return [_attach(image, d) for image, d in zip(images, detached)]


def _own_pool(workers: int, images: Sequence[Image] = ()) -> tuple[ProcessPoolExecutor, bool]:
    """Our own pool of ``workers`` processes, BLAS at one thread in each (:func:`one_blas_thread`),
    and whether it inherits ``images``: forked after they were stored for it (True), or, where
    processes cannot be forked, a plain pool to which the tasks carry the data (False)."""
    if "fork" not in multiprocessing.get_all_start_methods():
        return ProcessPoolExecutor(workers, initializer=one_blas_thread), False
    _INHERITED_IMAGES[:] = images
    context = multiprocessing.get_context("fork")
    return ProcessPoolExecutor(workers, mp_context=context, initializer=one_blas_thread), True


def load_stored(paths: Iterable[Path], folder: Path, executor: Executor | None = None,
                progress: bool = False) -> tuple[list[Image], list[Path], dict, list[StoredImage]]:
    """The readable images of ``paths`` (in order) decoded into the scratch store ``folder``
    (through ``executor`` if given): the images mapped from their files, their paths, ``{file name:
    why}`` of the others (logged) and the store entries."""
    paths = list(paths)
    loaded = _map(executor, _load_task, [(path, folder, f"{k:05d}") for k, path in enumerate(paths)], "load", progress)
    stored, used, unreadable = _readable(paths, loaded)
    return [entry.open() for entry in stored], used, unreadable, stored


def _try_load(path: Path) -> Image | ImageError:
    try:
        return load_image(path)
    except ImageError as exc:
        return exc


def load_images(paths: Iterable[Path], threads: int = 1) -> tuple[list[Image], list[Path], dict]:
    """The readable images of ``paths`` (in order), their paths and ``{file name: why}`` of the
    others (logged); decoded by ``threads`` threads (the decoder and the conversions release the
    GIL: two threads load the 11 fountain images in 1.2 to 1.7 s instead of 2.0 to 3.3 s)."""
    paths = list(paths)
    if threads > 1 and len(paths) > 1:
        with ThreadPoolExecutor(threads) as pool:
            loaded = list(pool.map(_try_load, paths))
    else:
        loaded = [_try_load(path) for path in paths]
    return _readable(paths, loaded)


def _readable(paths: Sequence[Path], loaded: Sequence) -> tuple[list, list[Path], dict]:
    """The entries of ``loaded`` (one per path) that are not an :class:`ImageError`, their paths, and
    ``{file name: why}`` of the others (logged)."""
    good, used, unreadable = [], [], {}
    for path, entry in zip(paths, loaded):
        if isinstance(entry, ImageError):
            unreadable[path.name] = str(entry)
            log.warning("%s", entry)
        else:
            good.append(entry)
            used.append(path)
    return good, used, unreadable


def _cameras(images: Sequence[Image], paths: Sequence[Path], camera_file: Path | None,
             known: dict[int, Camera] | None) -> tuple[list[Camera], dict]:
    """One camera per image (shared objects where they are one camera) and how they were chosen."""
    if camera_file is not None:
        cam = known[min(known)]
        for image, path in zip(images, paths):
            check_camera_fits(cam, path, image.gray.shape[1], image.gray.shape[0], camera_file)
        return [cam] * len(images), {"source": str(camera_file), "camera": cam.model, "refined": False}
    shared: dict[tuple, Camera] = {}
    cams, sources = [], {}
    for image, path in zip(images, paths):
        h, w = image.gray.shape
        cam, source = initial_camera(path, w, h)
        key = (w, h, round(float(cam.params[0]), 3))
        cams.append(shared.setdefault(key, Camera(cam.model, w, h, cam.params, len(shared) + 1)))
        sources[path.name] = source
    return cams, {"source": "EXIF or default", "per_image": sources, "cameras": len(shared), "refined": True}


def final_adjustment(block: Block, refine_intrinsics: bool, options: ReconstructOptions) -> tuple[BundleProblem, dict]:
    """The final robust bundle adjustment of a model: the adjusted problem and its report."""
    # weighted by the LSM covariances only when every observation has one
    problem = block_problem(block, weighted=block.obs_cov is not None and bool(np.isfinite(block.obs_cov).all()))
    ba = BundleOptions(loss=options.final_loss, loss_scale=options.final_loss_scale,
                       outlier_threshold=options.final_outlier_threshold, refine_focal=refine_intrinsics,
                       refine_distortion=refine_intrinsics, compute_covariance=options.covariances)
    covariance_error = None
    try:
        result = bundle_adjust(problem, ba)
    except ValueError as exc:  # the covariances of an ill-conditioned model: the adjustment without them
        if not (ba.compute_covariance and str(exc).startswith("covariance")):
            raise
        covariance_error = str(exc)
        log.warning("final adjustment of %d images: %s; adjusted again without covariances", problem.n_images, exc)
        result = bundle_adjust(problem, replace(ba, compute_covariance=False))
    kept = result.inlier & result.point_valid[problem.point_index]
    residual = np.linalg.norm(result.problem.reprojection_residuals(), axis=1)
    per_image = {}
    for v in range(problem.n_images):
        sel = kept & (problem.image_index == v)
        entry = {"observations": int(sel.sum())}
        if sel.any():
            entry["rms_px"] = float(np.sqrt(np.mean(residual[sel] ** 2)))
        per_image[int(block.images[v])] = entry
    report = {"success": bool(result.success), "message": result.message, "sigma0": result.sigma0,
              "rms_px": result.rms_px, "iterations": result.iterations, "rounds": result.rounds,
              "outliers_removed": int(result.num_outliers), "gauge": result.gauge.description,
              "initial_cost": result.initial_cost, "final_cost": result.final_cost, "per_image": per_image}
    if covariance_error is not None:
        report["covariance_error"] = covariance_error
    adjusted = result.problem
    keep_obs = np.flatnonzero(kept)
    pts = np.unique(adjusted.point_index[keep_obs])
    remap = -np.ones(adjusted.n_points, np.int64)
    remap[pts] = np.arange(len(pts))
    final = BundleProblem(cameras=adjusted.cameras, image_camera=adjusted.image_camera, poses=adjusted.poses,
                          points=adjusted.points[pts], image_index=adjusted.image_index[keep_obs],
                          point_index=remap[adjusted.point_index[keep_obs]], pixels=adjusted.pixels[keep_obs])
    if result.covariance is not None:
        cov = result.covariance
        pose_std = np.sqrt(np.clip(np.diagonal(cov.poses, axis1=1, axis2=2), 0, None))
        for k, entry in enumerate(per_image.values()):  # in block order, like the poses
            entry["pose_std"] = {"rotation_deg": np.degrees(pose_std[k, :3]).tolist(), "translation": pose_std[k, 3:].tolist()}
            # the camera centre's 3x3 covariance (scene units^2, in the stated gauge): sfm compare draws it
            entry["center_cov"] = center_covariance(adjusted.poses[k], cov.poses[k]).tolist()
        pstd = np.sqrt(np.clip(np.trace(cov.points[pts], axis1=1, axis2=2), 0, None))
        report["point_std_median"] = float(np.median(pstd)) if len(pstd) else None
    return final, report


def reconstruct(images_dir: str | Path, out_dir: str | Path, camera_file: str | Path | None = None,
                options: ReconstructOptions | None = None, executor: Executor | None = None,
                scratch_dir: str | Path | None = None) -> ReconstructResult:
    """Reconstruct the images of ``images_dir`` into ``out_dir`` (see the module docstring).

    ``scratch_dir``: where the scratch folder of the images and features goes (a fresh hidden
    folder inside it, removed at the end; default ``out_dir``); about 80 MB per 6-Mpixel image.
    Not used with an ``executor`` passed in, whose tasks carry the data.

    BLAS is held at one thread meanwhile, in this process and in our own worker processes (the
    products are small, and the workers fill the cores; an executor passed in keeps its workers'
    settings).

    Raises :class:`sfm.inputs.InputError` for bad input (before anything is written);
    images that cannot be read or oriented are listed in the report with the reason.
    """
    with blas_limit(1):
        return _reconstruct(images_dir, out_dir, camera_file, options, executor, scratch_dir)


def _reconstruct(images_dir: str | Path, out_dir: str | Path, camera_file: str | Path | None,
                 options: ReconstructOptions | None, executor: Executor | None,
                 scratch_dir: str | Path | None) -> ReconstructResult:
    options = ReconstructOptions() if options is None else options
    t_start = time.perf_counter()
    listing = list_images(images_dir)
    out = prepare_output_folder(out_dir)
    stored = executor is None  # the images and features go through a scratch store
    scratch_parent = _scratch_parent(scratch_dir) if stored and scratch_dir is not None else out
    camera_path = Path(camera_file) if camera_file is not None else None
    known = read_known_cameras(camera_path) if camera_path is not None else None  # fails early on a bad file
    report: dict = {"images_dir": str(listing.folder), "out_dir": str(out), "seed": options.seed,
                    "workers": options.workers, "stages": {},
                    "skipped_files": [p.name for p in listing.skipped]}
    own_pool = executor is None and options.workers > 1
    pool = executor
    scratch = None
    try:
        if own_pool:  # forked before anything is loaded: the tasks name their data in the store
            pool, _ = _own_pool(options.workers)
        if stored:
            scratch = Path(tempfile.mkdtemp(prefix=".sfm-scratch-", dir=scratch_parent))
            report["scratch_dir"] = str(scratch_parent)
        with _Stage(report, "load") as st:
            if stored:
                with _scratch_errors(scratch):
                    images, paths, unreadable, entries = load_stored(listing.images, scratch, pool, options.progress)
            else:
                images, paths, unreadable = load_images(listing.images)
            st.update(images=len(images), unreadable=unreadable)
        if len(images) < 2:
            raise InputError(f"{listing.folder}: {len(images)} readable image(s); at least 2 are needed"
                             + (f" ({'; '.join(unreadable.values())})" if unreadable else ""))
        names = [p.name for p in paths]
        cameras, cam_report = _cameras(images, paths, camera_path, known)
        report["intrinsics"] = cam_report
        with _Stage(report, "features") as st:
            refs: Sequence  # what a pair task names an image by
            if stored:
                with _scratch_errors(scratch):
                    refs = _map(pool, _stored_features_task, [(e, options.features) for e in entries], "features",
                                options.progress)
                features = [e.open() for e in refs]
            else:
                features = prepare_images(images, options.features, 1, executor, options.progress)
                refs = features
            st["points_per_level"] = {n: [len(p) for p in f.points] for n, f in zip(names, features)}
        with _Stage(report, "order") as st:
            ordering = choose_order(features, cameras, names, options.order,
                                    replace(options.ordering, seed=options.seed), pool)
            st.update(ordering.report)
        # from here on the images are in sequence order; names keep the files' names
        images, paths, names, cameras, features, refs = ([seq[v] for v in ordering.order]
                                                         for seq in (images, paths, names, cameras, features, refs))
        n = len(images)
        pairs = [(i, j) for i in range(n) for j in range(i + 1, min(i + options.neighbours, n - 1) + 1)]
        if ordering.ring:
            listed = set(pairs)
            pairs += [p for p in ring_pairs(n, options.neighbours) if p not in listed]

        def orient(cams: list[Camera]) -> dict:
            """Pairs, orientation, densification and final adjustment with the intrinsics ``cams``."""
            t_run = time.perf_counter()
            run: dict = {"stages": {}}
            with _Stage(run, "pairs") as st:
                tasks = [(refs[i], refs[j], cams[i], cams[j], options.pairs, (options.seed, i, j)) for i, j in pairs]
                results = _map(pool, _match_task, tasks, "pairs", options.progress)
                matches: dict[tuple[int, int], PairMatches] = dict(zip(pairs, results))
                st["pairs"] = {f"{names[i]}|{names[j]}": _pair_entry(m, decision=m.two_view.decision if m.two_view else None,
                                                                     gric=m.two_view.gric if m.two_view else None)
                               for (i, j), m in matches.items()}
                backward = (reverse_pairs(matches, n, options.reverse_below, options.sequence.triplet,
                                          options.reverse_margin) if options.reverse_below > 0 else [])
                tasks = [(refs[j], refs[i], cams[j], cams[i], options.pairs, (options.seed, j, i),
                          PairSeed.reversed(matches[(i, j)])) for i, j in backward]
                t0 = time.perf_counter()
                reverse = dict(zip(backward, _map(pool, _match_task, tasks, "reverse pairs", options.progress)))
                st["reverse"] = {f"{names[j]}|{names[i]}": _pair_entry(m, forward=len(matches[(i, j)]))
                                 for (i, j), m in reverse.items()}
                st["seconds_reverse"] = round(time.perf_counter() - t0, 3)
            with _Stage(run, "orientation") as st:
                sequence_matches = from_pair_matches(matches, cams, reverse=reverse)
                sequence = orient_sequence(sequence_matches, options.sequence, pool)
                st.update(sequence.report)
            with _Stage(run, "densify") as st:
                blocks = []
                st["models"] = []
                for block in sorted(sequence.blocks, key=lambda b: -b.n_images):
                    dense, rep = densify_block(block, sequence_matches, options.densify)
                    blocks.append(dense)
                    st["models"].append({"images": [names[int(v)] for v in block.images], **rep})
            with _Stage(run, "final_adjustment") as st:
                finals = []
                for block in blocks:
                    problem, rep = final_adjustment(block, cam_report["refined"], options)
                    colors = point_colors(problem, [images[int(v)].color for v in block.images])
                    finals.append((block, problem, colors, rep))
                st["models"] = [{"images": [names[int(v)] for v in b.images], **r} for b, _, _, r in finals]
            oriented = {int(v) for b, _, _, _ in finals for v in b.images}
            run["finals"] = finals
            run["not_oriented"] = {names[v]: _why_not(v, sequence.report, matches, names) for v in range(n)
                                   if v not in oriented}
            run["seconds"] = round(time.perf_counter() - t_run, 3)
            return run

        run = orient(cameras)
        refined = _refined_cameras(cameras, run["finals"]) if cam_report["refined"] else {}
        if options.second_pass and (run["not_oriented"] or len(run["finals"]) > 1) and any(
                abs(new.focal[0] / old.focal[0] - 1.0) > options.second_pass_min_change for old, new in refined.values()):
            # the first pass's intrinsics were a guess, and it left images out: again with its refined ones
            first = run
            log.info("second pass with the refined intrinsics of the largest model (first pass: models %s, %d not oriented)",
                     [len(b.images) for b, _, _, _ in first["finals"]], len(first["not_oriented"]))
            swap = {id(old): new for old, new in refined.values()}
            run = orient([swap.get(id(c), c) for c in cameras])
            kept = "second" if _coverage(run) >= _coverage(first) else "first"
            report["second_pass"] = {
                "why": "intrinsics not given; the first pass left images out or split the sequence",
                "cameras": {int(old.camera_id): {"initial_focal": float(old.focal[0]), "refined_focal": float(new.focal[0])}
                            for old, new in refined.values()},
                **{name: {"models": [[names[int(v)] for v in b.images] for b, _, _, _ in r["finals"]],
                          "not_oriented": list(r["not_oriented"]), "seconds": r["seconds"]}
                   for name, r in (("first", first), ("second", run))},
                "kept": kept, "stages_not_kept": (run if kept == "first" else first)["stages"]}
            if kept == "first":
                run = first
        report["stages"].update(run["stages"])
        finals = run["finals"]
        report["not_oriented"] = run["not_oriented"]
        report["unreadable"] = unreadable
        with _Stage(report, "outputs") as st:
            files = _write_outputs(out, finals, names, report)
            st["files"] = files
        report["seconds"] = round(time.perf_counter() - t_start, 3)
        write_report(out / "report.json", report)
        files["report"] = str(out / "report.json")
        return ReconstructResult([b for b, _, _, _ in finals], names, report, files)
    finally:
        if own_pool and pool is not None:
            pool.shutdown()
        if scratch is not None:
            forget(scratch)
            shutil.rmtree(scratch, ignore_errors=True)


def _refined_cameras(cameras: Sequence[Camera], finals: list) -> dict[int, tuple[Camera, Camera]]:
    """``id(camera) -> (camera, refined)`` for each distinct camera object of ``cameras`` (one per
    image) that an image of the largest model (``finals[0]``) has, refined there (same camera id)."""
    out: dict[int, tuple[Camera, Camera]] = {}
    if not finals:
        return out
    block, problem = finals[0][0], finals[0][1]
    for k, v in enumerate(block.images):
        old = cameras[int(v)]
        if id(old) not in out:
            cam = problem.cameras[int(problem.image_camera[k])]
            out[id(old)] = (old, Camera(cam.model, cam.width, cam.height, cam.params, old.camera_id))
    return out


def _coverage(run: dict) -> tuple[int, int]:
    """How well a pass did: images in its largest model, then images oriented in all."""
    sizes = [len(b.images) for b, _, _, _ in run["finals"]]
    return (max(sizes, default=0), len({int(v) for b, _, _, _ in run["finals"] for v in b.images}))


@contextlib.contextmanager
def _scratch_errors(folder: Path):
    """A file of the scratch store that cannot be written (a full disk) as an :class:`InputError`."""
    try:
        yield
    except OSError as exc:
        raise InputError(f"{folder}: cannot write the scratch files of the images "
                         f"({exc.strerror or exc}); free some space or choose another folder (--scratch)") from None


def _scratch_parent(folder: str | Path) -> Path:
    """``folder`` created if needed and checked for writing, as the scratch folder's place."""
    try:
        return prepare_output_folder(folder)
    except InputError as exc:
        raise InputError(str(exc).replace("output folder", "scratch folder")) from None


def _why_not(v: int, seq_report: dict, matches: dict, names: list[str]) -> str:
    """A reason an image is in no model, from the pair and triplet records."""
    reasons = [f"triplet {[names[i] for i in m['images']]}: {m['reason']}" for m in seq_report.get("models", [])
               if v in m["images"] and not m["success"] and m.get("reason")]
    reasons += [f"pair {names[i]}|{names[j]}: {pm.report['reason']}" for (i, j), pm in matches.items()
                if v in (i, j) and "reason" in pm.report]
    return "; ".join(reasons) or "not linked to any model"


def _write_outputs(out: Path, finals: list, names: list[str], report: dict) -> dict:
    files: dict = {"models": []}
    with atomic_path(out / "sparse", directory=True) as sparse:
        for k, (block, problem, colors, _) in enumerate(finals):
            write_colmap_model(sparse / str(k), problem, [names[int(v)] for v in block.images], colors)
            files["models"].append(str(out / "sparse" / str(k)))
    if finals:
        pts = np.vstack([p.points for _, p, _, _ in finals])
        cols = np.vstack([c for _, _, c, _ in finals])
        write_ply(out / "points.ply", pts, cols)
        files["ply"] = str(out / "points.ply")
    return files
