"""Benchmark of pair matching (issue 3): our pyramid matching after Mayer against OpenCV SIFT.

Usage::

    python tools/bench_matching.py [--sets NAME ...] [--methods ours sift] [--json-out FILE]
                                   [--cache DIR] [--no-feature-cache] [--summary]
    python tools/bench_matching.py --timing [--workers N]

Prints one JSON line per consecutive pair ``(i, i + 1)`` (file-name order, both with a reference
pose) and method on stdout (progress and warnings go to stderr)::

    {"set": ..., "pair": "a.jpg|b.jpg", "method": "ours"|"sift", "matches": n, "inliers": m,
     "epi_self_median_px": ..., "epi_gt_median_px": ..., "outlier_frac_2px": ...,
     "inlier_outlier_frac_2px": ..., "seconds": ...}

Methods:

- ``ours``: :func:`matching.pairs.prepare_image` on every image (pyramid, Förstner points on every
  level) and :func:`matching.pairs.match_pair` with default options and the set's camera, seeded
  with ``numpy.random.default_rng(k)`` for pair ``k``. Its matches are the inliers of its own final
  orientation (the pipeline orients the pair on every level and returns only accepted matches).
  The features of each image are cached under ``--cache`` (``ours-features-<key>.npz``), keyed by
  the file (name, size, modification time), the :class:`matching.pairs.FeatureOptions` and the
  source of the modules that compute them, unless ``--no-feature-cache``.
- ``sift``: OpenCV SIFT as in ``tools/bench_two_view.py`` (``bench_common.SiftParams``: nfeatures
  8000 on the full-resolution grey image, exact L2 2-NN, ratio 0.8), plus the mutual nearest
  neighbour check (``bench_common.load_correspondences(..., mutual=True)``, cached). Its matches
  are all of those, before any geometric check.

Fields:

- ``matches``: matches the method returns; ``inliers``: those within 1 px (Sampson) of the relative
  pose estimated on them (below).
- ``epi_self_median_px``: the pose is estimated on the method's own matches with
  :func:`sfm.geometry.two_view.estimate_two_view` (known K, threshold 1 px, robust Sampson
  refinement then least squares on its inliers); this is the median symmetric epipolar distance
  (:func:`sfm.geometry.essential.symmetric_epipolar_distance`, mean of the distances in both
  images) of its inliers to that pose. It measures the precision of the matches themselves.
- ``epi_gt_median_px``: the same distance of the same inliers to the reference epipolar geometry,
  which has its own error (about 0.1 to 0.2 px on the Strecha sets), so this is only a check.
- ``outlier_frac_2px``: fraction of all returned matches farther than 2 px from the reference
  epipolar lines; ``inlier_outlier_frac_2px``: the same over the inliers (comparable across methods
  whether or not a method verifies its matches geometrically).
- ``seconds``: wall time of matching the pair from the two images' features (ours:
  :func:`match_pair`; sift: the ratio and mutual matching of the cached descriptors, timed once
  more), without feature extraction, which ``--timing`` measures.
- ours also reports ``start_level`` and ``last_level`` (the pyramid levels where the matching
  started and the last level matched by correlation).

Distances are in undistorted pixels of the full-resolution images (the points are undistorted with
the set's camera first; Strecha, Middlebury and KITTI have no distortion).

``--timing``: all 11 full-resolution images of strecha_fountain-P11, ours computed fresh (image
loading, pyramids, Förstner on every level, then matching, LSM and orientation of the pairs
``(i, i + 1)`` and ``(i, i + 2)``), on ``--workers`` processes (default: the number of cores;
the images decoded by as many threads and prepared in processes forked to inherit them,
:func:`sfm.reconstruct.prepare_images`; ``sfm reconstruct`` itself passes them through its
scratch store instead, in the same time, see docs/BENCHMARKS.md),
against COLMAP's SIFT feature extraction (``pycolmap.extract_features``, CPU, default options)
plus exhaustive matching (``pycolmap.match_exhaustive``, CPU, default options) of the same
images into a temporary database; wall times, printed as::

    {"timing": "fountain-P11", "ours_s": ..., "colmap_s": ..., "ratio": ..., ...}
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench_common import (
    DATASETS_ROOT,
    DEFAULT_CACHE,
    GT_SETS,
    Dataset,
    DatasetError,
    SiftParams,
    _load_npz,
    _save_npz,
    load_correspondences,
    load_dataset,
    load_features,
    log,
    match_ratio,
)
from matching.foerstner import Points
from matching.image_io import load_image
from matching.pairs import FeatureOptions, ImageFeatures, PairMatches, PairOptions, match_pair, prepare_image
from matching.pyramid import build_pyramid
from sfm.conventions import make_rng
from sfm.geometry.camera import Camera
from sfm.geometry.essential import essential_from_pose, symmetric_epipolar_distance
from sfm.geometry.rigid import Rigid3
from sfm.geometry.two_view import TwoViewOptions, estimate_two_view
from sfm.orientation.block import one_blas_thread
from sfm.reconstruct import load_images, prepare_images

#: The sets of the issue: Strecha (full resolution), Middlebury, KITTI.
MATCHING_SETS: tuple[str, ...] = tuple(s for s in GT_SETS if s.startswith(("strecha_", "middlebury_", "kitti_")))
METHODS = ("ours", "sift")
#: Inlier threshold of the orientation behind ``epi_self``, pixels.
SELF_THRESHOLD_PX = 1.0
#: A match farther than this from the reference epipolar lines is an outlier, pixels.
OUTLIER_PX = 2.0
#: The set and pair offsets of ``--timing``.
TIMING_SET = "strecha_fountain-P11"
TIMING_OFFSETS = (1, 2)
#: Modules whose source determines our cached features.
FEATURE_MODULES = ("matching/image_io.py", "matching/pyramid.py", "matching/foerstner.py", "matching/pairs.py")
_REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- metrics


@dataclass(frozen=True)
class Metrics:
    """Epipolar statistics of one method's matches of one pair (see the module docstring)."""

    matches: int
    inliers: int
    epi_self_median_px: float | None
    epi_gt_median_px: float | None
    outlier_frac_2px: float | None
    inlier_outlier_frac_2px: float | None

    def as_dict(self) -> dict:
        def r(v: float | None) -> float | None:
            return None if v is None else round(float(v), 5)

        return {"matches": self.matches, "inliers": self.inliers, "epi_self_median_px": r(self.epi_self_median_px),
                "epi_gt_median_px": r(self.epi_gt_median_px), "outlier_frac_2px": r(self.outlier_frac_2px),
                "inlier_outlier_frac_2px": r(self.inlier_outlier_frac_2px)}


def epipolar_metrics(x1: np.ndarray, x2: np.ndarray, camera: Camera, truth: Rigid3,
                     rng: np.random.Generator) -> Metrics:
    """Self-consistency and reference-consistency of matches ``x1, x2 : (N, 2)`` raw pixels of ``camera``."""
    u1, u2 = camera.undistort_points(x1), camera.undistort_points(x2)
    keep = np.isfinite(u1).all(axis=1) & np.isfinite(u2).all(axis=1)
    pinhole = camera.undistorted()
    n1, n2 = pinhole.cam_from_img(u1[keep]), pinhole.cam_from_img(u2[keep])
    f = pinhole.focal
    if len(n1) == 0:
        return Metrics(len(x1), 0, None, None, None, None)
    d_gt = symmetric_epipolar_distance(essential_from_pose(truth), n1, n2, f, f)
    outliers = float(np.mean(d_gt > OUTLIER_PX))
    if len(n1) < 5:
        return Metrics(len(x1), 0, None, None, outliers, None)
    options = TwoViewOptions(max_error_px=SELF_THRESHOLD_PX)
    result = estimate_two_view(u1[keep], u2[keep], pinhole, pinhole, options, rng)
    if not result.success:
        return Metrics(len(x1), 0, None, None, outliers, None)
    inl = result.inlier_mask
    d_self = symmetric_epipolar_distance(essential_from_pose(result.essential_pose), n1[inl], n2[inl], f, f)
    return Metrics(len(x1), int(inl.sum()), float(np.median(d_self)), float(np.median(d_gt[inl])), outliers,
                   float(np.mean(d_gt[inl] > OUTLIER_PX)))


# --------------------------------------------------------------------------- our features, cached


def _source_digest() -> str:
    h = hashlib.sha1()
    for rel in FEATURE_MODULES:
        h.update((_REPO / rel).read_bytes())
    return h.hexdigest()[:16]


def feature_key(path: Path, options: FeatureOptions) -> str:
    """Cache key of our features of one image file under ``options``."""
    st = path.stat()
    payload = {"file": path.name, "size": st.st_size, "mtime_ns": st.st_mtime_ns, "options": repr(options),
               "source": _source_digest()}
    return hashlib.sha1(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _points_arrays(features: ImageFeatures) -> dict[str, np.ndarray]:
    arrays = {"seconds": np.array(features.seconds)}
    for lv, p in enumerate(features.points):
        for name in ("xy", "cov", "orientation", "w", "q"):
            arrays[f"{name}_{lv}"] = getattr(p, name)
    return arrays


def _from_arrays(gray: np.ndarray, arrays: dict[str, np.ndarray], options: FeatureOptions) -> ImageFeatures | None:
    pyramid = build_pyramid(gray, top_size=options.top_size, sigma=options.pyramid_sigma)
    if not all(f"xy_{lv}" in arrays for lv in range(len(pyramid))):
        return None
    points = tuple(Points(arrays[f"xy_{lv}"], lv, arrays[f"cov_{lv}"], arrays[f"orientation_{lv}"], arrays[f"w_{lv}"],
                          arrays[f"q_{lv}"]) for lv in range(len(pyramid)))
    return ImageFeatures(pyramid, points, float(arrays["seconds"]))


def our_features(path: Path, options: FeatureOptions, cache_dir: Path | None) -> ImageFeatures:
    """Our features of the image at ``path``: from the cache under ``cache_dir`` or computed (then cached)."""
    image = load_image(path)
    if cache_dir is None:
        return prepare_image(image, options)
    file = cache_dir / f"ours-features-{feature_key(path, options)}.npz"
    cached = _load_npz(file)
    if cached is not None and (features := _from_arrays(image.gray, cached, options)) is not None:
        return features
    features = prepare_image(image, options)
    _save_npz(file, _points_arrays(features))
    return features


# --------------------------------------------------------------------------- the methods on one set


def _pair_name(dataset: Dataset, i: int, j: int) -> str:
    return f"{dataset.image_names[i]}|{dataset.image_names[j]}"


def _failure_row(dataset: Dataset, i: int, j: int, reason: str) -> dict:
    """The row of a pair that ours could not process."""
    return {"set": dataset.name, "pair": _pair_name(dataset, i, j), "method": "ours",
            **Metrics(0, 0, None, None, None, None).as_dict(), "seconds": None, "start_level": None,
            "last_level": None, "reason": reason}


def run_ours(dataset: Dataset, pairs: list[tuple[int, int]], cache_dir: Path | None) -> list[dict]:
    """Our matching of every pair of ``pairs``; one JSON-ready dict per pair.

    An exception while preparing an image or matching a pair is that pair's failure (its row says
    why), not the benchmark's.
    """
    options = FeatureOptions()
    needed = sorted({k for p in pairs for k in p})
    features: dict[int, ImageFeatures] = {}
    errors: dict[int, str] = {}
    folder = None if cache_dir is None else cache_dir / dataset.name
    for k in tqdm(needed, desc=f"{dataset.name} ours features", file=sys.stderr, leave=False):
        try:
            features[k] = our_features(dataset.image_paths[k], options, folder)
        except Exception as exc:  # reported in the rows of the pairs of this image
            errors[k] = f"prepare_image raised on {dataset.image_names[k]}: {type(exc).__name__}: {exc}"
            log(f"{dataset.name}: {errors[k]}")
    rows = []
    for k, (i, j) in enumerate(tqdm(pairs, desc=f"{dataset.name} ours", file=sys.stderr, leave=False)):
        if i in errors or j in errors:
            rows.append(_failure_row(dataset, i, j, errors.get(i) or errors[j]))
            continue
        start = time.perf_counter()
        try:
            result = match_pair(features[i], features[j], dataset.camera, dataset.camera, PairOptions(), make_rng(k))
        except Exception as exc:  # the pair's failure
            rows.append(_failure_row(dataset, i, j, f"match_pair raised: {type(exc).__name__}: {exc}"))
            log(f"{dataset.name}: {rows[-1]['reason']}")
            continue
        seconds = time.perf_counter() - start
        metrics = epipolar_metrics(result.x1, result.x2, dataset.camera, dataset.relative_pose(i, j), make_rng(k))
        row = {"set": dataset.name, "pair": _pair_name(dataset, i, j), "method": "ours", **metrics.as_dict(),
               "seconds": round(seconds, 3), "start_level": result.report.get("start_level"),
               "last_level": result.report.get("last_level")}
        if not result.success:
            row["reason"] = result.report.get("reason")
        rows.append(row)
    return rows


def run_sift(dataset: Dataset, pairs: list[tuple[int, int]], cache_dir: Path) -> list[dict]:
    """SIFT (ratio 0.8, mutual) matches of every pair; one JSON-ready dict per pair."""
    params = SiftParams()
    correspondences = load_correspondences(dataset, pairs, params, cache_dir, mutual=True)
    _, descriptors = load_features(dataset, params, cache_dir)
    rows = []
    for k, ((i, j), (x1, x2)) in enumerate(zip(pairs, correspondences)):
        start = time.perf_counter()
        match_ratio(descriptors[i], descriptors[j], params.ratio, mutual=True)
        seconds = time.perf_counter() - start
        metrics = epipolar_metrics(x1, x2, dataset.camera, dataset.relative_pose(i, j), make_rng(k))
        rows.append({"set": dataset.name, "pair": _pair_name(dataset, i, j), "method": "sift", **metrics.as_dict(),
                     "seconds": round(seconds, 3)})
    return rows


def summarize(rows: list[dict]) -> dict:
    """Medians over the pairs of one set and method (failures count as 0 matches and are left out of the rest)."""
    def med(key: str) -> float | None:
        vals = [r[key] for r in rows if r.get(key) is not None]
        return round(float(np.median(vals)), 5) if vals else None

    return {"summary": rows[0]["set"], "method": rows[0]["method"], "pairs": len(rows),
            "failures": sum(r["inliers"] == 0 for r in rows), "matches_median": med("matches"),
            "epi_self_median_px": med("epi_self_median_px"), "epi_gt_median_px": med("epi_gt_median_px"),
            "outlier_frac_2px": med("outlier_frac_2px"), "inlier_outlier_frac_2px": med("inlier_outlier_frac_2px"),
            "seconds_median": med("seconds")}


# --------------------------------------------------------------------------- --timing

_TIMING_FEATURES: list[ImageFeatures] = []  # the prepared images, inherited by the forked pair workers


def _match_indices(job: tuple[int, int, int, Camera]) -> PairMatches:
    k, i, j, camera = job
    return match_pair(_TIMING_FEATURES[i], _TIMING_FEATURES[j], camera, camera, PairOptions(), make_rng(k))


def timing_ours(dataset: Dataset, workers: int) -> dict:
    """Wall time of our whole chain on every image of ``dataset`` and the pairs at :data:`TIMING_OFFSETS`."""
    n = len(dataset.image_names)
    pairs = [(i, i + d) for d in TIMING_OFFSETS for i in range(n - d)]
    context = multiprocessing.get_context("fork")
    start = time.perf_counter()
    # decoded by `workers` threads, prepared in processes that inherit the images (the features come
    # back without level 0, the image's own grey values)
    images, _, unreadable = load_images(dataset.image_paths, workers)
    if unreadable:
        raise DatasetError(f"{dataset.name}: unreadable images {unreadable}")
    features = prepare_images(images, FeatureOptions(), workers)
    prepared = time.perf_counter()
    _TIMING_FEATURES[:] = features
    try:
        jobs = [(k, i, j, dataset.camera) for k, (i, j) in enumerate(pairs)]
        with context.Pool(workers, initializer=one_blas_thread) as pool:
            results = pool.map(_match_indices, jobs, chunksize=1)
            pool.close()
            pool.join()
    finally:
        _TIMING_FEATURES.clear()
    end = time.perf_counter()
    counts = [len(r) for r in results]
    return {"ours_s": round(end - start, 2), "ours_features_s": round(prepared - start, 2),
            "ours_pairs_s": round(end - prepared, 2), "pairs": len(pairs), "workers": workers,
            "ours_matches_median": float(np.median(counts)), "ours_matches_min": int(min(counts))}


def timing_colmap(dataset: Dataset) -> dict:
    """Wall time of COLMAP's SIFT extraction and exhaustive matching of every image of ``dataset`` (CPU)."""
    import pycolmap

    with tempfile.TemporaryDirectory(prefix="bench_matching_") as tmp:
        database = Path(tmp) / "database.db"
        start = time.perf_counter()
        pycolmap.extract_features(database, dataset.root / "images", image_names=list(dataset.image_names),
                                  device=pycolmap.Device.cpu)
        extracted = time.perf_counter()
        pycolmap.match_exhaustive(database, device=pycolmap.Device.cpu)
        end = time.perf_counter()
    return {"colmap_s": round(end - start, 2), "colmap_extract_s": round(extracted - start, 2),
            "colmap_match_s": round(end - extracted, 2)}


def run_timing(root: Path, workers: int) -> dict:
    dataset = load_dataset(TIMING_SET, root)
    ours = timing_ours(dataset, workers)
    colmap = timing_colmap(dataset)
    ours_s, colmap_s = ours.pop("ours_s"), colmap.pop("colmap_s")
    return {"timing": TIMING_SET.removeprefix("strecha_"), "ours_s": ours_s, "colmap_s": colmap_s,
            "ratio": round(ours_s / colmap_s, 3), **ours, **colmap}


# --------------------------------------------------------------------------- main


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--sets", nargs="*", metavar="NAME", default=list(MATCHING_SETS),
                        help=f"sets to run (default: {', '.join(MATCHING_SETS)})")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--datasets", type=Path, default=DATASETS_ROOT, help=f"data set root (default {DATASETS_ROOT})")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help=f"cache folder (default {DEFAULT_CACHE})")
    parser.add_argument("--no-feature-cache", action="store_true",
                        help="compute our features afresh (and do not cache them)")
    parser.add_argument("--summary", action="store_true", help="also print per-set medians ({\"summary\": set, ...})")
    parser.add_argument("--json-out", type=Path, metavar="FILE", help="also write the JSON lines to FILE")
    parser.add_argument("--timing", action="store_true", help=f"only the timing of {TIMING_SET} against COLMAP")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                        help="processes for --timing (default: the number of cores)")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error("--workers must be >= 1")
    args.cache = args.cache.expanduser()
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        out = open(args.json_out, "w", encoding="utf-8") if args.json_out else None
    except OSError as exc:
        log(f"cannot write --json-out {args.json_out}: {exc}")
        return 1

    def emit(row: dict) -> None:
        line = json.dumps(row)
        print(line, flush=True)
        if out is not None:
            out.write(line + "\n")
            out.flush()

    try:
        if args.timing:
            emit(run_timing(args.datasets, args.workers))
            return 0
        for name in args.sets:
            try:
                dataset = load_dataset(name, args.datasets)
            except DatasetError as exc:
                log(f"skipping set {name}: {exc}")
                continue
            pairs = dataset.consecutive_pairs()
            for method in args.methods:
                if method == "ours":
                    rows = run_ours(dataset, pairs, None if args.no_feature_cache else args.cache)
                else:
                    rows = run_sift(dataset, pairs, args.cache)
                for row in rows:
                    emit(row)
                if args.summary and rows:
                    emit(summarize(rows))
    finally:
        if out is not None:
            out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
