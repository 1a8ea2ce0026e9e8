"""Benchmark of calibrated two-view relative pose: ours against OpenCV and pycolmap.

Usage::

    python tools/bench_two_view.py [--sets NAME ...] [--methods ours opencv pycolmap]
                                   [--synthetic-pairs 200 | --no-synthetic] [--json-out FILE]

Prints one JSON line per input set and method on stdout (progress and warnings go to stderr)::

    {"set": ..., "method": "ours"|"opencv"|"pycolmap", "pairs": n, "failures": f, "exceptions": e,
     "rot_err_median_deg": ..., "trans_err_median_deg": ..., "frac_under_5deg": ...,
     "inliers_median": ..., "corr_median": ..., "ms_per_pair": ..., "ms_per_pair_median": ...}

Methods (all get the same undistorted pixel correspondences, the same pinhole ``K`` and the same
inlier threshold at confidence :data:`CONFIDENCE` = 0.999: :data:`THRESHOLD_PX` = 1 px on the real
sets, :data:`SYNTHETIC_THRESHOLD_PX` = 3 px, three times the noise, on the synthetic pairs):

- ``ours``: ``sfm.geometry.two_view.estimate_two_view`` with default ``TwoViewOptions`` but the
  threshold, seeded with ``numpy.random.default_rng(k)`` for pair ``k``. Its pose is the one of its
  essential matrix (``result.essential_pose``) whatever GRIC decided, so that all three are
  compared on the same task; the decisions are counted in ``decisions``.
- ``opencv``: ``cv2.findEssentialMat(method=cv2.USAC_MAGSAC, prob=0.999, threshold=1.0)`` then
  ``cv2.recoverPose`` on the RANSAC inliers. USAC uses a fixed internal seed (deterministic, not
  seedable through this call; ``cv2.setRNGSeed`` has no effect on it).
- ``pycolmap``: ``pycolmap.estimate_essential_matrix`` (LO-RANSAC, five-point, cheirality) with
  ``RANSACOptions(max_error=1.0, confidence=0.999)``, other options default, ``random_seed`` drawn
  from ``numpy.random.default_rng(k)`` for pair ``k``; the camera and the points are shifted by
  +0.5 px into COLMAP's pixel convention.

The threshold means slightly different things in the three (OpenCV's MAGSAC marginalizes over
noise scales up to it), so ``inliers_median`` compares only loosely across methods.

Inputs:

- ``synthetic``: ``--synthetic-pairs`` (200) pairs of ``sfm.synthetic.make_pair(kind="general",
  n_points=1000, noise_px=1.0, outlier_fraction=0.3)``, pair ``k`` from seed ``k``.
- every consecutive pair ``(i, i + 1)`` (file-name order) of each real set with reference poses
  (``bench_common.GT_SETS`` and any other folder with a ``gt/`` under ``--datasets``), with
  OpenCV SIFT correspondences: ``nfeatures=8000`` (OpenCV defaults otherwise) on the full-resolution
  grey image, exact 2-NN L2 matching, ratio test 0.8. On strecha_fountain-P11 (3072x2048) the
  detector finds about 3800 to 4800 features per image with the default contrast threshold, so the
  cap of 8000 does not bind, and the ratio test leaves about 1700 to 2500 correspondences per pair
  (median 2186); it binds on gtsfm_lund_door (8000 per image).
  Features and matches are cached per set in ``--cache`` (see ``bench_common``). Correspondences
  are undistorted to the pinhole camera ``K`` (changes only gtsfm_lund_door, SIMPLE_RADIAL).

Metrics, per set and method:

- ``rot_err_median_deg``: median over *all* pairs of the angle of ``R_est R_true^T``;
  ``trans_err_median_deg``: median over all pairs of the angle between estimated and true
  translation directions (0..180, sign not folded: the pose comes with cheirality resolved).
  A pair where the method returned no pose, raised an exception or returned a zero translation
  counts as 180 deg in both, so a method cannot win by failing.
- ``failures``: pairs without a pose (including ``exceptions``: pairs where the method raised).
- ``frac_under_5deg``: fraction of pairs with both errors below 5 deg.
- ``inliers_median``: median number of inliers of the returned model, over the pairs with a pose
  (RANSAC inliers for opencv and pycolmap); ``corr_median``: median correspondences per pair.
- ``ms_per_pair``: *mean* wall time (``time.perf_counter``) of the estimation call alone, per pair
  (each method in its own loop over the pairs, after one untimed warm-up call),
  including the small per-call conversions (pycolmap camera, point shift), not SIFT;
  ``ms_per_pair_median``: the median of the same times (RANSAC run times have long tails).

The reference of gtsfm_lund_door is an earlier COLMAP model, not independent ground truth.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from bench_common import (
    DATASETS_ROOT,
    DEFAULT_CACHE,
    GT_SETS,
    DatasetError,
    SiftParams,
    discover_sets,
    is_usable,
    load_correspondences,
    load_dataset,
    log,
    pose_errors_deg,
    undistorted_correspondences,
)
from sfm.conventions import make_rng, to_colmap_pixels
from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3

#: Inlier threshold given to every method on the real sets, pixels.
THRESHOLD_PX = 1.0
#: ... and on the synthetic pairs (1 px noise per coordinate), pixels.
SYNTHETIC_THRESHOLD_PX = 3.0
#: RANSAC confidence given to OpenCV and pycolmap.
CONFIDENCE = 0.999
#: Synthetic pairs: points per pair, noise and outlier fraction.
SYNTHETIC_POINTS = 1000
SYNTHETIC_NOISE_PX = 1.0
SYNTHETIC_OUTLIERS = 0.3
#: Errors below this count as a success in ``frac_under_5deg``.
SUCCESS_DEG = 5.0
#: Exceptions of one method in one set printed to stderr before the rest are only counted.
MAX_LOGGED_EXCEPTIONS = 3

METHODS = ("ours", "opencv", "pycolmap")
#: ``TwoViewOptions`` fields given to ours (``--ours-option KEY=VALUE``); empty: the defaults.
OURS_OPTIONS: dict = {}


@dataclass(frozen=True)
class Estimate:
    """What a method returned for one pair.

    Attributes
    ----------
    pose : estimated ``cam2_from_cam1`` (translation up to scale), or None if it failed
    num_inliers : inliers of the returned model (0 on failure)
    decision : our GRIC decision ("essential", "planar", "rotation", "failed"), None for the others
    """

    pose: Rigid3 | None
    num_inliers: int
    decision: str | None = None


@dataclass(frozen=True)
class Problem:
    """One pair to solve: undistorted pixel correspondences of a pinhole camera and the reference.

    Attributes
    ----------
    x1, x2 : (N, 2) pixels in images 1 and 2
    camera : PINHOLE camera of both images
    truth : reference ``cam2_from_cam1``
    threshold : inlier threshold for every method, pixels
    """

    x1: np.ndarray
    x2: np.ndarray
    camera: Camera
    truth: Rigid3
    threshold: float = THRESHOLD_PX


def run_ours(x1: np.ndarray, x2: np.ndarray, camera: Camera, threshold: float, rng: np.random.Generator) -> Estimate:
    """Our estimator (``sfm.geometry.two_view``); the pose of its essential matrix whatever GRIC decided."""
    from sfm.geometry.two_view import TwoViewOptions, estimate_two_view

    result = estimate_two_view(x1, x2, camera, camera, TwoViewOptions(**{**OURS_OPTIONS, "max_error_px": threshold}), rng)
    if not result.success:
        return Estimate(None, 0, result.decision)
    return Estimate(result.essential_pose, result.num_inliers, result.decision)


def run_opencv(x1: np.ndarray, x2: np.ndarray, camera: Camera, threshold: float, rng: np.random.Generator) -> Estimate:
    """``cv2.findEssentialMat`` (USAC_MAGSAC) + ``cv2.recoverPose``; ``rng`` is unused (USAC seeds itself)."""
    K = camera.K
    E, mask = cv2.findEssentialMat(x1, x2, K, method=cv2.USAC_MAGSAC, prob=CONFIDENCE, threshold=threshold)
    if E is None or E.shape != (3, 3) or mask is None:
        return Estimate(None, 0)
    num_inliers = int(np.count_nonzero(mask))
    passed, R, t, _ = cv2.recoverPose(E, x1, x2, K, mask=mask.copy())
    if passed == 0:
        return Estimate(None, 0)
    return Estimate(Rigid3(R, t.reshape(3)), num_inliers)


def run_pycolmap(x1: np.ndarray, x2: np.ndarray, camera: Camera, threshold: float, rng: np.random.Generator) -> Estimate:
    """``pycolmap.estimate_essential_matrix`` seeded from ``rng``, in COLMAP's pixel convention."""
    import pycolmap

    options = pycolmap.RANSACOptions(
        max_error=threshold, confidence=CONFIDENCE, random_seed=int(rng.integers(2**31 - 1))
    )
    cam = camera.to_pycolmap()
    result = pycolmap.estimate_essential_matrix(to_colmap_pixels(x1), to_colmap_pixels(x2), cam, cam, options)
    if result is None:
        return Estimate(None, 0)
    return Estimate(Rigid3.from_pycolmap(result["cam2_from_cam1"]), int(result["num_inliers"]))


RUNNERS: dict[str, Callable[[np.ndarray, np.ndarray, Camera, float, np.random.Generator], Estimate]] = {
    "ours": run_ours,
    "opencv": run_opencv,
    "pycolmap": run_pycolmap,
}


def ours_import_error() -> str | None:
    """Why our estimator cannot be imported, or None if it can."""
    try:
        from sfm.geometry.two_view import TwoViewOptions, estimate_two_view  # noqa: F401
    except ImportError as exc:
        return str(exc)
    return None


@dataclass
class Tally:
    """Per-pair results of one method on one set."""

    rot: list[float] = field(default_factory=list)
    trans: list[float] = field(default_factory=list)
    inliers: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    corr: list[int] = field(default_factory=list)
    failures: int = 0
    exceptions: int = 0
    decisions: dict = field(default_factory=dict)

    def summary(self, set_name: str, method: str) -> dict:
        rot, trans = np.array(self.rot), np.array(self.trans)
        return {
            "set": set_name,
            "method": method,
            "pairs": len(self.rot),
            "failures": self.failures,
            "exceptions": self.exceptions,
            "rot_err_median_deg": round(float(np.median(rot)), 4),
            "trans_err_median_deg": round(float(np.median(trans)), 4),
            "frac_under_5deg": round(float(np.mean((rot < SUCCESS_DEG) & (trans < SUCCESS_DEG))), 4),
            "inliers_median": float(np.median(self.inliers)) if self.inliers else None,
            "corr_median": float(np.median(self.corr)),
            "ms_per_pair": round(1000.0 * float(np.mean(self.seconds)), 3),
            "ms_per_pair_median": round(1000.0 * float(np.median(self.seconds)), 3),
            **({"decisions": self.decisions} if self.decisions else {}),
        }


def evaluate(set_name: str, problems: list[Problem], methods: list[str]) -> list[dict]:
    """Run every method on every problem (pair ``k`` seeded with ``k``); one summary per method.

    Each method runs over all pairs in its own loop, after one untimed warm-up call (imports,
    caches), so that no method's timing includes another's aftermath (thread pools winding down).
    """
    tallies = {m: Tally() for m in methods}
    for method in methods:
        tally = tallies[method]
        if problems:
            try:
                p = problems[0]
                RUNNERS[method](p.x1, p.x2, p.camera, p.threshold, make_rng(0))
            except Exception:  # reported by the timed call below
                pass
        for k, problem in enumerate(tqdm(problems, desc=f"{set_name} {method}", file=sys.stderr, leave=False)):
            start = time.perf_counter()
            try:
                estimate = RUNNERS[method](problem.x1, problem.x2, problem.camera, problem.threshold, make_rng(k))
            except Exception as exc:  # a crash on one pair is that method's failure, not the benchmark's
                estimate = Estimate(None, 0)
                tally.exceptions += 1
                if tally.exceptions <= MAX_LOGGED_EXCEPTIONS:
                    log(f"{set_name}: {method} raised on pair {k}: {type(exc).__name__}: {exc}")
            tally.seconds.append(time.perf_counter() - start)
            rot, trans = pose_errors_deg(estimate.pose, problem.truth)
            tally.rot.append(rot)
            tally.trans.append(trans)
            tally.corr.append(len(problem.x1))
            if estimate.decision is not None:
                tally.decisions[estimate.decision] = tally.decisions.get(estimate.decision, 0) + 1
            if not is_usable(estimate.pose):
                tally.failures += 1
            else:
                tally.inliers.append(estimate.num_inliers)
    return [tallies[m].summary(set_name, m) for m in methods]


def synthetic_problems(n_pairs: int) -> list[Problem]:
    """``n_pairs`` synthetic pairs, pair ``k`` from seed ``k``."""
    from sfm.synthetic import make_pair

    problems = []
    for k in range(n_pairs):
        pair = make_pair(
            kind="general",
            n_points=SYNTHETIC_POINTS,
            noise_px=SYNTHETIC_NOISE_PX,
            outlier_fraction=SYNTHETIC_OUTLIERS,
            rng=make_rng(k),
        )
        problems.append(Problem(pair.x1, pair.x2, pair.camera, pair.cam2_from_cam1, SYNTHETIC_THRESHOLD_PX))
    return problems


def dataset_problems(name: str, root: Path, params: SiftParams, cache_dir: Path) -> list[Problem]:
    """The consecutive pairs of a real set with their SIFT correspondences (raises :class:`DatasetError`)."""
    dataset = load_dataset(name, root)
    pairs = dataset.consecutive_pairs()
    problems = []
    for (i, j), (x1, x2) in zip(pairs, load_correspondences(dataset, pairs, params, cache_dir)):
        u1, u2 = undistorted_correspondences(dataset.camera, x1, x2)
        problems.append(Problem(u1, u2, dataset.pinhole, dataset.relative_pose(i, j)))
    return problems


def input_sets(args: argparse.Namespace) -> Iterator[tuple[str, list[Problem]]]:
    """The synthetic set (unless disabled) and the requested real sets, skipping broken ones."""
    if args.synthetic_pairs > 0:
        try:
            yield "synthetic", synthetic_problems(args.synthetic_pairs)
        except ImportError as exc:
            log(f"skipping the synthetic set: cannot import sfm.synthetic.make_pair ({exc})")
    params = SiftParams(nfeatures=args.nfeatures, ratio=args.ratio)
    for name in args.sets:
        try:
            yield name, dataset_problems(name, args.datasets, params, args.cache)
        except DatasetError as exc:
            log(f"skipping set {name}: {exc}")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--sets", nargs="*", metavar="NAME",
                        help="real sets to run, none for the synthetic set only "
                        "(default: %s and any other folder with a gt/)" % ", ".join(GT_SETS))
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--synthetic-pairs", type=int, default=200, metavar="N", help="synthetic pairs (default 200)")
    parser.add_argument("--no-synthetic", action="store_true", help="skip the synthetic set")
    parser.add_argument("--datasets", type=Path, default=DATASETS_ROOT, help=f"data set root (default {DATASETS_ROOT})")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help=f"feature cache folder (default {DEFAULT_CACHE})")
    parser.add_argument("--nfeatures", type=int, default=SiftParams.nfeatures, help="SIFT nfeatures (default 8000)")
    parser.add_argument("--ratio", type=float, default=SiftParams.ratio, help="ratio test (default 0.8)")
    parser.add_argument("--json-out", type=Path, metavar="FILE", help="also write the JSON lines to FILE")
    parser.add_argument("--ours-option", action="append", default=[], metavar="KEY=VALUE",
                        help="a TwoViewOptions field for ours, e.g. refine_loss=squared (repeatable)")
    args = parser.parse_args(argv)
    if args.synthetic_pairs < 0:
        parser.error("--synthetic-pairs must be >= 0")
    if args.nfeatures < 0:
        parser.error("--nfeatures must be >= 0 (0 keeps all features)")
    if not 0 < args.ratio <= 1:
        parser.error("--ratio must be in (0, 1]")
    if args.no_synthetic:
        args.synthetic_pairs = 0
    from sfm.geometry.two_view import TwoViewOptions

    for item in args.ours_option:
        key, sep, value = item.partition("=")
        if not sep or key not in TwoViewOptions.__dataclass_fields__:
            parser.error(f"--ours-option {item!r}: expected FIELD=VALUE with a TwoViewOptions field")
        kind = type(getattr(TwoViewOptions(), key))
        try:
            if kind is bool:
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(value)
                OURS_OPTIONS[key] = value.lower() in ("true", "1")
            else:
                OURS_OPTIONS[key] = value if kind is str else kind(float(value)) if kind is int else kind(value)
        except ValueError:
            parser.error(f"--ours-option {item!r}: {value!r} is not a {kind.__name__}")
    try:
        TwoViewOptions(**OURS_OPTIONS)
    except ValueError as exc:
        parser.error(f"--ours-option: {exc}")
    if args.sets is None:
        args.sets = list(GT_SETS) + [s for s in discover_sets(args.datasets) if s not in GT_SETS]
    args.cache = args.cache.expanduser()
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    methods = list(dict.fromkeys(args.methods))
    if "ours" in methods and (reason := ours_import_error()) is not None:
        log(f"skipping method ours: cannot import sfm.geometry.two_view ({reason})")
        methods.remove("ours")
    if not methods:
        log("no method to run")
        return 1
    try:
        out = open(args.json_out, "w", encoding="utf-8") if args.json_out else None
    except OSError as exc:
        log(f"cannot write --json-out {args.json_out}: {exc}")
        return 1
    try:
        for set_name, problems in input_sets(args):
            for summary in evaluate(set_name, problems, methods):
                line = json.dumps(summary)
                print(line, flush=True)
                if out is not None:
                    out.write(line + "\n")
                    out.flush()
    finally:
        if out is not None:
            out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
