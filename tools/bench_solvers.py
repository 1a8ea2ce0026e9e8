"""Accuracy statistics of the minimal solver, RANSAC and GRIC on seeded synthetic problems.

Usage::

    python tools/bench_solvers.py

Prints one JSON line per measurement (the same problems the tests draw, with more detail):

- ``five_point``: per kind of minimal problem (``sfm.synthetic.random_minimal_problem``), the
  fraction of problems whose true essential matrix is among the returned ones to 1e-6 (up to
  sign and scale), the mean number of real roots and the time per problem;
- ``ransac_50pct``: 20 pairs with 50 % outliers and 1 px noise, rotation and translation errors;
- ``gric``: for 200 planar, 200 rotation-only and 200 general scenes (300 points, 1 px noise,
  20 % outliers, 3 px threshold) the fraction of each decision.
"""

from __future__ import annotations

import json
import time

import numpy as np

from sfm.estimators.five_point import five_point
from sfm.geometry.essential import essential_from_pose
from sfm.geometry.rigid import angle_between_deg, rotation_angle_deg
from sfm.geometry.two_view import TwoViewOptions, estimate_two_view
from sfm.synthetic import MINIMAL_KINDS, make_pair, random_minimal_problem


def five_point_rates(count: int = 1000) -> list[dict]:
    rows = []
    cases = [(k, None) for k in MINIMAL_KINDS] + [("small_baseline", 1e-2), ("small_baseline", 3e-3)]
    for kind, frac in cases:
        kw = {} if frac is None else {"baseline_fraction": frac}
        x1, x2, E = [], [], []
        for s in range(count):
            a, b, pose = random_minimal_problem(np.random.default_rng(s), 5, kind, **kw)
            e = essential_from_pose(pose)
            x1.append(a), x2.append(b), E.append(e / np.linalg.norm(e))
        x1, x2, E_true = np.array(x1), np.array(x2), np.array(E)
        t0 = time.perf_counter()
        Es, problem = five_point(x1, x2)
        seconds = time.perf_counter() - t0
        err = np.full(count, np.inf)
        d = np.minimum(np.linalg.norm(Es - E_true[problem], axis=(1, 2)), np.linalg.norm(Es + E_true[problem], axis=(1, 2)))
        np.minimum.at(err, problem, d)
        rows.append({"bench": "five_point", "kind": kind, "baseline_fraction": frac if kind == "small_baseline" else None,
                     "problems": count, "recovered_1e-6": round(float((err < 1e-6).mean()), 4),
                     "roots_mean": round(len(Es) / count, 3), "us_per_problem": round(1e6 * seconds / count, 1)})
    return rows


def ransac_half_outliers(pairs: int = 20) -> dict:
    rot, trans, ok = [], [], 0
    for seed in range(pairs):
        pair = make_pair("general", 400, noise_px=1.0, outlier_fraction=0.5, rng=seed)
        res = estimate_two_view(pair.x1, pair.x2, pair.camera, pair.camera, TwoViewOptions(max_error_px=3.0),
                                np.random.default_rng(seed))
        ok += res.success and res.decision == "essential"
        rot.append(rotation_angle_deg(res.essential_pose.rotation, pair.cam2_from_cam1.rotation))
        trans.append(angle_between_deg(res.essential_pose.translation, pair.cam2_from_cam1.translation))
    return {"bench": "ransac_50pct", "pairs": pairs, "success": ok, "rot_err_median_deg": round(float(np.median(rot)), 4),
            "rot_err_max_deg": round(float(np.max(rot)), 4), "trans_err_median_deg": round(float(np.median(trans)), 4),
            "trans_err_max_deg": round(float(np.max(trans)), 4)}


def gric_rates(scenes: int = 200) -> list[dict]:
    rows = []
    for kind in ("planar", "rotation", "general"):
        counts: dict[str, int] = {}
        for seed in range(scenes):
            pair = make_pair(kind, 300, noise_px=1.0, outlier_fraction=0.2, rng=1000 + seed)
            res = estimate_two_view(pair.x1, pair.x2, pair.camera, pair.camera, TwoViewOptions(max_error_px=3.0),
                                    np.random.default_rng(seed))
            counts[res.decision] = counts.get(res.decision, 0) + 1
        rows.append({"bench": "gric", "kind": kind, "scenes": scenes,
                     "decisions": {k: round(v / scenes, 4) for k, v in sorted(counts.items())}})
    return rows


def main() -> None:
    for row in five_point_rates():
        print(json.dumps(row), flush=True)
    print(json.dumps(ransac_half_outliers()), flush=True)
    for row in gric_rates():
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
