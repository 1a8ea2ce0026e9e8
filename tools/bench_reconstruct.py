"""Benchmark of the whole engine against COLMAP on the ground-truth sets.

Usage::

    python tools/bench_reconstruct.py [--sets NAME ...] [--systems ours colmap] [--workers 2]
                                      [--scaling] [--json-out FILE] [--work DIR]

For every set with a ``gt/`` folder under ``../shared/datasets`` it runs

- ``ours``: ``sfm.reconstruct.reconstruct`` on the full-resolution images with the set's
  ``cameras.txt`` (intrinsics held fixed), ``--workers`` processes;
- ``colmap``: pycolmap 4.2 with the same images and intrinsics: ``extract_features`` (SIFT, one
  shared PINHOLE/SIMPLE_RADIAL camera with the known parameters), ``match_exhaustive``,
  ``incremental_mapping`` with focal length, principal point and distortion held fixed;

and prints one JSON line per set and system::

    {"set": ..., "system": "ours"|"colmap", "registered": n, "images": n, "pos_err_median": ...,
     "pos_err_max": ..., "rot_err_median_deg": ..., "mean_reproj_px": ..., "points3D": n,
     "seconds": ..., "models": n}

``registered`` counts the ground-truth images in the largest model; errors are those of
``sfm.evaluation.evaluate_reconstruction`` (robust similarity alignment, reference units) on
that model. ``seconds`` is the wall time of the whole run (reading images to writing the model).
With ``--scaling`` it also prints, for the first 10, 25 and 51 frames of kitti_snippet1,
``{"scaling": "kitti_snippet1", "frames": n, "seconds": ..., "seconds_per_image": ...}`` (ours).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_common import DATASETS_ROOT, DatasetError, colmap_reconstruct, discover_sets, log  # noqa: E402

from sfm.evaluation import evaluate_reconstruction  # noqa: E402
from sfm.geometry.camera import read_cameras_txt  # noqa: E402

SYSTEMS = ("ours", "colmap")


def _summary(set_name: str, system: str, models: list, gt, seconds: float) -> dict:
    row = {"set": set_name, "system": system, "registered": 0, "images": gt.num_reg_images(), "pos_err_median": None,
           "pos_err_max": None, "rot_err_median_deg": None, "mean_reproj_px": None, "points3D": 0,
           "seconds": round(seconds, 2), "models": len(models)}
    if not models:
        return row
    best = max(models, key=lambda r: r.num_reg_images())
    try:
        res = evaluate_reconstruction(best, gt)
    except ValueError as exc:
        row["error"] = str(exc)
        row["registered"] = best.num_reg_images()
        return row
    row.update({k: res[k] for k in ("registered", "pos_err_median", "pos_err_max", "rot_err_median_deg",
                                    "mean_reproj_px", "points3D")})
    return row


def run_ours(images: Path, camera_file: Path, work: Path, workers: int) -> tuple[list, float]:
    import pycolmap

    from sfm.reconstruct import ReconstructOptions, reconstruct

    out = work / "ours"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    result = reconstruct(images, out, camera_file, ReconstructOptions(workers=workers, progress=False))
    seconds = time.perf_counter() - t0
    return [pycolmap.Reconstruction(p) for p in result.files.get("models", [])], seconds


def run_colmap(images: Path, camera_file: Path, work: Path) -> tuple[list, float]:
    """COLMAP with the set's intrinsics held fixed (:func:`bench_common.colmap_reconstruct`)."""
    cameras = read_cameras_txt(camera_file)
    return colmap_reconstruct(images, cameras[min(cameras)], work / "colmap")


def main(argv: list[str] | None = None) -> int:
    import pycolmap

    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--sets", nargs="*", metavar="NAME", help="sets to run (default: every set with a gt/)")
    parser.add_argument("--systems", nargs="+", choices=SYSTEMS, default=list(SYSTEMS))
    parser.add_argument("--workers", type=int, default=2, help="processes for ours (default 2)")
    parser.add_argument("--datasets", type=Path, default=DATASETS_ROOT)
    parser.add_argument("--scaling", action="store_true", help="also time ours on 10, 25, 51 frames of kitti_snippet1")
    parser.add_argument("--json-out", type=Path, metavar="FILE")
    parser.add_argument("--work", type=Path, help="working folder (default: a temporary one)")
    args = parser.parse_args(argv)
    sets = args.sets if args.sets else [s for s in discover_sets(args.datasets)]
    work_root = args.work or Path(tempfile.mkdtemp(prefix="bench-reconstruct-"))
    lines = []

    def emit(row: dict) -> None:
        line = json.dumps(row)
        print(line, flush=True)
        lines.append(line)

    for name in sets:
        folder = args.datasets / name
        if not (folder / "gt").is_dir() or not (folder / "cameras.txt").is_file():
            log(f"skipping {name}: no gt/ or cameras.txt")
            continue
        gt = pycolmap.Reconstruction(str(folder / "gt"))
        for system in args.systems:
            work = work_root / name
            work.mkdir(parents=True, exist_ok=True)
            log(f"{name}: {system} ...")
            try:
                if system == "ours":
                    models, seconds = run_ours(folder / "images", folder / "cameras.txt", work, args.workers)
                else:
                    models, seconds = run_colmap(folder / "images", folder / "cameras.txt", work)
            except (DatasetError, ValueError, RuntimeError) as exc:
                log(f"{name}: {system} failed: {exc}")
                models, seconds = [], float("nan")
            emit(_summary(name, system, models, gt, seconds))
    if args.scaling:
        kitti = args.datasets / "kitti_snippet1"
        frames = sorted((kitti / "images").iterdir())
        for n in (10, 25, 51):
            sub = work_root / f"kitti_{n}" / "images"
            sub.mkdir(parents=True, exist_ok=True)
            for f in frames[:n]:
                if not (sub / f.name).exists():
                    (sub / f.name).symlink_to(f.resolve())
            _, seconds = run_ours(sub, kitti / "cameras.txt", sub.parent, args.workers)
            emit({"scaling": "kitti_snippet1", "frames": n, "seconds": round(seconds, 2),
                  "seconds_per_image": round(seconds / n, 3)})
    if args.json_out:
        args.json_out.write_text("\n".join(lines) + "\n")
    if args.work is None:
        shutil.rmtree(work_root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
