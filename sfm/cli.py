"""The ``sfm`` command line.

Subcommands
-----------
``sfm two-view MATCHES --camera CAMERAS_TXT [--camera2 CAMERAS_TXT] [--max-error PX] [--seed S]``
    Relative orientation of a calibrated pair from correspondences; prints a JSON report.
``sfm reconstruct IMAGES_DIR -o OUT_DIR [--camera CAMERAS_TXT] [--workers N] [--seed S] [--order name|overlap|auto]``
    The whole engine (:mod:`sfm.reconstruct`): ``OUT_DIR/sparse/0..``, ``points.ply``,
    ``report.json``, ``reconstruct.log``.
``sfm evaluate MODEL_DIR GT_DIR [--per-image]``
    Registered images, camera-centre and rotation errors after a robust similarity alignment,
    mean reprojection error: one JSON line.
``sfm compare IMAGES_DIR -o OUT_DIR [--camera CAMERAS_TXT] [--gt GT_DIR] [--ours OUR_OUT_DIR] [--colmap COLMAP_MODEL_DIR]``
    Ours against COLMAP (run on the same images unless given) and the ground truth
    (:mod:`sfm.compare`): ``OUT_DIR/report.html``, ``report.md``, ``comparison.json``; exit code 1
    when the report says something is missing.

Bad input ends with a one-line message naming the file and the problem on stderr and exit
code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

import numpy as np

from sfm.inputs import InputError, read_known_cameras, read_model

log = logging.getLogger("sfm")


def read_matches(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Correspondences ``x1 y1 x2 y2`` per line (``#`` comments) -> two ``(N, 2)`` pixel arrays."""
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file") from None
    rows = []
    for number, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        fields = text.replace(",", " ").split()
        if len(fields) != 4:
            raise InputError(f"{path}:{number}: expected 4 numbers 'x1 y1 x2 y2', got {len(fields)}")
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise InputError(f"{path}:{number}: not a number in {text!r}") from None
        if not np.isfinite(values).all():
            raise InputError(f"{path}:{number}: NaN or infinite coordinate")
        rows.append(values)
    if len(rows) < 5:
        raise InputError(f"{path}: {len(rows)} correspondences, at least 5 are needed")
    a = np.asarray(rows, dtype=np.float64)
    return a[:, :2], a[:, 2:]


def _first_camera(path: Path):
    cameras = read_known_cameras(path)
    return cameras[min(cameras)]


def cmd_two_view(args: argparse.Namespace) -> int:
    from sfm.geometry.two_view import TwoViewOptions, estimate_two_view

    x1, x2 = read_matches(args.matches)
    cam1 = _first_camera(args.camera)
    cam2 = _first_camera(args.camera2) if args.camera2 else cam1
    try:
        options = TwoViewOptions(max_error_px=args.max_error, seed=args.seed)
    except ValueError as exc:
        raise InputError(f"option {exc}") from None
    result = estimate_two_view(x1, x2, cam1, cam2, options)
    report = {"matches": str(args.matches), "correspondences": len(x1), **result.report()}
    pose = result.cam2_from_cam1 if result.cam2_from_cam1 is not None else result.essential_pose
    if pose is not None:
        report["cam2_from_cam1"] = {"quaternion_wxyz": pose.quaternion.round(12).tolist(),
                                    "translation": pose.translation.round(12).tolist()}
    if result.rotation is not None:
        from sfm.geometry.rigid import rotation_to_quaternion

        report["rotation_wxyz"] = rotation_to_quaternion(result.rotation).round(12).tolist()
    print(json.dumps(report))
    return 0 if result.success else 1


def cmd_evaluate(args: argparse.Namespace) -> int:
    from sfm.evaluation import evaluate_reconstruction

    model = read_model(args.model, "model")
    gt = read_model(args.gt, "ground truth")
    try:
        result = evaluate_reconstruction(model, gt)
    except ValueError as exc:
        raise InputError(f"{args.model}: {str(exc).removeprefix('model: ')} ({args.gt})") from None
    if not args.per_image:
        result.pop("per_image")
    print(json.dumps({"model": str(args.model), "gt": str(args.gt), **result}))
    return 0


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from sfm.duplicates import DuplicateOptions
    from sfm.inputs import list_images, prepare_output_folder
    from sfm.reconstruct import ReconstructOptions, reconstruct

    try:
        options = ReconstructOptions(workers=args.workers, seed=args.seed, order=args.order, progress=not args.quiet,
                                     duplicates=DuplicateOptions(enabled=not args.keep_duplicates))
    except ValueError as exc:
        raise InputError(f"option {exc}") from None
    list_images(args.images)  # a missing or empty image folder is an error before OUT is made
    out = args.out
    handler = None
    try:
        prepare_output_folder(out)
        log_tmp = out / f".reconstruct.log.tmp-{os.getpid()}"
        handler = logging.FileHandler(log_tmp, mode="w", encoding="utf-8")
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        handler.setLevel(logging.DEBUG)
        log.addHandler(handler)
        result = reconstruct(args.images, out, args.camera, options, scratch_dir=args.scratch,
                             camera_list=args.camera_list)
    finally:
        if handler is not None:
            log.removeHandler(handler)
            handler.close()
            if log_tmp.exists():
                log_tmp.replace(out / "reconstruct.log")
    models = result.report["stages"]["final_adjustment"]["models"]
    summary = {"out": str(out), "models": [len(m["images"]) for m in models],
               "images": len(result.image_names), "not_oriented": result.report["not_oriented"],
               "sigma0": [m["sigma0"] for m in models], "seconds": result.report["seconds"]}
    print(json.dumps(summary))
    return 0 if models else 1


def cmd_undistort(args: argparse.Namespace) -> int:
    from sfm.undistort import UndistortOptions, undistort_model

    try:
        options = UndistortOptions(workers=args.workers, text=args.text, progress=not args.quiet)
    except ValueError as exc:
        raise InputError(f"option {exc}") from None
    print(json.dumps(undistort_model(args.model, args.images, args.out, options)))
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from sfm.colmap_reference import ColmapOptions
    from sfm.compare import CompareOptions, compare

    try:
        options = CompareOptions(workers=args.workers, seed=args.seed, progress=not args.quiet,
                                 colmap=ColmapOptions(exhaustive_max_images=args.exhaustive_max_images, seed=args.seed))
    except ValueError as exc:
        raise InputError(f"option {exc}") from None
    result = compare(args.images, args.out, args.camera, args.gt, args.ours, args.colmap, options)
    data = result.data
    systems = data["systems"]
    summary = {"out": str(args.out), "report": str(result.files["html"]), "complete": data["complete"],
               "missing": data["missing"],
               "registered": {k: systems[k].get("registered", 0) for k in systems},
               "pos_err_median": {k: (systems[k].get("vs_gt") or {}).get("pos_err_median") for k in systems},
               "ours_vs_colmap_pos_diff_median": data["ours_vs_colmap"].get("pos_diff_median")}
    print(json.dumps(summary))
    return 0 if result.complete else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sfm", description="Photogrammetric structure from motion after H. Mayer.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    tv = sub.add_parser("two-view", help="relative orientation of a calibrated pair from correspondences")
    tv.add_argument("matches", type=Path, help="text file, one 'x1 y1 x2 y2' per line (pixels, top-left centre at 0)")
    tv.add_argument("--camera", type=Path, required=True, help="COLMAP cameras.txt of image 1 (and 2)")
    tv.add_argument("--camera2", type=Path, help="COLMAP cameras.txt of image 2 (default: --camera)")
    tv.add_argument("--max-error", type=float, default=1.0, help="inlier threshold, pixels (default 1)")
    tv.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    tv.set_defaults(func=cmd_two_view)
    rc = sub.add_parser("reconstruct", help="orient an ordered folder of photographs (COLMAP model, PLY, report)")
    rc.add_argument("images", type=Path, help="folder of images (a sequence, in file-name order or not: see --order)")
    rc.add_argument("-o", "--out", type=Path, required=True, help="output folder")
    rc.add_argument("--camera", type=Path, help="COLMAP cameras.txt with the known intrinsics (held fixed); "
                                                "with several cameras each image gets the one of its size")
    rc.add_argument("--camera-list", type=Path, default=None,
                    help="image-to-camera list for --camera, one 'IMAGE_NAME CAMERA_ID' per line (needed where "
                         "several cameras have an image's size)")
    rc.add_argument("--workers", type=int, default=1, help="processes for independent work (default 1)")
    rc.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    rc.add_argument("--order", choices=("name", "overlap", "auto"), default="auto",
                    help="sequence order: by file name, by the overlap of the images, or auto (default: the "
                         "overlap order where the names get it clearly wrong, up to 40 images)")
    rc.add_argument("--scratch", type=Path, default=None,
                    help="folder for the decoded images and their features during the run (a hidden folder "
                         "inside it, removed at the end; about 80 MB per 6-Mpixel image; default OUT_DIR)")
    rc.add_argument("--keep-duplicates", action="store_true",
                    help="orient identical files and frames taken from the same place too (by default one of "
                         "each group is kept, the others are listed in the report)")
    rc.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    rc.set_defaults(func=cmd_reconstruct)
    ud = sub.add_parser("undistort", help="the images and the model with pinhole cameras (for dense matching, "
                                          "Gaussian splatting): OUT_DIR/images, OUT_DIR/sparse/0")
    ud.add_argument("model", type=Path, help="COLMAP model folder, e.g. OUT_DIR/sparse/0 of sfm reconstruct")
    ud.add_argument("images", type=Path, help="folder of the model's images")
    ud.add_argument("-o", "--out", type=Path, required=True, help="output folder")
    ud.add_argument("--workers", type=int, default=1, help="threads resampling the images (default 1)")
    ud.add_argument("--text", action="store_true", help="also write the model as COLMAP text files")
    ud.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    ud.set_defaults(func=cmd_undistort)
    ev = sub.add_parser("evaluate", help="camera errors of a COLMAP model against a reference model (JSON line)")
    ev.add_argument("model", type=Path, help="COLMAP model folder (binary or text)")
    ev.add_argument("gt", type=Path, help="reference COLMAP model folder; images are matched by file name")
    ev.add_argument("--per-image", action="store_true", help="also print the errors of every image")
    ev.set_defaults(func=cmd_evaluate)
    cp = sub.add_parser("compare", help="report of ours against COLMAP and the ground truth (HTML, Markdown, JSON)")
    cp.add_argument("images", type=Path, help="folder of images, ordered by file name")
    cp.add_argument("-o", "--out", type=Path, required=True, help="output folder of the report")
    cp.add_argument("--camera", type=Path, help="COLMAP cameras.txt with the known intrinsics (held fixed by both)")
    cp.add_argument("--gt", type=Path, help="ground-truth COLMAP model folder; images are matched by file name")
    cp.add_argument("--ours", type=Path, help="output folder of sfm reconstruct (or a COLMAP model folder); default: run it")
    cp.add_argument("--colmap", type=Path, help="COLMAP model folder (or a colmap run's folder); default: run COLMAP")
    cp.add_argument("--exhaustive-max-images", type=int, default=100,
                    help="COLMAP run: exhaustive matching up to this many images, sequential above (default 100)")
    cp.add_argument("--workers", type=int, default=1, help="processes of our reconstruction (default 1)")
    cp.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    cp.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    cp.set_defaults(func=cmd_compare)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console = logging.StreamHandler(sys.stderr)
    console.setLevel(logging.DEBUG if args.verbose else logging.INFO)
    console.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    log.addHandler(console)
    level = log.level
    log.setLevel(logging.DEBUG)
    from sfm.processes import Terminated, interruption, signals_as_exceptions

    try:
        with signals_as_exceptions():  # SIGTERM as an exception: the finally blocks clean up
            return args.func(args)
    except InputError as exc:
        print(f"sfm: error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, Terminated) as exc:  # the workers and the scratch folder are gone by now
        what, code = interruption(exc)
        print(f"sfm: interrupted ({what})", file=sys.stderr)
        return code
    finally:
        log.removeHandler(console)
        log.setLevel(level)  # as the caller had it (a program or a test calling main() again)


if __name__ == "__main__":
    sys.exit(main())
