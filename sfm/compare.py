"""``sfm compare``: our reconstruction against COLMAP's and the ground truth, as a report a person reads.

:func:`compare` takes an image folder and, for each system, either a finished result or runs it:

- **ours**: ``--ours`` is the output folder of ``sfm reconstruct`` (``sparse/0..`` and
  ``report.json``, from which the timings per stage, sigma_0 and the pose standard deviations
  are taken) or a plain COLMAP model folder; without it :func:`sfm.reconstruct.reconstruct`
  runs into ``OUT_DIR/ours``.
- **COLMAP**: ``--colmap`` is a COLMAP model folder, a folder with ``sparse/<k>/`` models, or the
  folder of a :func:`sfm.colmap_reference.colmap_reconstruct` run (whose ``colmap_run.json``
  gives the options and timings); without it that runner makes one in ``OUT_DIR/colmap``.

Both get the same images (:func:`sfm.inputs.list_images`) and, with ``--camera``, the same
intrinsics held fixed. Of several models of a system the one with most registered images is
compared; the others are counted.

Alignment and errors use :mod:`sfm.evaluation`, the code of ``sfm evaluate``, so the numbers are
the same: a robust similarity from the camera centres of the images two models share (matched
by file name), its rotation then from the cameras' rotations. Ours is aligned to COLMAP
(per-image differences) and, with ``--gt``, each to the ground truth (per-image errors). Every
alignment is cross-checked with ``pycolmap.align_reconstructions_via_proj_centers`` and, against
the ground truth, ``pycolmap.compare_reconstructions``; the disagreement is recorded.

Files in ``OUT_DIR``: ``report.html`` (one self-contained page, figures embedded as PNG),
``report.md`` (figures in ``figures/``), ``comparison.json`` (every number of both),
``compare.log``; ``ours/`` and ``colmap/`` when they were run.

Bad input. :class:`sfm.inputs.InputError` (the CLI's exit code 2, no report) only when nothing
can be compared: the image folder is missing or has no image, the output folder cannot be
written, ``--camera`` cannot be read or does not fit the images' size. Everything else - a
``--ours``/``--colmap``/``--gt`` folder that is not a COLMAP model, a ground truth without an
image in common, a system that makes no model - is written into the report as missing
(``comparison.json["missing"]``, a box at the top of the page), and :attr:`Comparison.complete`
is False (exit code 1).

comparison.json (``"format": "sfm-compare/1"``)::

    inputs            images_dir, images, image_names, camera, gt, ours, colmap, out_dir
    complete, missing, notes, summary (the sentences at the top of the page)
    systems.<s>       s in (ours, colmap): available, origin (given|run), path, error, models,
                      registered, registered_all, registered_of_folder, points3D, observations,
                      track_length{mean, median, max, histogram{values, counts}},
                      reprojection{mean_px, per_observation_mean_px, median_px, rms_px, max_px,
                      histogram{edges, counts}}, sigma0_residuals, redundancy,
                      timings{stages, total}, engine (ours' report.json: sigma0, rms_px, gauge,
                      point_std_median), options (COLMAP's), per_image{name: observations,
                      reproj_rms_px[, pose_std_rot_deg, pose_std_t]},
                      vs_gt (= sfm evaluate --per-image), vs_gt_error, vs_gt_check (pycolmap)
    ours_vs_colmap    available, error, evaluation (evaluate_reconstruction(ours, COLMAP), COLMAP
                      units), units, to_gt_scale, pos_diff_median/max, rot_diff_median/max_deg,
                      per_image{name: pos_diff, rot_diff_deg}, check (pycolmap)
    gt                available, path, error, images, common_with_folder, image_names
    ellipses          available, reason
    figures           [{name, title, file}]

Units: positions in ground-truth units when a ground truth is given (the COLMAP-relative
differences are then scaled by COLMAP's similarity to the ground truth), else in COLMAP's model
units; angles in degrees; image quantities in pixels; times in seconds.
"""

from __future__ import annotations

import datetime
import json
import logging
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sfm.colmap_reference import RUN_RECORD, ColmapOptions, colmap_reconstruct, output_to
from sfm.evaluation import Similarity, align_poses, evaluate_reconstruction, poses_of
from sfm.geometry.rigid import Rigid3, rotation_angle_deg
from sfm.inputs import InputError, list_images, prepare_output_folder, read_known_cameras
from sfm.outputs import write_report
from sfm.validation import at_least

log = logging.getLogger("sfm")

SYSTEMS = ("ours", "colmap")
LABELS = {"ours": "ours", "colmap": "COLMAP", "gt": "ground truth"}
FORMAT = "sfm-compare/1"


@dataclass(frozen=True)
class CompareOptions:
    """Options of :func:`compare`.

    Attributes
    ----------
    workers : processes of our reconstruction when it is run
    seed : seed of our reconstruction, of the alignments' sampling and of the plotted point subsample
    progress : progress bars of our reconstruction
    colmap : options of the COLMAP run (:class:`sfm.colmap_reference.ColmapOptions`)
    residual_bins : bins of the reprojection error histograms
    max_plot_points : points of each model drawn in the top view at most (a seeded subsample)
    """

    workers: int = 1
    seed: int = 0
    progress: bool = True
    colmap: ColmapOptions = field(default_factory=ColmapOptions)
    residual_bins: int = 40
    max_plot_points: int = 20000

    def __post_init__(self) -> None:
        at_least("workers", self.workers, 1)
        at_least("seed", self.seed, 0)
        at_least("residual_bins", self.residual_bins, 5)
        at_least("max_plot_points", self.max_plot_points, 0)


@dataclass(eq=False)
class Source:
    """One system's (or the ground truth's) models and what came with them."""

    role: str
    path: Path | None = None
    origin: str = "none"
    models: list = field(default_factory=list)  # [(folder, pycolmap.Reconstruction)], most registered first
    error: str | None = None
    report: dict | None = None  # ours: report.json of sfm reconstruct
    record: dict | None = None  # COLMAP: colmap_run.json of colmap_reconstruct

    @property
    def model(self):
        return self.models[0][1] if self.models else None

    @property
    def model_dir(self) -> Path | None:
        return self.models[0][0] if self.models else None


@dataclass(frozen=True, eq=False)
class Comparison:
    """What :func:`compare` wrote: the data of comparison.json and the files."""

    data: dict
    files: dict

    @property
    def complete(self) -> bool:
        return bool(self.data["complete"])


# ---------------------------------------------------------------------------------------- inputs


def is_model_dir(path: Path) -> bool:
    """A folder with COLMAP's ``cameras`` and ``images`` files (binary or text)."""
    if not path.is_dir():
        return False
    names = {p.name for p in path.iterdir()}
    return {"cameras.bin", "images.bin"} <= names or {"cameras.txt", "images.txt"} <= names


def read_models(path: Path) -> tuple[list, str | None]:
    """The COLMAP models of ``path``: itself, or ``path/sparse/<k>/``, or ``path/<k>/``.

    Returns ``([(folder, pycolmap.Reconstruction)], None)``, most registered images first, or
    ``([], message)`` saying what is wrong.
    """
    import pycolmap

    if not path.exists():
        return [], f"{path}: no such folder"
    if not path.is_dir():
        return [], f"{path}: not a folder"
    if is_model_dir(path):
        folders = [path]
    else:
        parent = path / "sparse" if (path / "sparse").is_dir() else path
        folders = sorted((p for p in parent.iterdir() if is_model_dir(p)), key=lambda p: p.name)
    if not folders:
        return [], (f"{path}: not a COLMAP model (no cameras and images .bin or .txt in it, "
                    "nor in sparse/<k>/ or <k>/ below it)")
    models = []
    for folder in folders:
        try:
            models.append((folder, pycolmap.Reconstruction(str(folder))))
        except Exception as exc:  # pycolmap raises its own types for broken files
            return [], f"{folder}: cannot read the COLMAP model: {exc}"
    models.sort(key=lambda m: -m[1].num_reg_images())
    if models[0][1].num_reg_images() == 0:
        return models, f"{models[0][0]}: the COLMAP model has no registered image"
    return models, None


def _find_json(path: Path, name: str, key: str) -> dict | None:
    """``name`` in ``path`` or up to two folders above it (a model folder ``out/sparse/0``), if it holds ``key``."""
    for folder in (path, path.parent, path.parent.parent):
        f = folder / name
        if f.is_file():
            try:
                data = json.loads(f.read_text())
            except (OSError, ValueError) as exc:
                log.warning("%s: cannot read (%s)", f, exc)
                return None
            if isinstance(data, dict) and key in data:
                return data
    return None


def given_source(role: str, path: Path) -> Source:
    """A system's (or the ground truth's) models from a folder given on the command line."""
    models, error = read_models(path)
    src = Source(role, path, "given", models, error)
    if path.is_dir():
        if role == "ours":
            src.report = _find_json(path, "report.json", "stages")
        elif role == "colmap":
            src.record = _find_json(path, RUN_RECORD, "timings")
            if not models and src.record and src.record.get("message"):
                src.error = f"{path}: the COLMAP run made no model ({src.record['message']})"
    return src


def _check_camera(camera, camera_file: Path, image_paths) -> None:
    """The known camera is for images of this size (read from the file headers), else InputError."""
    from PIL import Image as PILImage

    for path in image_paths:
        try:
            with PILImage.open(path) as im:
                w, h = im.size
        except Exception:  # an unreadable image is reported by the runs, not here
            continue
        if (w, h) != (camera.width, camera.height):
            raise InputError(f"{camera_file}: camera {camera.camera_id} is for {camera.width}x{camera.height} images, "
                             f"but {path.name} is {w}x{h}")


def run_ours(images_dir: Path, out: Path, camera_file: Path | None, options: CompareOptions) -> Source:
    """:func:`sfm.reconstruct.reconstruct` into ``out`` (its log in ``out/reconstruct.log``)."""
    from sfm.reconstruct import ReconstructOptions, reconstruct

    import pycolmap

    src = Source("ours", out, "run")
    prepare_output_folder(out)
    handler = logging.FileHandler(out / "reconstruct.log", mode="w", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.setLevel(logging.DEBUG)
    log.addHandler(handler)
    try:
        log.info("ours: sfm reconstruct %s -> %s ...", images_dir, out)
        result = reconstruct(images_dir, out, camera_file,
                             ReconstructOptions(workers=options.workers, seed=options.seed, progress=options.progress))
    except InputError as exc:
        src.error = f"our reconstruction did not run: {exc}"
        return src
    finally:
        log.removeHandler(handler)
        handler.close()
    src.report = result.report
    src.models = [(Path(p), pycolmap.Reconstruction(str(p))) for p in result.files.get("models", [])]
    if not src.models:
        reasons = result.report.get("not_oriented", {})
        first = next(iter(reasons.items()), None)
        src.error = (f"our reconstruction made no model ({len(reasons)} image(s) not oriented"
                     + (f"; {first[0]}: {first[1]}" if first else "") + f"; see {out / 'report.json'})")
    return src


def run_colmap(images_dir: Path, out: Path, camera, names: list[str], options: CompareOptions) -> Source:
    """The COLMAP reference (:func:`sfm.colmap_reference.colmap_reconstruct`) into ``out``."""
    import pycolmap

    run = colmap_reconstruct(images_dir, out, camera, options.colmap, names)
    # the models as written: the numbers are then those of sfm evaluate on these folders, to the last bit
    models = [(d, pycolmap.Reconstruction(str(d))) for d in run.model_dirs]
    src = Source("colmap", out, "run", models, None, record=run.record())
    if not run.success:
        src.error = f"no model: {run.message} (see {out / 'colmap.log'})"
    return src


# ---------------------------------------------------------------------------------------- statistics


def observation_residuals(rec) -> dict:
    """Reprojection residuals of every observation of a ``pycolmap.Reconstruction``.

    Returns a dict of arrays: ``residual_px`` (N,) (distance between the observed and the
    projected pixel), ``image_id`` (N,), ``point3D_id`` (N,).
    """
    res, img, pid = [], [], []
    ids = sorted(rec.point3D_ids())
    if not ids:
        return {"residual_px": np.zeros(0), "image_id": np.zeros(0, np.int64), "point3D_id": np.zeros(0, np.int64)}
    lookup = {p: k for k, p in enumerate(ids)}
    xyz = np.array([rec.points3D[p].xyz for p in ids], dtype=np.float64)
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.images[image_id]
        obs = image.get_observation_points2D()
        if len(obs) == 0:
            continue
        xy = np.array([o.xy for o in obs], dtype=np.float64)
        p3 = np.array([o.point3D_id for o in obs], dtype=np.int64)
        M = image.cam_from_world().matrix()
        x_cam = xyz[[lookup[int(p)] for p in p3]] @ M[:, :3].T + M[:, 3]
        proj = np.asarray(rec.cameras[image.camera_id].img_from_cam(x_cam, check_cheirality=False), dtype=np.float64)
        res.append(np.linalg.norm(proj - xy, axis=1))  # both in COLMAP's pixel convention: the shift cancels
        img.append(np.full(len(obs), image_id, np.int64))
        pid.append(p3)
    return {"residual_px": np.concatenate(res), "image_id": np.concatenate(img), "point3D_id": np.concatenate(pid)}


def model_statistics(rec, folder_names: set[str]) -> tuple[dict, dict]:
    """Counts, track lengths, reprojection errors and per-image numbers of a model.

    Returns the JSON-ready statistics and the raw arrays (``residual_px``, ``track_length``).
    """
    obs = observation_residuals(rec)
    r = obs["residual_px"]
    tracks = np.array([rec.points3D[p].track.length() for p in rec.point3D_ids()], dtype=np.int64)
    names = {i: rec.images[i].name for i in rec.reg_image_ids()}
    n_obs, n_pts, n_img = len(r), int(rec.num_points3D()), len(names)
    redundancy = 2 * n_obs - 3 * n_pts - 6 * n_img + 7
    per_image = {}
    for image_id, name in sorted(names.items(), key=lambda kv: kv[1]):
        sel = r[obs["image_id"] == image_id]
        per_image[name] = {"observations": int(len(sel)),
                           "reproj_rms_px": float(np.sqrt(np.mean(sel ** 2))) if len(sel) else None}
    stats = {
        "registered": n_img,
        "registered_of_folder": len(set(names.values()) & folder_names),
        "points3D": n_pts,
        "observations": n_obs,
        "track_length": {"mean": float(tracks.mean()) if len(tracks) else None,
                         "median": float(np.median(tracks)) if len(tracks) else None,
                         "max": int(tracks.max()) if len(tracks) else None},
        "reprojection": {"mean_px": float(rec.compute_mean_reprojection_error()) if n_pts else None,
                         "per_observation_mean_px": float(r.mean()) if n_obs else None,
                         "median_px": float(np.median(r)) if n_obs else None,
                         "rms_px": float(np.sqrt(np.mean(r ** 2))) if n_obs else None,
                         "max_px": float(r.max()) if n_obs else None},
        "sigma0_residuals": float(np.sqrt(np.sum(r ** 2) / redundancy)) if redundancy > 0 else None,
        "redundancy": int(redundancy),
        "per_image": per_image,
    }
    return stats, {"residual_px": r, "track_length": tracks}


def _histograms(systems: dict, arrays: dict, bins: int) -> None:
    """Histograms on common bins for the systems that have a model (values beyond the last edge in the last bin)."""
    have = [s for s in SYSTEMS if s in arrays]
    res = [arrays[s]["residual_px"] for s in have if len(arrays[s]["residual_px"])]
    if res:
        hi = max(float(np.percentile(r, 99.5)) for r in res)
        hi = hi if hi > 0 else 1.0
        edges = np.linspace(0.0, hi, bins + 1)
    tl = [arrays[s]["track_length"] for s in have if len(arrays[s]["track_length"])]
    values = np.arange(2, max(int(t.max()) for t in tl) + 1) if tl else np.zeros(0, np.int64)
    for s in have:
        r, t = arrays[s]["residual_px"], arrays[s]["track_length"]
        if res:
            counts = np.histogram(np.clip(r, 0.0, edges[-1]), edges)[0]
            systems[s]["reprojection"]["histogram"] = {"edges": edges.tolist(), "counts": counts.tolist(),
                                                       "last_bin_includes_larger": True}
        systems[s]["track_length"]["histogram"] = {"values": values.tolist(),
                                                   "counts": [int((t == v).sum()) for v in values]}


def _engine_entry(report: dict, names: list[str]) -> tuple[dict | None, dict]:
    """sigma_0 and per-image pose standard deviations from ours' report.json for the model of these images."""
    models = report.get("stages", {}).get("final_adjustment", {}).get("models", [])
    match = next((m for m in models if sorted(m.get("images", [])) == sorted(names)), None)
    if match is None:
        match = next((m for m in models if set(names) <= set(m.get("images", []))), None)
    if match is None:
        return None, {}
    per_image = {}
    for name, entry in zip(match.get("images", []), match.get("per_image", {}).values()):
        std = entry.get("pose_std")
        item = {}
        if std:
            item["pose_std_rot_deg"] = float(np.linalg.norm(std["rotation_deg"]))
            item["pose_std_t"] = float(np.linalg.norm(std["translation"]))
        if "center_cov" in entry:
            item["center_cov"] = np.asarray(entry["center_cov"], dtype=np.float64).reshape(3, 3).tolist()
        per_image[name] = item
    engine = {k: match.get(k) for k in ("sigma0", "rms_px", "gauge", "outliers_removed", "iterations")}
    engine["point_std_median"] = match.get("point_std_median")
    return engine, per_image


def _timings(src: Source) -> dict | None:
    if src.role == "ours" and src.report:
        stages = {k: v.get("seconds") for k, v in src.report.get("stages", {}).items() if isinstance(v, dict)}
        return {"stages": stages, "total": src.report.get("seconds")}
    if src.role == "colmap" and src.record:
        t = dict(src.record.get("timings", {}))
        total = t.pop("total", None)
        return {"stages": t, "total": total}
    return None


# ---------------------------------------------------------------------------------------- alignment


def _sim_json(scale: float, R: np.ndarray, t: np.ndarray) -> dict:
    from sfm.geometry.rigid import rotation_to_quaternion

    return {"scale": float(scale), "rotation_wxyz": rotation_to_quaternion(R).tolist(), "translation": np.asarray(t).tolist()}


def alignment_check(model, reference, sim: Similarity, names: list[str], with_errors: bool, log_path: Path | None) -> dict:
    """Our similarity against ``pycolmap.align_reconstructions_via_proj_centers`` (and, with
    ``with_errors``, the per-image errors of ``pycolmap.compare_reconstructions``).

    The inlier threshold given to pycolmap is three robust standard deviations of the centre
    residuals of our alignment (at least 1e-6 of the reference centres' spread), in
    reference units. The disagreement: pycolmap's scale over ours, the angle between the two
    rotations, and the RMS distance between the model's centres mapped by each.
    """
    import pycolmap

    mp, rp = poses_of(model), poses_of(reference)
    src = np.array([mp[k].center for k in names])
    dst = np.array([rp[k].center for k in names])
    resid = np.linalg.norm(sim.apply(src) - dst, axis=1)
    spread = float(np.linalg.norm(dst - dst.mean(axis=0), axis=1).mean())
    thr = max(3.0 * 1.4826 * float(np.median(resid)), 1e-6 * spread)
    out: dict = {"threshold": thr, "ours": _sim_json(sim.scale, sim.rotation, sim.translation), "pycolmap": None}
    with output_to(log_path):
        theirs = pycolmap.align_reconstructions_via_proj_centers(model, reference, max_proj_center_error=thr)
        compared = (pycolmap.compare_reconstructions(model, reference, alignment_error="proj_center",
                                                     max_proj_center_error=thr) if with_errors else None)
    if theirs is None:
        out["message"] = f"pycolmap.align_reconstructions_via_proj_centers found no alignment at {thr:.3g}"
    else:
        R2 = np.asarray(theirs.rotation.matrix(), dtype=np.float64)
        t2 = np.asarray(theirs.translation, dtype=np.float64)
        mapped = float(theirs.scale) * src @ R2.T + t2
        d = np.linalg.norm(mapped - sim.apply(src), axis=1)
        out["pycolmap"] = _sim_json(theirs.scale, R2, t2)
        out.update({"scale_ratio": float(theirs.scale) / sim.scale,
                    "rotation_diff_deg": float(rotation_angle_deg(R2, sim.rotation)),
                    "centre_rms_diff": float(np.sqrt(np.mean(d ** 2))), "centre_max_diff": float(d.max()),
                    "centre_rms_diff_rel": float(np.sqrt(np.mean(d ** 2)) / spread) if spread > 0 else None})
    if with_errors:
        if compared is None:
            out["errors"] = None
            out.setdefault("message", f"pycolmap.compare_reconstructions found no alignment at {thr:.3g}")
        else:
            per = {e.image_name: {"pos_err": float(e.proj_center_error), "rot_err_deg": float(e.rotation_error_deg)}
                   for e in compared["errors"]}
            pos = np.array([v["pos_err"] for v in per.values()])
            rot = np.array([v["rot_err_deg"] for v in per.values()])
            out["errors"] = {"common": len(per), "pos_err_median": float(np.median(pos)) if len(pos) else None,
                             "rot_err_median_deg": float(np.median(rot)) if len(rot) else None,
                             "per_image": dict(sorted(per.items()))}
            # our error formulas (those of sfm.evaluation.evaluate_poses) under pycolmap's alignment
            t = compared["rec2_from_rec1"]
            theirs_sim = Similarity(float(t.scale), np.asarray(t.rotation.matrix(), dtype=np.float64),
                                    np.asarray(t.translation, dtype=np.float64))
            dp, dr = [], []
            for name, e in per.items():
                if name in mp and name in rp:
                    dp.append(abs(float(np.linalg.norm(theirs_sim.apply(mp[name].center[None])[0] - rp[name].center)) - e["pos_err"]))
                    dr.append(abs(float(rotation_angle_deg(theirs_sim.transform_pose(mp[name]).rotation, rp[name].rotation))
                                  - e["rot_err_deg"]))
            d2 = np.linalg.norm(theirs_sim.apply(src) - sim.apply(src), axis=1)
            out["formula_check"] = {"max_abs_diff_pos": float(max(dp)) if dp else None,
                                    "max_abs_diff_rot_deg": float(max(dr)) if dr else None,
                                    # the errors under the two alignments differ by at most these
                                    "rotation_diff_deg": float(rotation_angle_deg(theirs_sim.rotation, sim.rotation)),
                                    "centre_max_diff": float(d2.max())}
    return out


def _compare_errors(ours_eval: dict, check: dict) -> None:
    """Largest per-image difference between our errors and pycolmap's, into ``check``."""
    errs = (check.get("errors") or {}).get("per_image", {})
    common = [k for k in ours_eval["per_image"] if k in errs]
    if common:
        check["max_abs_diff_pos"] = float(max(abs(ours_eval["per_image"][k]["pos_err"] - errs[k]["pos_err"]) for k in common))
        check["max_abs_diff_rot_deg"] = float(max(abs(ours_eval["per_image"][k]["rot_err_deg"] - errs[k]["rot_err_deg"])
                                                  for k in common))


# ---------------------------------------------------------------------------------------- the comparison


def _system_entry(src: Source, folder_names: set[str]) -> tuple[dict, dict | None]:
    entry: dict = {"label": LABELS[src.role], "available": src.model is not None and src.model.num_reg_images() > 0,
                   "origin": src.origin, "path": str(src.model_dir or src.path) if (src.model_dir or src.path) else None,
                   "error": src.error, "models": len(src.models),
                   "registered_all": int(sum(m.num_reg_images() for _, m in src.models))}
    entry["timings"] = _timings(src)
    if src.role == "colmap" and src.record:
        entry["options"] = src.record.get("options")
    arrays = None
    if entry["available"]:
        stats, arrays = model_statistics(src.model, folder_names)
        entry.update(stats)
        if src.role == "ours" and src.report:
            engine, per = _engine_entry(src.report, list(stats["per_image"]))
            entry["engine"] = engine
            for name, extra in per.items():
                if name in entry["per_image"]:
                    entry["per_image"][name].update(extra)
    return entry, arrays


def _fmt(v, unit: str = "") -> str:
    if v is None:
        return "n/a"
    return f"{v:.3g}{unit}"


def _summary(data: dict) -> list[str]:
    """The sentences at the top of the report."""
    s, n = data["systems"], data["inputs"]["images"]
    lines = []
    reg = {k: (s[k]["registered_of_folder"] if s[k]["available"] else 0) for k in SYSTEMS}
    models = {k: s[k]["models"] for k in SYSTEMS}
    parts = [f"{LABELS[k]} {reg[k]}/{n}" + (f" (largest of {models[k]} models)" if models[k] > 1 else "") for k in SYSTEMS]
    if reg["ours"] == reg["colmap"]:
        lines.append(f"Both registered {reg['ours']} of the {n} images ({'; '.join(parts)}).")
    else:
        more = "ours" if reg["ours"] > reg["colmap"] else "colmap"
        lines.append(f"{LABELS[more]} registered more images: {', '.join(parts)}.")
    if data["gt"]["available"]:
        bits = []
        for k in SYSTEMS:
            ev = s[k].get("vs_gt")
            if ev:
                bits.append(f"{LABELS[k]} {_fmt(ev['pos_err_median'])} (max {_fmt(ev['pos_err_max'])}), "
                            f"rotation {_fmt(ev['rot_err_median_deg'])} deg")
        if bits:
            lines.append("Median camera-centre error against the ground truth (its units): " + "; ".join(bits) + ".")
        evs = {k: s[k].get("vs_gt") for k in SYSTEMS}
        if evs["ours"] and evs["colmap"] and evs["colmap"]["pos_err_median"] > 0:
            ratio = evs["ours"]["pos_err_median"] / evs["colmap"]["pos_err_median"]
            lines.append(f"Our median position error is {ratio:.2f} x COLMAP's.")
    ovc = data["ours_vs_colmap"]
    if ovc.get("available"):
        lines.append(f"Ours against COLMAP on {ovc['evaluation']['common']} common images: camera centres differ by "
                     f"{_fmt(ovc['pos_diff_median'])} median ({ovc['units']}), rotations by {_fmt(ovc['rot_diff_median_deg'])} deg.")
    if all(s[k]["available"] for k in SYSTEMS):
        lines.append(f"Points: ours {s['ours']['points3D']}, COLMAP {s['colmap']['points3D']}; mean reprojection error "
                     f"ours {_fmt(s['ours']['reprojection']['mean_px'])} px, COLMAP {_fmt(s['colmap']['reprojection']['mean_px'])} px.")
    t = {k: (s[k]["timings"] or {}).get("total") for k in SYSTEMS}
    if all(v is not None for v in t.values()):
        lines.append(f"Time: ours {t['ours']:.1f} s, COLMAP {t['colmap']:.1f} s.")
    if data["missing"]:
        lines.append(f"Missing: {len(data['missing'])} item(s), listed below.")
    return lines


def compare(images_dir: str | Path, out_dir: str | Path, camera_file: str | Path | None = None,
            gt_dir: str | Path | None = None, ours_dir: str | Path | None = None, colmap_dir: str | Path | None = None,
            options: CompareOptions | None = None) -> Comparison:
    """Compare our reconstruction of ``images_dir`` with COLMAP's (and the ground truth) into ``out_dir``.

    See the module docstring for what is run, what is written and how bad input is handled.
    Raises :class:`sfm.inputs.InputError` only when nothing can be compared.
    """
    options = CompareOptions() if options is None else options
    t0 = time.perf_counter()
    listing = list_images(images_dir)
    out = prepare_output_folder(out_dir)
    camera_path = Path(camera_file) if camera_file is not None else None
    camera = None
    if camera_path is not None:
        cams = read_known_cameras(camera_path)
        if len(cams) > 1:  # the COLMAP run shares one camera among all images
            raise InputError(f"{camera_path}: {len(cams)} cameras; sfm compare takes one camera shared by all "
                             f"images (sfm reconstruct takes several, by image size or --camera-list)")
        camera = cams[min(cams)]
        if ours_dir is None or colmap_dir is None:
            _check_camera(camera, camera_path, listing.images)
    log_path = out / "compare.log"
    log_path.write_text("")
    handler = logging.FileHandler(log_path, mode="a", encoding="utf-8")  # appends, like COLMAP's redirected log
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.setLevel(logging.DEBUG)
    log.addHandler(handler)
    try:
        return _compare(listing, out, camera_path, camera, gt_dir, ours_dir, colmap_dir, options, log_path, t0)
    finally:
        log.removeHandler(handler)
        handler.close()


def _compare(listing, out: Path, camera_path: Path | None, camera, gt_dir, ours_dir, colmap_dir,
             options: CompareOptions, log_path: Path, t0: float) -> Comparison:
    names = [p.name for p in listing.images]
    folder_names = set(names)
    ours = given_source("ours", Path(ours_dir)) if ours_dir is not None else run_ours(listing.folder, out / "ours", camera_path, options)
    colmap = (given_source("colmap", Path(colmap_dir)) if colmap_dir is not None
              else run_colmap(listing.folder, out / "colmap", camera, names, options))
    gt = given_source("gt", Path(gt_dir)) if gt_dir is not None else None

    missing: list[str] = []
    notes: list[str] = []
    systems, arrays = {}, {}
    for src in (ours, colmap):
        entry, arr = _system_entry(src, folder_names)
        systems[src.role] = entry
        if arr is not None:
            arrays[src.role] = arr
        if src.error:
            missing.append(f"{LABELS[src.role]}: {src.error}")
        if entry["available"] and entry["registered_of_folder"] == 0:
            missing.append(f"{LABELS[src.role]}: the model {entry['path']} has no image of {listing.folder}")
        if entry["available"] and entry["timings"] is None:
            what = "report.json of sfm reconstruct" if src.role == "ours" else f"{RUN_RECORD} of a colmap_reconstruct run"
            notes.append(f"{LABELS[src.role]}: no timings ({entry['path']} has no {what} beside it)")
    _histograms(systems, arrays, options.residual_bins)

    gt_entry: dict = {"available": False, "path": str(gt_dir) if gt_dir is not None else None, "error": None}
    if gt is not None:
        if gt.error:
            gt_entry["error"] = gt.error
        else:
            gt_names = set(poses_of(gt.model))
            gt_entry.update(available=True, images=len(gt_names), common_with_folder=len(gt_names & folder_names),
                            path=str(gt.model_dir), image_names=sorted(gt_names))
            if not gt_names & folder_names:
                gt_entry["error"] = f"{gt.model_dir}: the ground truth has no image in common with {listing.folder}"
        if gt_entry["error"]:
            missing.append(f"ground truth: {gt_entry['error']}")

    # each system against the ground truth: the numbers of sfm evaluate
    sims_to_gt: dict[str, Similarity] = {}
    if gt_entry["available"]:
        for k, src in (("ours", ours), ("colmap", colmap)):
            if not systems[k]["available"]:
                continue
            try:
                ev = evaluate_reconstruction(src.model, gt.model, options.seed)
            except ValueError as exc:
                systems[k]["vs_gt"] = None
                systems[k]["vs_gt_error"] = f"{src.model_dir}: {exc}"
                missing.append(f"{LABELS[k]} against the ground truth: {src.model_dir}: {exc}")
                continue
            systems[k]["vs_gt"] = ev
            sim, common, _ = align_poses(poses_of(src.model), poses_of(gt.model), options.seed)
            sims_to_gt[k] = sim
            check = alignment_check(src.model, gt.model, sim, common, True, log_path)
            _compare_errors(ev, check)
            systems[k]["vs_gt_check"] = check

    # ours against COLMAP
    ovc: dict = {"available": False, "error": None}
    if systems["ours"]["available"] and systems["colmap"]["available"]:
        try:
            ev = evaluate_reconstruction(ours.model, colmap.model, options.seed)
        except ValueError as exc:
            ovc["error"] = f"{ours.model_dir}: {exc} (COLMAP's model {colmap.model_dir})"
            missing.append(f"ours against COLMAP: {ovc['error']}")
        else:
            sim, common, _ = align_poses(poses_of(ours.model), poses_of(colmap.model), options.seed)
            scale = sims_to_gt["colmap"].scale if "colmap" in sims_to_gt else None
            f = scale if scale is not None else 1.0
            per = {k: {"pos_diff": v["pos_err"] * f, "rot_diff_deg": v["rot_err_deg"]} for k, v in ev["per_image"].items()}
            ovc.update(available=True, evaluation=ev, to_gt_scale=scale,
                       units="ground-truth units" if scale is not None else "COLMAP model units",
                       pos_diff_median=ev["pos_err_median"] * f, pos_diff_max=ev["pos_err_max"] * f,
                       rot_diff_median_deg=ev["rot_err_median_deg"], rot_diff_max_deg=ev["rot_err_max_deg"],
                       per_image=per, check=alignment_check(ours.model, colmap.model, sim, common, False, log_path),
                       sim=sim)
    else:
        ovc["error"] = "needs both models"

    # uncertainty of ours
    per_ours = systems["ours"].get("per_image", {})
    has_cov = bool(per_ours) and all("center_cov" in v for v in per_ours.values())
    if has_cov:
        ellipses = {"available": True, "reason": "camera-centre covariances from report.json (per_image center_cov)"}
    elif systems["ours"]["available"]:
        have_std = any("pose_std_t" in v for v in per_ours.values())
        ellipses = {"available": False, "reason": (
            "ours: no covariance ellipses; report.json holds per image only the standard deviations of the pose "
            "increments (dw, dt) and the median point standard deviation, not the 3x3 covariance of each camera "
            "centre or point" if have_std else "ours: no covariances (no report.json of sfm reconstruct with the model)")}
        notes.append(ellipses["reason"])
    else:
        ellipses = {"available": False, "reason": "ours: no model"}

    data = {
        "format": FORMAT,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "versions": _versions(),
        "inputs": {"images_dir": str(listing.folder), "images": len(names), "image_names": names,
                   "camera": str(camera_path) if camera_path else None, "gt": str(gt_dir) if gt_dir is not None else None,
                   "ours": str(ours_dir) if ours_dir is not None else None,
                   "colmap": str(colmap_dir) if colmap_dir is not None else None, "out_dir": str(out)},
        "complete": not missing, "missing": missing, "notes": notes,
        "systems": systems, "gt": gt_entry, "ours_vs_colmap": {k: v for k, v in ovc.items() if k != "sim"},
        "ellipses": ellipses,
    }
    data["summary"] = _summary(data)

    from sfm.report import write_reports

    scene = {"ours": ours, "colmap": colmap, "gt": gt, "sims_to_gt": sims_to_gt, "ours_to_colmap": ovc.get("sim")}
    files = write_reports(out, data, scene, options)
    data["seconds"] = round(time.perf_counter() - t0, 3)
    write_report(out / "comparison.json", data)
    files["comparison"] = out / "comparison.json"
    log.info("compare: report in %s (%s)", files["html"], "complete" if data["complete"] else
             f"{len(missing)} item(s) missing")
    return Comparison(data, files)


def _versions() -> dict:
    import pycolmap

    return {"python": platform.python_version(), "numpy": np.__version__, "pycolmap": pycolmap.__version__}
