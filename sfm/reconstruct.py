"""``sfm reconstruct``: from a folder of photographs to oriented cameras and points.

The stages, each timed and recorded in the report:

1. **Inputs** (:mod:`sfm.inputs`): the images in natural file-name order (every other entry of the
   folder listed with the reason it is skipped), the output folder checked for writing and locked
   for this run (:mod:`sfm.run_folder`: leftovers of killed runs removed), the memory the run will
   need stated (:mod:`sfm.memory`: fewer workers where it does not fit), the intrinsics from
   ``--camera`` (COLMAP cameras, held fixed: each image gets the one of its size, or the one the
   camera list names) or per image from EXIF (shared by images of equal size and focal length,
   refined). Once decoded, duplicates (identical files, frames from the same place:
   :mod:`sfm.duplicates`) are left out but one, and images the decoder found damaged are marked:
   they stay only where the run with them orients every image in one model, else the images are
   oriented again without them (:func:`_without_damaged`).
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
   ``reconstruct.log``; each file appears complete or not at all, and the outputs replace an
   earlier run's as one set (:func:`sfm.run_folder.publish`).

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
import functools
import logging
import multiprocessing
import shutil
import time
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from matching.image_io import Image, ImageError, load_image
from matching.pairs import FeatureOptions, ImageFeatures, PairMatches, PairOptions, PairSeed, match_pair, prepare_image
from matching.pyramid import DEFAULT_TOP_SIZE, Pyramid, pyramid_shapes
from sfm.bundle import BundleOptions, BundleProblem, bundle_adjust
from sfm.bundle.covariance import center_covariance
from sfm.duplicates import DuplicateOptions, Fingerprint, find_duplicates, fingerprint
from sfm.feature_store import StoredFeatures, StoredImage, forget, opened, store_features, store_image
from sfm.geometry.camera import Camera
from sfm.inputs import (IMAGE_SUFFIXES, InputError, assign_known_cameras, initial_camera, list_images, prepare_output_folder,
                        read_camera_list, read_known_cameras)
from sfm.io_utils import atomic_path
from sfm.memory import plan_memory
from sfm.orientation import Block, SequenceOptions, TripletOptions, from_pair_matches, orient_sequence
from sfm.orientation.block import blas_limit, block_problem
from sfm.orientation.densify import DensifyOptions, densify_block
from sfm.orientation.grow import GrowOptions, grow_model
from sfm.orientation.resection import ResectionOptions, resect_image, with_pair_matches
from sfm.orientation.ordering import (OrderOptions, check_mode, choose_order, overlap_features, pair_overlap,
                                      ring_pairs, scoring_level)
from sfm.orientation.triplets import mutual_nearest
from sfm.processes import end_pool, worker_init
from sfm.outputs import point_colors, write_colmap_model, write_ply, write_report
from sfm.run_folder import LOCK_NAME, FolderLock, new_scratch, new_staging, publish, remove_stale_scratch, remove_stale_temporaries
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
    grow : the largest model grown by resection of the images outside it, each matched with the
        images of the model it overlaps most (:mod:`sfm.orientation.grow`)
    resection : how such an image is resected (:mod:`sfm.orientation.resection`)
    duplicates : which images count as duplicates of another (identical bytes, or taken from the
        same place: :mod:`sfm.duplicates`); one of each group is kept, the others are listed in the
        report (``duplicates``)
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
    duplicates: DuplicateOptions = field(default_factory=DuplicateOptions)
    grow: GrowOptions = field(default_factory=GrowOptions)
    resection: ResectionOptions = field(default_factory=ResectionOptions)
    progress: bool = True

    def __post_init__(self) -> None:
        at_least("workers", self.workers, 1)
        at_least("second_pass_min_change", self.second_pass_min_change, 0.0)
        at_least("neighbours", self.neighbours, 1)
        at_least("reverse_below", self.reverse_below, 0)
        at_least("reverse_margin", self.reverse_margin, 0.0)
        at_least("final_outlier_threshold", self.final_outlier_threshold, 0.0)
        check_mode(self.order)
        for name, kind in (("sequence", SequenceOptions), ("densify", DensifyOptions), ("ordering", OrderOptions),
                           ("duplicates", DuplicateOptions), ("grow", GrowOptions),
                           ("resection", ResectionOptions)):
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


def _load_task(task: tuple) -> tuple[StoredImage, Fingerprint, str | None] | ImageError:
    """Decode one image into the scratch store, with its fingerprint (:mod:`sfm.duplicates`) and
    whether the decoder found it damaged; or say why it cannot be read."""
    path, folder, key, duplicates, top_size = task
    try:
        image = _usable(load_image(path), top_size)
    except ImageError as exc:
        return exc
    return store_image(folder, key, image), fingerprint(path, image.gray, duplicates), image.damaged


def _usable(image: Image, top_size: float) -> Image:
    """``image``, or :class:`ImageError` where it is smaller than the top pyramid level."""
    try:
        pyramid_shapes(image.shape, top_size=top_size)
    except ValueError as exc:
        raise ImageError(f"{image.path}: too small to use ({exc})") from None
    return image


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
            end_pool(pool)  # at once on Ctrl-C or an error
            _INHERITED_IMAGES.clear()
    else:
        detached = _map(executor, _features_task, [(image, opt) for image in images], "features", progress)
    return [_attach(image, d) for image, d in zip(images, detached)]


def _own_pool(workers: int, images: Sequence[Image] = ()) -> tuple[ProcessPoolExecutor, bool]:
    """Our own pool of ``workers`` processes, BLAS at one thread in each
    (:func:`sfm.orientation.block.one_blas_thread`),
    and whether it inherits ``images``: forked after they were stored for it (True), or, where
    processes cannot be forked, a plain pool to which the tasks carry the data (False).
    The workers also ignore Ctrl-C and exit when this process dies (:func:`sfm.processes.worker_init`)."""
    if "fork" not in multiprocessing.get_all_start_methods():
        return ProcessPoolExecutor(workers, initializer=worker_init), False
    _INHERITED_IMAGES[:] = images
    context = multiprocessing.get_context("fork")
    return ProcessPoolExecutor(workers, mp_context=context, initializer=worker_init), True


def load_stored(paths: Iterable[Path], folder: Path, executor: Executor | None = None,
                progress: bool = False, duplicates: DuplicateOptions | None = None,
                top_size: float = DEFAULT_TOP_SIZE) -> tuple[list[Image], list[Path], dict, list[StoredImage], list[Fingerprint], dict[str, str]]:
    """The readable images of ``paths`` (in order) decoded into the scratch store ``folder``
    (through ``executor`` if given): the images mapped from their files, their paths, ``{file name:
    why}`` of the others (logged), the store entries, the images' fingerprints and ``{file name:
    why}`` of those the decoder found damaged."""
    paths = list(paths)
    tasks = [(path, folder, f"{k:05d}", duplicates, top_size) for k, path in enumerate(paths)]
    loaded, used, unreadable = _readable(paths, _map(executor, _load_task, tasks, "load", progress))
    damaged = {p.name: why for p, (_, _, why) in zip(used, loaded) if why}
    return ([entry.open() for entry, _, _ in loaded], used, unreadable, [entry for entry, _, _ in loaded],
            [fp for _, fp, _ in loaded], damaged)


def _try_load(path: Path, top_size: float = DEFAULT_TOP_SIZE) -> Image | ImageError:
    try:
        return _usable(load_image(path), top_size)
    except ImageError as exc:
        return exc


def load_images(paths: Iterable[Path], threads: int = 1,
                top_size: float = DEFAULT_TOP_SIZE) -> tuple[list[Image], list[Path], dict]:
    """The readable images of ``paths`` (in order), their paths and ``{file name: why}`` of the
    others (logged; also those smaller than the top pyramid level of ``top_size``); decoded by
    ``threads`` threads."""
    paths = list(paths)
    load = functools.partial(_try_load, top_size=top_size)
    if threads > 1 and len(paths) > 1:
        with ThreadPoolExecutor(threads) as pool:
            loaded = list(pool.map(load, paths))
    else:
        loaded = [load(path) for path in paths]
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
             known: dict[int, Camera] | None, camera_list: dict[str, int] | None = None,
             list_file: Path | None = None) -> tuple[list[Camera], dict]:
    """One camera per image (shared objects where they are one camera) and how they were chosen:
    the known cameras of ``camera_file`` by size or by ``camera_list``
    (:func:`sfm.inputs.assign_known_cameras`), else from EXIF per image."""
    if camera_file is not None:
        cams = assign_known_cameras([(p, im.gray.shape[1], im.gray.shape[0]) for im, p in zip(images, paths)],
                                    known, camera_file, camera_list, list_file)
        used = sorted({c.camera_id for c in cams})
        report = {"source": str(camera_file), "camera": cams[0].model, "refined": False}
        if len(known) > 1 or camera_list is not None:
            report.update(cameras={int(k): known[k].model for k in used},
                          per_image={p.name: int(c.camera_id) for p, c in zip(paths, cams)},
                          **({"camera_list": str(list_file)} if list_file is not None else {}))
        return cams, report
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
                scratch_dir: str | Path | None = None, camera_list: str | Path | None = None) -> ReconstructResult:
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
        return _reconstruct(images_dir, out_dir, camera_file, options, executor, scratch_dir, camera_list)


def _reconstruct(images_dir: str | Path, out_dir: str | Path, camera_file: str | Path | None,
                 options: ReconstructOptions | None, executor: Executor | None,
                 scratch_dir: str | Path | None, camera_list: str | Path | None = None) -> ReconstructResult:
    options = ReconstructOptions() if options is None else options
    t_start = time.perf_counter()
    listing = list_images(images_dir)
    out = prepare_output_folder(out_dir)
    stored = executor is None  # the images and features go through a scratch store
    # the memory the run needs, from the files' headers: fewer workers where it does not fit, an
    # InputError (InsufficientMemoryError) naming the largest image where not even one does
    memory = plan_memory(listing.images, options.workers, in_memory=not stored)
    log.log(logging.WARNING if memory.lowered else logging.INFO, "%s", memory.message)
    options = replace(options, workers=memory.workers)
    scratch_parent = _scratch_parent(scratch_dir) if stored and scratch_dir is not None else out
    camera_path = Path(camera_file) if camera_file is not None else None
    known = read_known_cameras(camera_path) if camera_path is not None else None  # fails early on a bad file
    list_path = Path(camera_list) if camera_list is not None else None
    if list_path is not None and known is None:
        raise InputError(f"{list_path}: a camera list needs the cameras file it names (--camera)")
    camera_list = read_camera_list(list_path, known) if list_path is not None else None
    report: dict = {"images_dir": str(listing.folder), "out_dir": str(out), "seed": options.seed,
                    "workers": options.workers, "stages": {}, "skipped_files": dict(listing.why),
                    "memory": memory.report()}
    own_pool = executor is None and options.workers > 1
    pool = executor
    scratch = scratch_lock = staging = None
    out_lock = FolderLock.acquire(out / LOCK_NAME, "output folder")  # one run at a time in a folder
    try:
        removed = remove_stale_temporaries(out)
        removed += remove_stale_scratch(out) + (remove_stale_scratch(scratch_parent) if scratch_parent != out else [])
        if removed:
            report["removed_leftovers"] = removed
        if own_pool:  # forked before anything is loaded: the tasks name their data in the store
            pool, _ = _own_pool(options.workers)
        if stored:
            scratch, scratch_lock = new_scratch(scratch_parent)
            report["scratch_dir"] = str(scratch_parent)
        with _Stage(report, "load") as st:
            if stored:
                with _scratch_errors(scratch):
                    images, paths, unreadable, entries, prints, damaged = load_stored(
                        listing.images, scratch, pool, options.progress, options.duplicates, options.features.top_size)
            else:
                images, paths, unreadable = load_images(listing.images, top_size=options.features.top_size)
                prints = [fingerprint(p, im.gray, options.duplicates) for p, im in zip(paths, images)]
                damaged = {p.name: im.damaged for p, im in zip(paths, images) if im.damaged}
                entries = images
            duplicates = find_duplicates([p.name for p in paths], prints, options.duplicates)
            if duplicates:  # one image of each group goes on
                keep = [k for k in range(len(images)) if k not in duplicates]
                report["duplicates"] = {paths[k].name: entry for k, entry in sorted(duplicates.items())}
                images, paths, entries = ([seq[k] for k in keep] for seq in (images, paths, entries))
                damaged = {name: why for name, why in damaged.items() if name in {p.name for p in paths}}
            for name, why in damaged.items():
                log.warning("%s: damaged (%s); it is left out unless it still orients with the others", name, why)
            st.update(images=len(images), unreadable=unreadable, duplicates=len(duplicates), damaged=damaged)
        if len(images) < 2:
            raise InputError(f"{listing.folder}: {len(images)} readable image(s)"
                             + (f" ({len(duplicates)} more duplicate(s) of them)" if duplicates else "")
                             + "; at least 2 are needed"
                             + (f" ({'; '.join(problems)})" if (problems := [*unreadable.values(), *(
                                 f"{listing.folder / k}: {why}" for k, why in listing.why.items()
                                 if Path(k).suffix.lower() in IMAGE_SUFFIXES)]) else ""))
        names = [p.name for p in paths]
        cameras, cam_report = _cameras(images, paths, camera_path, known, camera_list, list_path)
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
        done: dict[tuple, PairMatches] = {}  # the pairs matched so far, by names and intrinsics

        def orient(cams: list[Camera], sel: list[int]) -> dict:
            """Pairs, orientation, densification and final adjustment of the images ``sel`` (positions
            in the sequence, in its order) with the intrinsics ``cams`` (one per image of the sequence)."""
            t_run = time.perf_counter()
            run: dict = {"stages": {}, "images": list(sel)}
            m = len(sel)
            pairs = [(i, j) for i in range(m) for j in range(i + 1, min(i + options.neighbours, m - 1) + 1)]
            if ordering.ring and m == n:
                listed = set(pairs)
                pairs += [p for p in ring_pairs(m, options.neighbours) if p not in listed]
            nm = [names[v] for v in sel]
            cm = [cams[v] for v in sel]

            def matched(tasks: list[tuple], keys: list[tuple], desc: str) -> list[PairMatches]:
                todo = [k for k, key in enumerate(keys) if key not in done]
                for k, m_ in zip(todo, _map(pool, _match_task, [tasks[k] for k in todo], desc, options.progress)):
                    done[keys[k]] = m_
                return [done[key] for key in keys]

            def key(a: int, b: int, *extra) -> tuple:
                return (nm[a], nm[b], id(cm[a]), id(cm[b]), *extra)

            with _Stage(run, "pairs") as st:
                tasks = [(refs[sel[i]], refs[sel[j]], cm[i], cm[j], options.pairs, (options.seed, i, j))
                         for i, j in pairs]
                results = matched(tasks, [key(i, j) for i, j in pairs], "pairs")
                matches: dict[tuple[int, int], PairMatches] = dict(zip(pairs, results))
                st["pairs"] = {f"{nm[i]}|{nm[j]}": _pair_entry(pm, decision=pm.two_view.decision if pm.two_view else None,
                                                               gric=pm.two_view.gric if pm.two_view else None)
                               for (i, j), pm in matches.items()}
                backward = (reverse_pairs(matches, m, options.reverse_below, options.sequence.triplet,
                                          options.reverse_margin) if options.reverse_below > 0 else [])
                tasks = [(refs[sel[j]], refs[sel[i]], cm[j], cm[i], options.pairs, (options.seed, j, i),
                          PairSeed.reversed(matches[(i, j)])) for i, j in backward]
                t0 = time.perf_counter()
                reverse = dict(zip(backward, matched(tasks, [key(j, i, "reverse") for i, j in backward],
                                                     "reverse pairs")))
                st["reverse"] = {f"{nm[j]}|{nm[i]}": _pair_entry(pm, forward=len(matches[(i, j)]))
                                 for (i, j), pm in reverse.items()}
                st["seconds_reverse"] = round(time.perf_counter() - t0, 3)
            with _Stage(run, "orientation") as st:
                sequence_matches = from_pair_matches(matches, cm, reverse=reverse)
                sequence = orient_sequence(sequence_matches, options.sequence, pool)
                st.update(sequence.report)
            with _Stage(run, "densify") as st:
                blocks = []
                st["models"] = []
                for block in sorted(sequence.blocks, key=lambda b: -b.n_images):
                    dense, rep = densify_block(block, sequence_matches, options.densify)
                    blocks.append(dense)
                    st["models"].append({"images": [nm[int(v)] for v in block.images], **rep})
            grown: dict = {}
            if options.grow.enabled and blocks and blocks[0].n_images < m:
                with _Stage(run, "grow") as st:
                    def match_grow(uv: list[tuple[int, int]]) -> list[PairMatches]:
                        tasks = [(refs[sel[u]], refs[sel[v]], cm[u], cm[v], options.pairs, (options.seed, u, v))
                                 for u, v in uv]
                        return matched(tasks, [key(u, v) for u, v in uv], "grow pairs")

                    seq_state = {"matches": sequence_matches}  # with the pairs of the images added so far

                    def resect(block: Block, v: int, uv_pairs: list) -> tuple:
                        extended = with_pair_matches(seq_state["matches"], v, uv_pairs)
                        try:
                            new, rep_ = resect_image(block, v, extended, cm, options.resection,
                                                     np.random.default_rng([options.seed, 7, v]))
                        except (ValueError, np.linalg.LinAlgError) as exc:  # a degenerate geometry: this image only
                            log.warning("grow: the resection of %s failed: %s", nm[v], exc)
                            return None, {"success": False, "reason": f"the resection failed: {exc}"}
                        if new is not None:
                            seq_state["matches"] = extended
                        return new, rep_

                    blocks, grown = grow_model(blocks, m, _overlap_score(ordering, features, cameras, sel, options),
                                               match_grow, resect, options.grow)
                    st.update(added=[nm[v] for v in grown["added"]], images={
                        nm[int(v)]: {**e, **{k: {nm[int(u)]: x for u, x in e[k].items()} for k in ("partners", "matches")
                                             if k in e}} for v, e in grown["images"].items()},
                        models=[len(b.images) for b in blocks], seconds_grow=grown["seconds"])
            with _Stage(run, "final_adjustment") as st:
                finals = []
                for block in blocks:
                    problem, rep = final_adjustment(block, cam_report["refined"], options)
                    colors = point_colors(problem, [images[sel[int(v)]].color for v in block.images])
                    finals.append((block, problem, colors, rep))
                st["models"] = [{"images": [nm[int(v)] for v in b.images], **r} for b, _, _, r in finals]
            oriented = {int(v) for b, _, _, _ in finals for v in b.images}
            # the blocks name the images by their position in ``sel``: from here on, by the sequence's
            if sel != list(range(n)):
                to_seq = np.asarray(sel, dtype=np.int64)
                finals = [(replace(b, images=to_seq[b.images], obs_image=to_seq[b.obs_image]), p, c, r)
                          for b, p, c, r in finals]
            run["finals"] = finals
            run["not_oriented"] = {nm[v]: _why_not(v, sequence.report, matches, nm)
                                   + (f"; grow: {grown['images'][str(v)]['reason']}"
                                      if str(v) in grown.get("images", {}) and "reason" in grown["images"][str(v)] else "")
                                   for v in range(m) if v not in oriented}
            run["seconds"] = round(time.perf_counter() - t_run, 3)
            return run

        everything = list(range(n))
        run = orient(cameras, everything)
        bad = [v for v in everything if names[v] in damaged]
        if bad:
            run = _without_damaged(run, bad, names, damaged, lambda: orient(cameras, [v for v in everything
                                                                                      if v not in bad]), report)
        sel = run["images"]
        refined = _refined_cameras(cameras, run["finals"]) if cam_report["refined"] else {}
        left_out = [name for name in run["not_oriented"] if name in {names[v] for v in sel}]
        if options.second_pass and (left_out or len(run["finals"]) > 1) and any(
                abs(new.focal[0] / old.focal[0] - 1.0) > options.second_pass_min_change for old, new in refined.values()):
            # the first pass's intrinsics were a guess, and it left images out: again with its refined ones
            first = run
            log.info("second pass with the refined intrinsics of the largest model (first pass: models %s, %d not oriented)",
                     [len(b.images) for b, _, _, _ in first["finals"]], len(first["not_oriented"]))
            swap = {id(old): new for old, new in refined.values()}
            run = orient([swap.get(id(c), c) for c in cameras], sel)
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
        for name, e in report.get("damaged", {}).items():
            if "left_out" in e:
                run["not_oriented"].setdefault(name, f"damaged ({e['why']}): {e['left_out']}")
        report["stages"].update(run["stages"])
        finals = run["finals"]
        report["not_oriented"] = run["not_oriented"]
        report["unreadable"] = unreadable
        with _Stage(report, "outputs") as st:
            staging = new_staging(out)  # the outputs replace an earlier run's as one set
            files = _write_outputs(staging, out, finals, names)
            st["files"] = files
        report["seconds"] = round(time.perf_counter() - t_start, 3)
        write_report(staging / "report.json", report)
        files["report"] = str(out / "report.json")
        publish(staging, out)
        staging = None
        return ReconstructResult([b for b, _, _, _ in finals], names, report, files)
    finally:
        if own_pool and pool is not None:
            end_pool(pool)  # terminated at once when an exception (Ctrl-C, SIGTERM, an error) ends the run
        if scratch is not None:
            forget(scratch)
            shutil.rmtree(scratch, ignore_errors=True)
        if scratch_lock is not None:
            scratch_lock.release()
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        out_lock.release()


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


def _overlap_score(ordering, features: Sequence[ImageFeatures], cameras: Sequence[Camera], sel: Sequence[int],
                   options: ReconstructOptions) -> Callable[[int, int], int]:
    """``score(u, v)``: the coarse overlap of the images at positions ``u, v`` of ``sel`` (positions in
    the sequence): the order stage's score where it scored every pair, else scored now
    (:func:`sfm.orientation.ordering.pair_overlap`) and kept."""
    if ordering.scores is not None:
        table, order = ordering.scores.score, ordering.order
        return lambda u, v: int(table[order[sel[u]], order[sel[v]]])
    opt = replace(options.ordering, seed=options.seed)
    level = scoring_level(features, opt.level_size)
    feats: dict[int, object] = {}
    cache: dict[tuple[int, int], int] = {}

    def score(u: int, v: int) -> int:
        a, b = sorted((sel[u], sel[v]))
        if (a, b) not in cache:
            for w in (a, b):
                if w not in feats:
                    feats[w] = overlap_features(features[w], cameras[w], level, opt)
            cache[(a, b)] = pair_overlap(feats[a], feats[b], opt, np.random.default_rng([opt.seed, a, b])).score
        return cache[(a, b)]

    return score


def _without_damaged(run: dict, bad: list[int], names: list[str], damaged: dict[str, str],
                     again: Callable[[], dict], report: dict) -> dict:
    """The pass to keep when images ``bad`` (positions in the sequence) are damaged: ``run`` (with
    them) where it orients every image in a single model, else the pass without them (``again()``)
    where that orients more of the other images (or as many, and ``run`` left a damaged one out). ``report["damaged"]`` says for each
    image why it is damaged and whether it was kept."""
    def models(r: dict) -> list[list[str]]:
        return [[names[int(v)] for v in b.images] for b, _, _, _ in r["finals"]]

    entry = {names[v]: {"why": damaged[names[v]]} for v in bad}
    report["damaged"] = entry
    oriented = {int(v) for b, _, _, _ in run["finals"] for v in b.images}
    if len(run["finals"]) == 1 and not run["not_oriented"]:
        for e in entry.values():
            e["kept"] = True
        return run
    log.info("damaged images %s: oriented again without them (with them: models %s)",
             [names[v] for v in bad], [len(m) for m in models(run)])
    other = again()
    ours, theirs = _coverage(run, leave_out=set(bad)), _coverage(other)
    all_in = all(v in oriented for v in bad)  # then the pass with them is kept unless the other does better
    kept = other if theirs > ours or (theirs == ours and not all_in) else run
    for v in bad:
        e = entry[names[v]]
        e["kept"] = kept is run and v in oriented
        if kept is other:
            e["left_out"] = ("it does not orient with the others: " + run["not_oriented"][names[v]]
                             if v not in oriented else "the others orient better without it")
            other["not_oriented"][names[v]] = f"damaged ({e['why']}): {e['left_out']}"
    report["damaged_passes"] = {"with": {"models": models(run), "seconds": run["seconds"]},
                                "without": {"models": models(other), "seconds": other["seconds"]},
                                "kept": "with" if kept is run else "without"}
    return kept


def _coverage(run: dict, leave_out: set[int] = frozenset()) -> tuple[int, int]:
    """How well a pass did: images in its largest model, then images oriented in all (not counting
    the images ``leave_out``)."""
    sizes = [len(set(map(int, b.images)) - leave_out) for b, _, _, _ in run["finals"]]
    return (max(sizes, default=0), len({int(v) for b, _, _, _ in run["finals"] for v in b.images} - leave_out))


@contextlib.contextmanager
def _scratch_errors(folder: Path):
    """A file of the scratch store that cannot be written (a full disk) as an :class:`InputError`
    naming the folder the scratch folder was made in (``folder.parent``: OUT_DIR or ``--scratch``)."""
    try:
        yield
    except OSError as exc:
        raise InputError(f"{folder.parent}: cannot write the scratch files of the images "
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


def _write_outputs(folder: Path, out: Path, finals: list, names: list[str]) -> dict:
    """The models (``sparse/<k>``) and the point cloud written into ``folder``; the files named as
    they will be in ``out``."""
    files: dict = {"models": []}
    with atomic_path(folder / "sparse", directory=True) as sparse:
        for k, (block, problem, colors, _) in enumerate(finals):
            write_colmap_model(sparse / str(k), problem, [names[int(v)] for v in block.images], colors)
            files["models"].append(str(out / "sparse" / str(k)))
    if finals:
        pts = np.vstack([p.points for _, p, _, _ in finals])
        cols = np.vstack([c for _, _, c, _ in finals])
        write_ply(folder / "points.ply", pts, cols)
        files["ply"] = str(out / "points.ply")
    return files
