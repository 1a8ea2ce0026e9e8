"""Benchmark of bundle adjustment: ours (sfm.bundle) against pycolmap's Ceres bundle adjuster.

Usage::

    python tools/bench_bundle.py [--problems fountain synthetic-10 synthetic-50 synthetic-200]
                                 [--methods ours ceres] [--no-covariance] [--cache DIR] [--json-out FILE]

Prints one JSON line per problem and method on stdout (progress goes to stderr)::

    {"problem": ..., "method": "ours"|"ceres", "cameras": n, "points": n, "observations": n,
     "initial_cost": ..., "final_cost": ..., "iterations": n, "seconds": ..., "peak_mb": ...,
     "converged": bool, "message": ...}

and, unless ``--no-covariance``, one line ``{"problem": ..., "method": "covariance", ...}`` per
problem of at most 50 cameras comparing our pose covariances with
``pycolmap.estimate_ba_covariance`` (largest relative difference of the diagonals).

What is compared
    Both solve the same problem from the same start: the same observations (COLMAP pixels are
    ours + 0.5, see ``sfm.bundle.colmap_io``), the same cost ``0.5 * sum |r|^2`` (trivial loss,
    residuals in pixels), intrinsics held fixed (``refine_focal_length``,
    ``refine_principal_point``, ``refine_extra_params`` off), and the same gauge: COLMAP's
    TWO_CAMS_FROM_WORLD, which ``pycolmap.bundle_adjustment`` uses and which ours reproduces
    (pose of image 0 and one translation coordinate of image 1 fixed). ``ceres`` runs what
    ``pycolmap.bundle_adjustment`` runs (``create_default_ceres_bundle_adjuster(...).solve()``
    on a config of all images with that gauge), with pycolmap's default solver options (100
    iterations at most, gradient tolerance 1e-4, DENSE_SCHUR up to 50 images, SPARSE_SCHUR
    above, all cores). ``ours`` runs ``bundle_adjust`` with default options (1 BLAS thread).
    ``iterations``: linear solves (Ceres: successful + unsuccessful steps). ``seconds``: wall
    time of the solve alone. ``peak_mb``: peak resident memory (``ru_maxrss``) of a fresh
    process that loads the problem and runs that one solve (imports included; pycolmap's
    only in the ``ceres`` process).

Problems (cached as ``.npz`` under ``--cache``/bundle, so reruns skip their construction)
    ``fountain``: COLMAP's own reconstruction of strecha_fountain-P11, run here once with pycolmap
    (``extract_features``, ``match_exhaustive``, ``incremental_mapping``) on the 11 images
    downscaled to a long side of :data:`FOUNTAIN_LONG_SIDE` px, with the known intrinsics of
    ``cameras.txt`` scaled accordingly and held fixed; then poses and points perturbed with
    ``numpy.random.default_rng(0)``: rotations by :data:`ROTATION_DEG` degrees (std per
    axis), camera centres and points by :data:`RELATIVE_SHIFT` of the scene's size (median
    distance of the camera centres to their mean).
    ``synthetic-N``: ``sfm.synthetic.make_scene`` with N cameras on a sequence (layout
    "sequence", the default camera, 1 px noise, no outliers), seed N, with the points of
    :data:`SYNTHETIC`; perturbed with ``default_rng(N)``: rotations 0.2 deg, centres and points 0.02.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench_common import DATASETS_ROOT, DEFAULT_CACHE, colmap_reconstruct, log
from sfm.bundle import BundleOptions, BundleProblem, perturb_problem, problem_from_scene
from sfm.geometry.camera import Camera, read_cameras_txt
from sfm.geometry.rigid import Rigid3
from sfm.io_utils import atomic_path

FOUNTAIN = DATASETS_ROOT / "strecha_fountain-P11"
FOUNTAIN_LONG_SIDE = 1600
ROTATION_DEG = 0.1
RELATIVE_SHIFT = 0.005
#: cameras -> points of the synthetic problems.
SYNTHETIC = {10: 5_000, 50: 20_000, 200: 100_000}
PROBLEMS = ("fountain", *(f"synthetic-{n}" for n in SYNTHETIC))
METHODS = ("ours", "ceres")
#: Covariances are compared on problems with at most this many cameras.
COVARIANCE_MAX_CAMERAS = 50


# ---------------------------------------------------------------------- problem files


def save_problem(path: Path, problem: BundleProblem) -> None:
    """Write a problem (cameras, poses, points, observations) to an ``.npz`` file, atomically."""
    cams = problem.cameras
    with atomic_path(path) as tmp:
        np.savez(
            tmp,
            models=np.array([c.model for c in cams]),
            sizes=np.array([[c.width, c.height, c.camera_id] for c in cams]),
            params=np.array([np.pad(c.params, (0, 8 - len(c.params))) for c in cams]),
            n_params=np.array([len(c.params) for c in cams]),
            image_camera=problem.image_camera,
            R=problem.rotations(),
            t=problem.translations(),
            points=problem.points,
            image_index=problem.image_index,
            point_index=problem.point_index,
            pixels=problem.pixels,
        )


def load_problem(path: Path) -> BundleProblem:
    """Read a problem written by :func:`save_problem`."""
    with np.load(path) as d:
        cams = tuple(
            Camera(str(m), int(s[0]), int(s[1]), p[:n], int(s[2]))
            for m, s, p, n in zip(d["models"], d["sizes"], d["params"], d["n_params"])
        )
        poses = tuple(Rigid3(R, t) for R, t in zip(d["R"], d["t"]))
        return BundleProblem(cams, d["image_camera"], poses, d["points"], d["image_index"], d["point_index"], d["pixels"])


def scene_size(problem: BundleProblem) -> float:
    centres = np.array([p.center for p in problem.poses])
    return float(np.median(np.linalg.norm(centres - centres.mean(axis=0), axis=1)))


def fountain_reconstruction(cache: Path):
    """COLMAP's reconstruction of strecha_fountain-P11 at :data:`FOUNTAIN_LONG_SIDE` px (cached)."""
    import cv2
    import pycolmap

    folder = cache / "fountain"
    model = folder / "sparse"
    if (model / "points3D.bin").is_file():
        log(f"fountain: COLMAP reconstruction from cache {model}")
        return pycolmap.Reconstruction(str(model))
    camera = read_cameras_txt(FOUNTAIN / "cameras.txt")[1]
    factor = FOUNTAIN_LONG_SIDE / max(camera.width, camera.height)
    small = camera.scaled(factor)
    images = folder / "images"
    images.mkdir(parents=True, exist_ok=True)
    for src in sorted((FOUNTAIN / "images").glob("*.jpg")):
        image = cv2.imread(str(src))
        cv2.imwrite(str(images / src.name), cv2.resize(image, (small.width, small.height), interpolation=cv2.INTER_AREA))
    start = time.perf_counter()
    maps, _ = colmap_reconstruct(images, small, folder / "mapping")
    if not maps:
        raise RuntimeError("fountain: pycolmap.incremental_mapping reconstructed nothing")
    rec = max(maps, key=lambda r: r.num_reg_images())
    with atomic_path(model, directory=True) as tmp:
        rec.write(str(tmp))
    log(f"fountain: COLMAP reconstructed {rec.num_reg_images()} images, {rec.num_points3D()} points "
        f"in {time.perf_counter() - start:.0f} s")
    return rec


def problem_path(name: str, cache: Path) -> Path:
    """The cached start problem ``name`` (built if absent)."""
    path = cache / f"{name}.npz"
    if path.is_file():
        return path
    from sfm.bundle import from_pycolmap
    from sfm.synthetic import SceneOptions, make_scene

    start = time.perf_counter()
    if name == "fountain":
        problem, _ = from_pycolmap(fountain_reconstruction(cache))
        size = scene_size(problem)
        rng = np.random.default_rng(0)
        shift = RELATIVE_SHIFT * size
        problem = perturb_problem(problem, rng, rotation_deg=ROTATION_DEG, center_sigma=shift, point_sigma=shift)
    else:
        n = int(name.split("-")[1])
        scene = make_scene(SceneOptions(n_cameras=n, n_points=SYNTHETIC[n], layout="sequence", noise_px=1.0), n)
        problem = perturb_problem(problem_from_scene(scene), np.random.default_rng(n), rotation_deg=0.2,
                                  center_sigma=0.02, point_sigma=0.02)
    save_problem(path, problem)
    log(f"{name}: problem built in {time.perf_counter() - start:.1f} s: {problem.n_images} images, "
        f"{problem.n_points} points, {problem.n_observations} observations")
    return path


# ---------------------------------------------------------------------- workers (one solve per process)


def run_worker(path: Path, method: str) -> dict:
    """Solve the problem in ``path`` with ``method`` in this process and describe the outcome."""
    problem = load_problem(path)
    options = BundleOptions()
    if method == "ours":
        from sfm.bundle import bundle_adjust

        start = time.perf_counter()
        result = bundle_adjust(problem, options)
        seconds = time.perf_counter() - start
        out = dict(initial_cost=result.initial_cost, final_cost=result.final_cost, iterations=result.iterations,
                   converged=result.success, message=result.message, sigma0=result.sigma0, rms_px=result.rms_px)
    elif method == "ceres":
        from sfm.bundle import colmap_bundle_adjust

        run = colmap_bundle_adjust(problem, options)
        seconds = run.seconds
        out = dict(initial_cost=run.initial_cost, final_cost=run.final_cost, iterations=run.iterations,
                   converged=run.converged, message=run.message)
    elif method == "covariance":
        return covariance_comparison(problem)
    else:
        raise ValueError(f"method: unknown {method!r}")
    return dict(cameras=problem.n_images, points=problem.n_points, observations=problem.n_observations,
                **out, seconds=round(seconds, 3), peak_mb=round(peak_memory_mb(), 1))


def peak_memory_mb() -> float:
    """Peak resident memory of this process since it started its program, MB.

    Linux's ``VmHWM`` (the high-water mark of this program's address space); ``ru_maxrss``
    would also count the parent's resident memory at the ``fork`` that started it.
    """
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def covariance_comparison(problem: BundleProblem) -> dict:
    """Largest relative difference of our pose-covariance diagonals from pycolmap's, same problem and gauge."""
    from sfm.bundle import bundle_adjust, colmap_bundle_adjust, colmap_pose_covariances

    options = BundleOptions(compute_covariance=True, covariance_a_posteriori=False)
    ours = bundle_adjust(problem, options)
    run = colmap_bundle_adjust(problem, options)
    theirs = colmap_pose_covariances(run, ours.pose_fixed)
    rel = []
    for v, c in enumerate(theirs):
        if c is None:
            continue
        free = ~ours.pose_fixed[v]
        rel.append(np.abs(np.diag(ours.covariance.poses[v])[free] / np.diag(c)[free] - 1.0))
    rel = np.concatenate(rel)
    return dict(cameras=problem.n_images, points=problem.n_points, observations=problem.n_observations,
                pose_variances=int(rel.size), max_rel_diff_pose_diag=float(rel.max()),
                median_rel_diff_pose_diag=float(np.median(rel)), gauge=ours.gauge.description,
                final_cost_ours=ours.final_cost, final_cost_ceres=run.final_cost)


def in_subprocess(*args: str) -> dict:
    """Run this script with ``args`` in a fresh Python process and return the JSON it prints last."""
    cmd = [sys.executable, str(Path(__file__).resolve()), *args]
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=None, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed with exit code {proc.returncode}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=PROBLEMS)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--no-covariance", action="store_true", help="skip the comparison with pycolmap's covariances")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="cache folder (a 'bundle' folder is made in it)")
    parser.add_argument("--json-out", type=Path, help="also write the JSON lines to this file")
    parser.add_argument("--worker", nargs=2, metavar=("PROBLEM_NPZ", "METHOD"), help=argparse.SUPPRESS)
    parser.add_argument("--build", metavar="NAME", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    cache = args.cache.expanduser() / "bundle"
    if args.worker:
        print(json.dumps(run_worker(Path(args.worker[0]), args.worker[1])))
        return 0
    if args.build:
        path = problem_path(args.build, cache)
        print(json.dumps({"path": str(path), "cameras": int(np.load(path)["R"].shape[0])}))
        return 0
    lines = []
    for name in args.problems:
        built = in_subprocess("--build", name, "--cache", str(args.cache))  # keeps this process small
        methods = list(args.methods)
        if not args.no_covariance and built["cameras"] <= COVARIANCE_MAX_CAMERAS:
            methods.append("covariance")
        for method in methods:
            log(f"{name}: {method} ...")
            record = {"problem": name, "method": method, **in_subprocess("--worker", built["path"], method)}
            line = json.dumps(record)
            print(line, flush=True)
            lines.append(line)
    if args.json_out:
        args.json_out.write_text("".join(line + "\n" for line in lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
