"""The figures of the comparison report (matplotlib, Agg canvas, no global pyplot state).

Each function returns PNG bytes, or None when there is nothing to draw:

- :func:`top_view`: both systems' camera paths and points (and the ground truth's cameras) in
  one frame, seen from above: "up" is minus the mean of the reference cameras' y axes (image
  rows point down), the horizontal axes the main direction of the camera centres and its normal.
- :func:`error_bars`: per-image camera-centre and rotation errors against the ground truth
  (without it: the differences between ours and COLMAP).
- :func:`residual_histogram`, :func:`track_length_histogram`: fractions of observations and
  of points, on the common bins of comparison.json.
"""

from __future__ import annotations

import io

import numpy as np

from sfm.evaluation import Similarity, poses_of

COLORS = {"ours": "#1f77b4", "colmap": "#ff7f0e", "gt": "#222222"}
LABELS = {"ours": "ours", "colmap": "COLMAP", "gt": "ground truth"}
DPI = 100


def _figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    return buf.getvalue()


def compose(first: Similarity, then: Similarity) -> Similarity:
    """``then * first``: a point mapped by ``first``, then by ``then``."""
    return Similarity(then.scale * first.scale, then.rotation @ first.rotation,
                      then.scale * then.rotation @ first.translation + then.translation)


def _identity() -> Similarity:
    return Similarity(1.0, np.eye(3), np.zeros(3))


def frame_transforms(scene: dict) -> tuple[str, dict[str, Similarity]]:
    """The frame of the top view and each system's similarity into it."""
    ours, colmap, gt = scene["ours"], scene["colmap"], scene["gt"]
    to_gt, o2c = scene["sims_to_gt"], scene["ours_to_colmap"]
    if to_gt:
        sims = dict(to_gt)
        if "ours" not in sims and o2c is not None and "colmap" in sims:
            sims["ours"] = compose(o2c, sims["colmap"])
        return "gt", sims
    if colmap.model is not None and colmap.model.num_reg_images() > 0:
        sims = {"colmap": _identity()}
        if o2c is not None:
            sims["ours"] = o2c
        return "colmap", sims
    if ours.model is not None and ours.model.num_reg_images() > 0:
        return "ours", {"ours": _identity()}
    return "none", {}


def _axes_of(ref_poses: dict) -> np.ndarray:
    """(2, 3) horizontal axes of the top view from the reference cameras."""
    R = np.array([p.rotation for p in ref_poses.values()])
    C = np.array([p.center for p in ref_poses.values()])
    up = -R[:, 1, :].mean(axis=0)
    if np.linalg.norm(up) < 0.3:  # cameras of every orientation: the centres' flattest direction
        up = np.linalg.svd(C - C.mean(axis=0))[2][-1] if len(C) >= 3 else np.array([0.0, 0.0, 1.0])
    up = up / np.linalg.norm(up)
    flat = (C - C.mean(axis=0)) - np.outer((C - C.mean(axis=0)) @ up, up)
    e1 = np.linalg.svd(flat)[2][0] if len(C) >= 2 and np.linalg.norm(flat) > 0 else None
    if e1 is None or abs(e1 @ up) > 0.9:
        e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 = e1 - (e1 @ up) * up
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1)])


def _nice(x: float) -> float:
    """The largest of 1, 2, 5 x 10^n not above ``x`` (at least 1e-12)."""
    if not x > 0 or not np.isfinite(x):
        return 1.0
    e = 10.0 ** np.floor(np.log10(x))
    return float(max(m for m in (1.0, 2.0, 5.0) if m * e <= x * (1 + 1e-12)) * e)


def top_view(scene: dict, data: dict, max_points: int, seed: int) -> bytes | None:
    """Top view of both systems in the reference frame: points and paths, and the camera offsets magnified."""
    frame, sims = frame_transforms(scene)
    if frame == "none":
        return None
    ref = scene["gt"] if frame == "gt" else scene[frame]
    ref_poses = poses_of(ref.model)
    E = _axes_of(ref_poses)
    rng = np.random.default_rng(seed)
    centres: dict[str, dict[str, np.ndarray]] = {}
    points: dict[str, np.ndarray] = {}
    for k in ("ours", "colmap"):
        src = scene[k]
        if k not in sims or src.model is None:
            continue
        poses = poses_of(src.model)
        centres[k] = {n: sims[k].apply(poses[n].center[None])[0] @ E.T for n in sorted(poses)}
        xyz = np.array([p.xyz for p in src.model.points3D.values()], dtype=np.float64).reshape(-1, 3)
        if max_points and len(xyz) > max_points:
            xyz = xyz[np.sort(rng.choice(len(xyz), max_points, replace=False))]
        points[k] = sims[k].apply(xyz) @ E.T if len(xyz) else np.zeros((0, 2))
    ref_key = "gt" if frame == "gt" else frame
    ref_centres = {n: p.center @ E.T for n, p in sorted(ref_poses.items())}
    offsets = {k: {n: c - ref_centres[n] for n, c in cs.items() if n in ref_centres} for k, cs in centres.items() if k != ref_key}
    two = any(len(v) for v in offsets.values())
    fig = _figure(13 if two else 10, 6.5)
    ax = fig.add_subplot(1, 2, 1) if two else fig.add_subplot(1, 1, 1)
    for k in sorted(points, key=lambda k: -len(points[k])):  # the denser cloud below
        p2 = points[k]
        ax.scatter(p2[:, 0], p2[:, 1], s=1.5, color=COLORS[k], alpha=0.3, linewidths=0, rasterized=True)
    for k, cs in centres.items():
        c = np.array(list(cs.values()))
        ax.plot(c[:, 0], c[:, 1], "-o", color=COLORS[k], ms=4, lw=1.2,
                label=f"{LABELS[k]}: {len(cs)} cameras, {len(points[k])} points shown")
    if frame == "gt":
        c = np.array(list(ref_centres.values()))
        ax.plot(c[:, 0], c[:, 1], "x--", color=COLORS["gt"], ms=7, lw=0.8, label=f"ground truth: {len(c)} cameras")
    cams = np.vstack([np.array(list(cs.values())) for cs in centres.values()] + [np.array(list(ref_centres.values()))])
    lo, hi = cams.min(axis=0), cams.max(axis=0)
    allp = np.vstack(list(points.values())) if points else np.zeros((0, 2))
    if len(allp):
        lo = np.minimum(lo, np.percentile(allp, 2, axis=0))
        hi = np.maximum(hi, np.percentile(allp, 98, axis=0))
    pad = 0.05 * max(float(np.max(hi - lo)), 1e-9)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal", adjustable="box")
    unit = {"gt": "ground-truth units", "colmap": "COLMAP model units", "ours": "our model units"}[frame]
    ax.set_xlabel(f"main direction of the cameras ({unit})")
    ax.set_ylabel(f"across ({unit})")
    ax.set_title(f"Top view, frame of {LABELS[frame]} (points: 2nd-98th percentile)", fontsize=10)
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    if two:
        _offsets_panel(fig.add_subplot(1, 2, 2), scene, data, sims, E, ref_centres, offsets, ref_key, unit)
    fig.tight_layout()
    return _png(fig)


def _offsets_panel(ax, scene, data, sims, E, ref_centres, offsets, ref_key, unit) -> None:
    """The reference camera path with each system's camera offsets (and our ellipses) magnified by one factor."""
    from matplotlib.patches import Ellipse

    c = np.array(list(ref_centres.values()))
    extent = float(np.max(np.ptp(c, axis=0))) if len(c) > 1 else 1.0
    largest = max((float(np.linalg.norm(d)) for v in offsets.values() for d in v.values()), default=0.0)
    ell = _centre_ellipses(scene, data, sims, E) if data["ellipses"]["available"] and ref_key != "ours" else []
    largest = max([largest] + [float(s.max()) for _, s, _ in ell])
    k = _nice(0.12 * extent / largest) if largest > 0 else 1.0
    ax.plot(c[:, 0], c[:, 1], "x--", color=COLORS.get(ref_key, "#222"), ms=7, lw=0.8,
            label=f"{LABELS[ref_key]} cameras (reference)")
    for sysk, v in offsets.items():
        names = sorted(v)
        base = np.array([ref_centres[n] for n in names])
        tip = base + k * np.array([v[n] for n in names])
        for b, t in zip(base, tip):
            ax.plot([b[0], t[0]], [b[1], t[1]], "-", color=COLORS[sysk], lw=1.2)
        ax.plot(tip[:, 0], tip[:, 1], "o", color=COLORS[sysk], ms=4, label=f"{LABELS[sysk]} camera offsets x {k:g}")
    for name, s, V in ell:
        if name not in ref_centres or name not in offsets.get("ours", {}):
            continue
        centre = ref_centres[name] + k * offsets["ours"][name]
        angle = np.degrees(np.arctan2(V[1, 1], V[0, 1]))
        ax.add_patch(Ellipse(centre, 2 * k * s[1], 2 * k * s[0], angle=angle, fill=False, color="#2ca02c", lw=1.0))
    if ell:
        ax.plot([], [], color="#2ca02c", lw=1.0, label=f"ours: 1-sigma centre ellipses x {k:g}")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"main direction ({unit})")
    ax.set_title(f"Camera offsets from {LABELS[ref_key]}, magnified {k:g} x", fontsize=10)
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)


def _centre_ellipses(scene, data, sims, E) -> list:
    """(name, semi-axes (2,), axes (2, 2)) of our camera centres' covariances in the top view (report.json)."""
    if "ours" not in sims:
        return []
    sim = sims["ours"]
    out = []
    for name, entry in data["systems"]["ours"].get("per_image", {}).items():
        if "center_cov" not in entry:
            continue
        C = sim.scale ** 2 * sim.rotation @ np.asarray(entry["center_cov"], dtype=np.float64) @ sim.rotation.T
        w, V = np.linalg.eigh(E @ C @ E.T)
        out.append((name, np.sqrt(np.clip(w, 0, None)), V))
    return out


def _bars(ax, names: list[str], series: dict[str, dict], title: str, ylabel: str) -> None:
    x = np.arange(len(names))
    width = 0.8 / max(len(series), 1)
    for j, (k, values) in enumerate(series.items()):
        v = np.array([values.get(n, np.nan) if values.get(n) is not None else np.nan for n in names], dtype=float)
        pos = x - 0.4 + width * (j + 0.5)
        ax.bar(pos, np.nan_to_num(v), width, color=COLORS.get(k, "#2ca02c"), label=LABELS.get(k, k))
        miss = ~np.isfinite(v)
        if miss.any():
            ax.plot(pos[miss], np.zeros(miss.sum()), "x", color="#d62728", ms=6)
    ax.set_title(title, fontsize=10)
    ax.set_ylabel(ylabel)
    step = max(1, len(names) // 30)
    ax.set_xticks(x[::step])
    ax.set_xticklabels(names[::step], rotation=60, ha="right", fontsize=7)
    ax.grid(True, axis="y", lw=0.3)
    ax.legend(fontsize=8)


def error_bars(data: dict) -> bytes | None:
    """Per-image errors against the ground truth, or ours-COLMAP differences without one."""
    s = data["systems"]
    vs = {k: s[k].get("vs_gt") for k in ("ours", "colmap") if s[k].get("vs_gt")}
    if vs:
        # the ground truth's images that either system registered or that are in the folder
        known = set().union(*(v["per_image"] for v in vs.values())) | set(data["inputs"]["image_names"])
        names = sorted(set(data["gt"].get("image_names", [])) & known)
        pos = {k: {n: e["pos_err"] for n, e in v["per_image"].items()} for k, v in vs.items()}
        rot = {k: {n: e["rot_err_deg"] for n, e in v["per_image"].items()} for k, v in vs.items()}
        titles = ("Camera-centre error against the ground truth", "Rotation error against the ground truth")
        missing = " (x: not registered)"
        ylabels = ("ground-truth units", "degrees")
    elif data["ours_vs_colmap"].get("available"):
        per = data["ours_vs_colmap"]["per_image"]
        names = sorted(set(per) | set(data["inputs"]["image_names"]))
        pos = {"ours - COLMAP": {n: e["pos_diff"] for n, e in per.items()}}
        rot = {"ours - COLMAP": {n: e["rot_diff_deg"] for n, e in per.items()}}
        titles = ("Camera-centre difference, ours aligned to COLMAP", "Rotation difference, ours aligned to COLMAP")
        missing = " (x: not in both models)"
        ylabels = (data["ours_vs_colmap"]["units"], "degrees")
    else:
        return None
    fig = _figure(10, 6.5)
    for i, (series, title, ylabel) in enumerate(zip((pos, rot), titles, ylabels)):
        _bars(fig.add_subplot(2, 1, i + 1), names, series, title + missing, ylabel)
    fig.tight_layout()
    return _png(fig)


def residual_histogram(data: dict) -> bytes | None:
    """Fractions of observations per reprojection-error bin, both systems on common bins."""
    hists = {k: data["systems"][k]["reprojection"]["histogram"] for k in ("ours", "colmap")
             if data["systems"][k].get("available") and "histogram" in data["systems"][k].get("reprojection", {})}
    if not hists:
        return None
    fig = _figure(10, 4)
    ax = fig.add_subplot(1, 1, 1)
    for k, h in hists.items():
        counts = np.asarray(h["counts"], dtype=float)
        frac = counts / max(counts.sum(), 1.0)
        ax.stairs(frac, h["edges"], color=COLORS[k], lw=1.5,
                  label=f"{LABELS[k]} ({int(counts.sum())} observations, median "
                        f"{data['systems'][k]['reprojection']['median_px']:.3g} px)")
    ax.set_xlabel("reprojection error, pixels (the last bin holds everything larger)")
    ax.set_ylabel("fraction of observations")
    ax.set_title("Reprojection errors of the delivered models")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8)
    return _png(fig)


def track_length_histogram(data: dict) -> bytes | None:
    """Fractions of points per track length (images observing the point), both systems."""
    hists = {k: data["systems"][k]["track_length"]["histogram"] for k in ("ours", "colmap")
             if data["systems"][k].get("available") and "histogram" in data["systems"][k].get("track_length", {})}
    if not hists or not any(h["values"] for h in hists.values()):
        return None
    values = next(iter(hists.values()))["values"]
    fig = _figure(10, 4)
    ax = fig.add_subplot(1, 1, 1)
    x = np.asarray(values, dtype=float)
    width = 0.8 / len(hists)
    for j, (k, h) in enumerate(hists.items()):
        counts = np.asarray(h["counts"], dtype=float)
        ax.bar(x - 0.4 + width * (j + 0.5), counts / max(counts.sum(), 1.0), width, color=COLORS[k],
               label=f"{LABELS[k]} ({int(counts.sum())} points, mean {data['systems'][k]['track_length']['mean']:.3g})")
    ax.set_xlabel("track length (images per point)")
    ax.set_ylabel("fraction of points")
    ax.set_title("Track lengths")
    ax.set_xticks(x if len(x) <= 30 else x[:: max(1, len(x) // 30)])
    ax.grid(True, axis="y", lw=0.3)
    ax.legend(fontsize=8)
    return _png(fig)
