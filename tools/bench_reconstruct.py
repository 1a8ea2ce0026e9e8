"""Benchmark of the whole engine against COLMAP on the ground-truth sets.

Usage::

    python tools/bench_reconstruct.py [--sets NAME ...] [--systems ours colmap] [--workers 2]
                                      [--shuffle SEED] [--scaling] [--scaling-systems ours colmap]
                                      [--reuse] [--json-out FILE] [--work DIR] [--datasets DIR]

For every set with a ``gt/`` folder under ``../shared/datasets`` (or ``--datasets``) it runs

- ``ours``: ``sfm.reconstruct.reconstruct`` on the full-resolution images with the set's
  ``cameras.txt`` (intrinsics held fixed), ``--workers`` processes;
- ``colmap``: pycolmap 4.2 with the same images and intrinsics
  (:func:`sfm.colmap_reference.colmap_reconstruct` through ``bench_common``: SIFT, exhaustive
  matching, incremental mapping with focal length, principal point and distortion held fixed);

and prints one JSON line per set and system::

    {"set": ..., "system": "ours"|"colmap", "shuffle": null|SEED, "registered": n, "images": n,
     "pos_err_median": ..., "pos_err_max": ..., "rot_err_median_deg": ..., "ate_rmse": ...,
     "ate_median": ..., "ate_max": ..., "mean_reproj_px": ..., "points3D": n,
     "mean_track_length": ..., "seconds": ..., "models": n, "output": ...}

``registered`` counts the ground-truth images in the largest model; errors are those of
``sfm.evaluation.evaluate_reconstruction`` on that model, in reference units: ``pos_err_*`` and
``rot_err_*`` after the robust alignment whose rotation comes from the cameras' orientations,
``ate_*`` the absolute trajectory error as the SLAM benchmarks define it (one least-squares
Umeyama similarity from the camera centres of all common images). ``mean_track_length`` is the
mean number of observations per 3D point of that model (as written). ``seconds`` is the wall
time of the whole run (reading images to writing the model).

With ``--shuffle SEED`` every set is run on its images renamed by a seeded permutation: links
``<work>/<set>_shuffle<SEED>/images/img_<hex>.<ext>`` to the originals (names drawn from
``numpy.random.default_rng(SEED)``: the same seed gives the same names, and their order says
nothing about the sequence), the ground truth renamed alike (a text model in
``<work>/<set>_shuffle<SEED>/gt``), ``cameras.txt`` unchanged, the mapping original -> new in
``<work>/<set>_shuffle<SEED>/shuffle.json``; the outputs go beside them (``ours/``, ``colmap/``).
The scaling runs are not shuffled.

Outputs are kept. Everything goes under ``--work`` (default ``~/.cache/mayer-sfm/bench-reconstruct``,
printed on stderr): ``<work>/<set>/ours/`` is the whole output folder of ``sfm reconstruct``
(``sparse/0..``, ``points.ply``, ``report.json``), ``<work>/<set>/colmap/`` COLMAP's run folder
(``sparse/<k>/``, ``colmap_run.json``, ``database.db``); ``output`` in each line is that folder.
A later comparison reuses them without running anything again (the command is printed)::

    sfm compare IMAGES -o OUT --camera CAMERAS_TXT --gt GT --ours <work>/<set>/ours --colmap <work>/<set>/colmap

With ``--reuse`` a system whose output is already there (ours: ``report.json``; colmap:
``colmap_run.json``) is not run again: its models are read back and ``seconds`` is the one
recorded then.

With ``--scaling`` it also runs the first 10, 25 and 51 frames of kitti_snippet1 (links to the
images in ``<work>/kitti_snippet1_first<n>/images``; outputs beside them) with the systems of
``--scaling-systems`` (default ours) and prints per run::

    {"scaling": "kitti_snippet1", "system": ..., "frames": n, "seconds": ..., "seconds_per_image": ...,
     "registered": n, "models": n, "pos_err_median": ..., "pos_err_max": ..., "rot_err_median_deg": ...,
     "ate_rmse": ..., "ate_median": ..., "ate_max": ..., "mean_reproj_px": ..., "points3D": n,
     "mean_track_length": ..., "output": ...}
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from bench_common import (DATASETS_ROOT, IMAGE_EXTENSIONS, DatasetError, colmap_reconstruct,  # noqa: E402
                          discover_sets, log)

from sfm.evaluation import evaluate_reconstruction  # noqa: E402
from sfm.geometry.camera import read_cameras_txt  # noqa: E402

SYSTEMS = ("ours", "colmap")
#: Default folder of the kept outputs.
DEFAULT_WORK = Path("~/.cache/mayer-sfm/bench-reconstruct").expanduser()
#: The frame counts of the scaling runs on kitti_snippet1.
SCALING_FRAMES = (10, 25, 51)
SCALING_SET = "kitti_snippet1"


#: The absolute-trajectory-error fields of a line (from ``evaluate_reconstruction``'s ``ate``).
ATE_FIELDS = ("ate_rmse", "ate_median", "ate_max")


def mean_track_length(rec) -> float | None:
    """Mean number of observations per 3D point of a ``pycolmap.Reconstruction`` (None without points)."""
    lengths = [p.track.length() for p in rec.points3D.values()]
    return float(sum(lengths) / len(lengths)) if lengths else None


def _summary(set_name: str, system: str, models: list, gt, seconds: float) -> dict:
    row = {"set": set_name, "system": system, "registered": 0, "images": gt.num_reg_images(), "pos_err_median": None,
           "pos_err_max": None, "rot_err_median_deg": None, **{k: None for k in ATE_FIELDS}, "mean_reproj_px": None,
           "points3D": 0, "mean_track_length": None, "seconds": round(seconds, 2), "models": len(models)}
    if not models:
        return row
    best = max(models, key=lambda r: r.num_reg_images())
    row["mean_track_length"] = mean_track_length(best)
    try:
        res = evaluate_reconstruction(best, gt)
    except ValueError as exc:
        row["error"] = str(exc)
        row["registered"] = best.num_reg_images()
        row["points3D"] = int(best.num_points3D())
        return row
    row.update({k: res[k] for k in ("registered", "pos_err_median", "pos_err_max", "rot_err_median_deg",
                                    "mean_reproj_px", "points3D")})
    row.update({k: res["ate"][k] for k in ATE_FIELDS})
    return row


def _read_models(folders) -> list:
    import pycolmap

    return [pycolmap.Reconstruction(str(p)) for p in folders if Path(p).is_dir()]


def run_ours(images: Path, camera_file: Path, out: Path, workers: int, reuse: bool = False) -> tuple[list, float]:
    """``sfm reconstruct`` into ``out`` (the whole output folder is kept); its models and wall time."""
    from sfm.reconstruct import ReconstructOptions, reconstruct

    report = out / "report.json"
    if reuse and report.is_file():
        data = json.loads(report.read_text())
        log(f"reusing {out} (ours, {data.get('seconds')} s then)")
        return _read_models(sorted((out / "sparse").glob("[0-9]*"), key=lambda p: int(p.name))), float(data["seconds"])
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    result = reconstruct(images, out, camera_file, ReconstructOptions(workers=workers, progress=False))
    seconds = time.perf_counter() - t0
    return _read_models(result.files.get("models", [])), seconds


def run_colmap(images: Path, camera_file: Path, out: Path, reuse: bool = False) -> tuple[list, float]:
    """COLMAP with the set's intrinsics held fixed into the run folder ``out`` (kept)."""
    record = out / "colmap_run.json"
    if reuse and record.is_file():
        data = json.loads(record.read_text())
        log(f"reusing {out} (colmap, {data['timings'].get('total')} s then)")
        # the recorded folders, found under ``out`` (the run folder may have been moved)
        return _read_models([out / "sparse" / Path(p).name for p in data.get("model_dirs", [])]), \
            float(data["timings"]["total"])
    cameras = read_cameras_txt(camera_file)
    return colmap_reconstruct(images, cameras[min(cameras)], out)


def run_system(system: str, images: Path, camera_file: Path, out: Path, workers: int, reuse: bool) -> tuple[list, float]:
    try:
        if system == "ours":
            return run_ours(images, camera_file, out, workers, reuse)
        return run_colmap(images, camera_file, out, reuse)
    except (DatasetError, ValueError, RuntimeError, OSError) as exc:
        log(f"{images}: {system} failed: {exc}")
        return [], float("nan")


def compare_command(images: Path, camera_file: Path, gt: Path, work: Path) -> str:
    """The ``sfm compare`` command that reuses the kept outputs of one set."""
    return (f"sfm compare {images} -o {work / 'compare'} --camera {camera_file} --gt {gt} "
            f"--ours {work / 'ours'} --colmap {work / 'colmap'}")


def shuffled_names(names: list[str], seed: int) -> dict[str, str]:
    """original -> ``img_<8 hex>.<ext>`` for the file names ``names``, a permutation seeded by ``seed``.

    Distinct random names are drawn from ``numpy.random.default_rng(seed)`` and handed out by a
    random permutation, so the names' order (sorted, natural) says nothing about the original one.
    The same names and seed give the same mapping.
    """
    rng = np.random.default_rng(seed)
    tokens: set[str] = set()
    while len(tokens) < len(names):
        tokens.add(rng.bytes(4).hex())
    pool = sorted(tokens)
    order = rng.permutation(len(names))
    ordered = sorted(names)
    return {name: f"img_{pool[k]}{Path(name).suffix}" for name, k in zip(ordered, order)}


def shuffled_set(folder: Path, work_root: Path, seed: int) -> tuple[Path, Path, Path]:
    """The set ``folder`` with its images renamed by :func:`shuffled_names` (made afresh each run).

    Returns the folder of links, the renamed ground-truth text model and the set's work folder.
    """
    import pycolmap

    base = work_root / f"{folder.name}_shuffle{seed}"
    images, gt_dir = base / "images", base / "gt"
    originals = sorted(p for p in (folder / "images").iterdir()
                       if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    mapping = shuffled_names([p.name for p in originals], seed)
    shutil.rmtree(images, ignore_errors=True)
    shutil.rmtree(gt_dir, ignore_errors=True)
    images.mkdir(parents=True)
    gt_dir.mkdir(parents=True)
    for p in originals:
        (images / mapping[p.name]).symlink_to(p.resolve())
    gt = pycolmap.Reconstruction(str(folder / "gt"))
    missing = []
    for image in gt.images.values():
        if image.name in mapping:
            image.name = mapping[image.name]
        else:
            missing.append(image.name)
    if missing:
        log(f"{folder.name}: {len(missing)} ground-truth image(s) not in {folder / 'images'} keep their names")
    gt.write_text(str(gt_dir))
    (base / "shuffle.json").write_text(json.dumps({"set": folder.name, "seed": seed, "names": mapping}, indent=1) + "\n")
    return images, gt_dir, base


def scaling_images(kitti: Path, work_root: Path, n: int) -> Path:
    """A folder of links to the first ``n`` frames of the set (made once)."""
    frames = sorted(p for p in (kitti / "images").iterdir() if p.is_file())
    sub = work_root / f"{kitti.name}_first{n}" / "images"
    sub.mkdir(parents=True, exist_ok=True)
    wanted = {f.name for f in frames[:n]}
    for old in sub.iterdir():
        if old.name not in wanted:
            old.unlink()
    for f in frames[:n]:
        if not (sub / f.name).exists():
            (sub / f.name).symlink_to(f.resolve())
    return sub


def main(argv: list[str] | None = None) -> int:
    import pycolmap

    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--sets", nargs="*", metavar="NAME",
                        help="sets to run (default: every set with a gt/; none given: none, e.g. with --scaling)")
    parser.add_argument("--systems", nargs="+", choices=SYSTEMS, default=list(SYSTEMS))
    parser.add_argument("--workers", type=int, default=2, help="processes for ours (default 2)")
    parser.add_argument("--datasets", type=Path, default=DATASETS_ROOT)
    parser.add_argument("--shuffle", type=int, metavar="SEED",
                        help="run every set on its images renamed by a permutation seeded by SEED (and its "
                             "ground truth renamed alike)")
    parser.add_argument("--scaling", action="store_true",
                        help=f"also run the first {', '.join(map(str, SCALING_FRAMES))} frames of {SCALING_SET}")
    parser.add_argument("--scaling-systems", nargs="+", choices=SYSTEMS, default=["ours"],
                        help="systems of the scaling runs (default ours)")
    parser.add_argument("--reuse", action="store_true", help="read back outputs already in --work instead of running")
    parser.add_argument("--json-out", type=Path, metavar="FILE")
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK,
                        help=f"folder of the kept outputs (default {DEFAULT_WORK})")
    args = parser.parse_args(argv)
    if args.sets is None:
        args.sets = discover_sets(args.datasets)
    work_root = args.work.expanduser().resolve()
    work_root.mkdir(parents=True, exist_ok=True)
    log(f"outputs are kept under {work_root}")
    lines, commands = [], []

    def emit(row: dict) -> None:
        line = json.dumps(row)
        print(line, flush=True)
        lines.append(line)

    for name in args.sets:
        folder = args.datasets / name
        if not (folder / "gt").is_dir() or not (folder / "cameras.txt").is_file():
            log(f"skipping {name}: no gt/ or cameras.txt")
            continue
        if args.shuffle is None:
            images, gt_dir, work = folder / "images", folder / "gt", work_root / name
        else:
            images, gt_dir, work = shuffled_set(folder, work_root, args.shuffle)
            log(f"{name}: images renamed with seed {args.shuffle} in {images}")
        gt = pycolmap.Reconstruction(str(gt_dir))
        work.mkdir(parents=True, exist_ok=True)
        for system in args.systems:
            log(f"{name}: {system} ...")
            out = work / system
            models, seconds = run_system(system, images, folder / "cameras.txt", out, args.workers, args.reuse)
            row = _summary(name, system, models, gt, seconds)
            emit({"set": row.pop("set"), "system": row.pop("system"), "shuffle": args.shuffle, **row,
                  "output": str(out)})
        commands.append(compare_command(images, folder / "cameras.txt", gt_dir, work))
    if args.scaling:
        kitti = args.datasets / SCALING_SET
        gt = pycolmap.Reconstruction(str(kitti / "gt"))
        for n in SCALING_FRAMES:
            images = scaling_images(kitti, work_root, n)
            for system in args.scaling_systems:
                log(f"{SCALING_SET} first {n}: {system} ...")
                out = images.parent / system
                models, seconds = run_system(system, images, kitti / "cameras.txt", out, args.workers, args.reuse)
                row = _summary(SCALING_SET, system, models, gt, seconds)
                emit({"scaling": SCALING_SET, "system": system, "frames": n, "seconds": round(seconds, 2),
                      "seconds_per_image": round(seconds / n, 3), "registered": row["registered"],
                      "models": row["models"], **{k: row[k] for k in ("pos_err_median", "pos_err_max",
                                                                     "rot_err_median_deg", *ATE_FIELDS,
                                                                     "mean_reproj_px", "points3D",
                                                                     "mean_track_length")},
                      "output": str(out)})
            if set(args.scaling_systems) == set(SYSTEMS):
                commands.append(compare_command(images, kitti / "cameras.txt", kitti / "gt", images.parent))
    if args.json_out:
        args.json_out.write_text("\n".join(lines) + "\n")
    log(f"outputs kept under {work_root}")
    for cmd in commands:
        log(f"compare without running again: {cmd}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
