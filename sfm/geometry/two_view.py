"""Calibrated two-view geometry: essential matrix or homography, chosen by GRIC.

:func:`estimate_two_view` runs our five-point solver in RANSAC (MSAC scoring, local
optimisation by Sampson refinement of R, t), a homography in RANSAC, and compares the
two with Torr's GRIC. A homography decision is split further into a planar scene and a
pure rotation (GRIC of the homography against that of a rotation ``K2 R K1^-1``). Only
an essential-matrix decision is reported as an oriented pair (``cam2_from_cam1``); for
planar and rotation-only pairs the E-based pose stays available as ``essential_pose``
for diagnosis, and ``rotation`` holds the rotation of a rotation-only pair.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from sfm.conventions import make_rng
from sfm.estimators.gric import MODEL_DIMENSIONS, gric
from sfm.estimators.homography import HomographyEstimator, homography_dlt, homography_sampson_sq
from sfm.estimators.ransac import RansacOptions, ransac
from sfm.estimators.relative_pose import EssentialEstimator, refine_relative_pose
from sfm.geometry.camera import Camera
from sfm.geometry.essential import essential_from_pose, homogeneous, sampson_error
from sfm.geometry.rigid import Rigid3
from sfm.validation import as_points, check_fields_at_least, in_range, positive, same_length

log = logging.getLogger("sfm")


@dataclass(frozen=True)
class TwoViewOptions:
    """Options of :func:`estimate_two_view`.

    Attributes
    ----------
    max_error_px : RANSAC inlier threshold on the Sampson error, pixels
    confidence : RANSAC confidence of having drawn one all-inlier sample
    max_trials : at most this many minimal samples for the essential matrix
    trials_multiplier : RANSAC draws this many times the samples its stopping rule asks for
        (see :class:`sfm.estimators.ransac.RansacOptions`)
    preemptive_points : RANSAC ranks each batch's essential matrices on this many random
        correspondences and scores only the best few on all (0: score all on all)
    homography_max_trials : at most this many minimal samples for the homography; it is
        searched among the essential-matrix inliers, where a dominant plane or a rotation
        shows as a high inlier ratio. GRIC prefers H only when it explains most of those
        (with the defaults, roughly 85 % or more: each E-inlier off the plane costs H a capped
        4 against about 1 for E), and at an inlier ratio of 0.6 already 50 samples miss an
        all-inlier one with a chance of 0.1 %
    homography_max_points : the homography is searched on at most this many of those inliers
        (spread evenly over them), then refined and scored on all
    min_inliers : fewer essential-matrix inliers than this is a failure
    noise_px : noise standard deviation for GRIC, pixels (e.g. from the matches' covariances);
        ``None`` estimates it robustly from the essential-matrix inliers: from the Sampson
        errors of E (1.4826 x median absolute error), unless the homography fits them within
        ``homography_noise_ratio`` times that level, when the homography's errors give it
        (median squared error / 2 ln 2, the median of a chi-square with 2 degrees of freedom):
        on planar and rotation-only data E has spare freedom and fits below the noise, and
        its errors would underestimate it
    min_noise_px : lower bound of the estimated noise, pixels
    homography_noise_ratio : see ``noise_px``
    gric_lambda3 : GRIC's robust cap factor (Torr: 2)
    refine_window : the robust refinement uses the correspondences within this many times
        ``max_error_px``, so that their influence fades smoothly instead of being cut at the
        threshold ...
    refine_robust_points : ... at most this many of them, spread evenly ...
    refine_loss : ... under a ``"cauchy"`` loss (heavy-tailed residuals, as of real matches)
        or ``"squared"`` (least squares, efficient for Gaussian noise) ...
    refine_loss_scale : ... with the Cauchy scale this times ``max_error_px`` (about the
        matches' noise for a threshold of 2 to 3 sigma)
    refine_tolerance : relative cost decrease (or step) at which the final refinement stops
    final_least_squares : after the robust refinement, refine by least squares on all the
        inliers it selects (the robust fit keeps the outliers that fall near their epipolar
        lines out better, least squares is the efficient estimate on what is left)
    seed : used when no generator is passed
    """

    max_error_px: float = 1.0
    confidence: float = 0.999
    max_trials: int = 10000
    trials_multiplier: float = 3.0
    preemptive_points: int = 200
    homography_max_trials: int = 50
    homography_max_points: int = 200
    min_inliers: int = 15
    noise_px: float | None = None
    min_noise_px: float = 0.01
    homography_noise_ratio: float = 1.5
    gric_lambda3: float = 2.0
    refine_window: float = 3.0
    refine_robust_points: int = 600
    refine_loss: str = "cauchy"
    refine_loss_scale: float = 0.5
    refine_tolerance: float = 1e-6
    final_least_squares: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        positive("max_error_px", self.max_error_px)
        in_range("confidence", self.confidence, 0.0, 1.0, lo_open=True, hi_open=True)
        check_fields_at_least(self, 0, "preemptive_points")
        check_fields_at_least(self, 1, "max_trials", "homography_max_trials", "homography_max_points", "min_inliers",
                              "refine_robust_points", "trials_multiplier")
        if self.noise_px is not None:
            positive("noise_px", self.noise_px)
        positive("min_noise_px", self.min_noise_px)
        positive("homography_noise_ratio", self.homography_noise_ratio)
        positive("gric_lambda3", self.gric_lambda3)
        positive("refine_window", self.refine_window)
        if self.refine_loss not in ("cauchy", "squared"):
            raise ValueError(f"refine_loss: must be 'cauchy' or 'squared', got {self.refine_loss!r}")
        positive("refine_loss_scale", self.refine_loss_scale)
        positive("refine_tolerance", self.refine_tolerance)


@dataclass
class TwoViewResult:
    """Outcome of :func:`estimate_two_view`.

    Attributes
    ----------
    success : an essential matrix with enough inliers was found
    decision : "essential", "planar", "rotation", or "failed"
    cam2_from_cam1 : the relative pose (unit translation) when ``decision == "essential"``, else None
    essential_pose : the pose from the essential matrix whatever the decision (None on failure)
    rotation : (3, 3) rotation of a rotation-only pair, else None
    E : (3, 3) essential matrix (unit norm) or None
    H : (3, 3) homography in undistorted pixels or None
    inlier_mask : (N,) inliers of the essential matrix
    homography_inlier_mask : (N,) inliers of the homography
    gric : GRIC scores {"essential", "homography", "rotation"} over the essential-matrix inliers
    noise_px : the noise used for GRIC
    sampson_rms_px : RMS Sampson error of the inliers after refinement
    trials : minimal samples drawn {"essential": n, "homography": n}
    seconds : wall time
    message : why it failed, or what was decided
    """

    success: bool
    decision: str
    cam2_from_cam1: Rigid3 | None = None
    essential_pose: Rigid3 | None = None
    rotation: np.ndarray | None = None
    E: np.ndarray | None = None
    H: np.ndarray | None = None
    inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    homography_inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    gric: dict = field(default_factory=dict)
    noise_px: float = float("nan")
    sampson_rms_px: float = float("nan")
    trials: dict = field(default_factory=dict)
    seconds: float = 0.0
    message: str = ""

    @property
    def num_inliers(self) -> int:
        return int(self.inlier_mask.sum())

    def report(self) -> dict:
        """The decision and its numbers as a JSON-ready dict."""
        return {
            "success": self.success, "decision": self.decision, "inliers": self.num_inliers,
            "homography_inliers": int(self.homography_inlier_mask.sum()),
            "gric": {k: round(v, 3) for k, v in self.gric.items()}, "noise_px": self.noise_px,
            "sampson_rms_px": self.sampson_rms_px, "trials": self.trials, "seconds": round(self.seconds, 4),
            "message": self.message,
        }


def rotation_from_bearings(b1: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """The rotation ``R`` minimizing ``sum |b2 - R b1|^2`` for unit vectors ``(N, 3)`` (Kabsch)."""
    U, _, Vt = np.linalg.svd(b2.T @ b1)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _bearings(xn: np.ndarray) -> np.ndarray:
    h = homogeneous(xn)
    return h / np.linalg.norm(h, axis=1, keepdims=True)


def estimate_two_view(x1: np.ndarray, x2: np.ndarray, camera1: Camera, camera2: Camera,
                      options: TwoViewOptions | None = None, rng: np.random.Generator | None = None) -> TwoViewResult:
    """Relative orientation of a calibrated pair, with GRIC deciding E against H.

    Parameters
    ----------
    x1, x2 : (N, 2) pixels of corresponding points in image 1 and 2, N >= 5
    camera1, camera2 : their cameras (distortion is removed before estimation)
    options : :class:`TwoViewOptions`
    rng : seeded generator (default: one from ``options.seed``)

    Returns
    -------
    :class:`TwoViewResult`
    """
    t0 = time.perf_counter()
    options = options or TwoViewOptions()
    rng = make_rng(options.seed if rng is None else rng)
    x1 = as_points("x1", x1, 2, 5)
    x2 = as_points("x2", x2, 2, 5)
    same_length(("x1", "x2"), x1, x2)
    for name, cam in (("camera1", camera1), ("camera2", camera2)):
        if not isinstance(cam, Camera):
            raise ValueError(f"{name}: expected an sfm.geometry.camera.Camera, got {type(cam).__name__}")
    n = len(x1)
    xn1, xn2 = camera1.cam_from_img(x1), camera2.cam_from_img(x2)
    usable = np.isfinite(xn1).all(axis=1) & np.isfinite(xn2).all(axis=1)
    f1, f2 = camera1.focal, camera2.focal
    idx = np.flatnonzero(usable)
    fail = TwoViewResult(False, "failed", inlier_mask=np.zeros(n, bool), homography_inlier_mask=np.zeros(n, bool))
    if len(idx) < max(5, options.min_inliers):
        fail.message = f"{len(idx)} usable correspondences, need {max(5, options.min_inliers)}"
        fail.seconds = time.perf_counter() - t0
        return fail

    # --- essential matrix -------------------------------------------------------------
    est = EssentialEstimator(xn1[idx], xn2[idx], f1, f2)
    ropt = RansacOptions(max_error=options.max_error_px, confidence=options.confidence,
                         max_trials=options.max_trials, trials_multiplier=options.trials_multiplier,
                         min_inliers=options.min_inliers, preemptive_points=options.preemptive_points)
    res_e = ransac(est, ropt, rng)
    if not res_e.success or res_e.num_inliers < options.min_inliers:
        fail.message = f"essential matrix: {res_e.message or f'only {res_e.num_inliers} inliers'}"
        fail.trials = {"essential": res_e.trials}
        fail.seconds = time.perf_counter() - t0
        return fail
    inl = res_e.inlier_mask
    pose = est.pose(res_e.model, inl)
    # final refinement: a robust fit (Cauchy loss) on an even spread of at most
    # refine_robust_points of the correspondences within the refinement window selects the
    # inliers, which keeps out more of the outliers that lie near their epipolar lines than a
    # threshold on the RANSAC model does; least squares on those inliers gives the estimate
    r_e = sampson_error(essential_from_pose(pose), est.x1, est.x2, f1, f2)
    near = np.abs(r_e) < options.refine_window * options.max_error_px
    loss = "cauchy" if options.refine_loss == "cauchy" else "trivial"
    loss_scale = options.refine_loss_scale * options.max_error_px
    spread = EssentialEstimator._spread(near, options.refine_robust_points)
    pose = refine_relative_pose(pose, est.x1[spread], est.x2[spread], f1, f2, loss=loss, loss_scale=loss_scale,
                                tolerance=options.refine_tolerance, max_iterations=30).pose
    r_e = sampson_error(essential_from_pose(pose), est.x1, est.x2, f1, f2)
    inl = np.abs(r_e) < options.max_error_px
    if options.final_least_squares and inl.sum() >= 5:
        pose = refine_relative_pose(pose, est.x1[inl], est.x2[inl], f1, f2, tolerance=options.refine_tolerance,
                                    max_iterations=30).pose
        r_e = sampson_error(essential_from_pose(pose), est.x1, est.x2, f1, f2)
        inl = np.abs(r_e) < options.max_error_px
    E = essential_from_pose(pose)
    e2_E = r_e * r_e

    # --- homography, among the essential-matrix inliers --------------------------------
    p1 = homogeneous(est.x1) @ camera1.K.T
    p2 = homogeneous(est.x2) @ camera2.K.T
    p1, p2 = p1[:, :2], p2[:, :2]
    sub = np.flatnonzero(inl)
    if len(sub) > options.homography_max_points:
        sub = sub[np.linspace(0, len(sub) - 1, options.homography_max_points).astype(int)]
    h_est = HomographyEstimator(p1[sub], p2[sub])
    hopt = RansacOptions(max_error=options.max_error_px, confidence=options.confidence,
                         max_trials=options.homography_max_trials)
    res_h = ransac(h_est, hopt, rng)
    H = None
    if res_h.success:  # refined on all essential-matrix inliers it explains
        on_h = inl & (homography_sampson_sq(res_h.model, p1, p2) < options.max_error_px**2)
        H = res_h.model
        if on_h.sum() >= 4:
            H_all = homography_dlt(p1[on_h], p2[on_h], h_est.T1, h_est.T2)
            H = H_all if np.isfinite(H_all).all() else H

    # --- GRIC, over the correspondences the essential matrix accepts --------------------
    # Gross outliers fit no model; counted in, their capped cost 2 (r - d) weighs against the
    # lower-dimensional homography and hides a planar or rotation-only pair.
    e2_H = homography_sampson_sq(H, p1, p2) if H is not None else None
    sigma = options.noise_px
    if sigma is None:
        sigma = 1.4826 * float(np.median(np.abs(r_e[inl])))
        if e2_H is not None:
            sigma_h = float(np.sqrt(np.median(e2_H[inl]) / (2.0 * np.log(2.0))))
            if sigma_h <= options.homography_noise_ratio * sigma:
                sigma = sigma_h
        sigma = max(sigma, options.min_noise_px)
    lam3 = options.gric_lambda3
    scores = {"essential": gric(e2_E[inl], sigma, *MODEL_DIMENSIONS["essential"], lambda3=lam3).score}
    h_inl = np.zeros(len(idx), bool)
    R_rot = None
    if e2_H is not None:
        h_inl = e2_H < options.max_error_px**2
        scores["homography"] = gric(e2_H[inl], sigma, *MODEL_DIMENSIONS["homography"], lambda3=lam3).score
        if h_inl.sum() >= 3:
            R_rot = rotation_from_bearings(_bearings(est.x1[h_inl]), _bearings(est.x2[h_inl]))
            H_rot = camera2.K @ R_rot @ np.linalg.inv(camera1.K)
            scores["rotation"] = gric(homography_sampson_sq(H_rot, p1[inl], p2[inl]), sigma,
                                      *MODEL_DIMENSIONS["rotation"], lambda3=lam3).score
    if "homography" in scores and scores["homography"] < scores["essential"]:
        decision = "rotation" if scores.get("rotation", np.inf) <= scores["homography"] else "planar"
    else:
        decision = "essential"

    def full(mask: np.ndarray) -> np.ndarray:
        out = np.zeros(n, bool)
        out[idx[mask]] = True
        return out

    result = TwoViewResult(
        success=True, decision=decision,
        cam2_from_cam1=pose if decision == "essential" else None,
        essential_pose=pose, rotation=R_rot if decision == "rotation" else None,
        E=E / np.linalg.norm(E), H=H, inlier_mask=full(inl), homography_inlier_mask=full(h_inl),
        gric=scores, noise_px=sigma, sampson_rms_px=float(np.sqrt(np.mean(e2_E[inl]))),
        trials={"essential": res_e.trials, "homography": res_h.trials},
        seconds=time.perf_counter() - t0,
        message={"essential": "oriented", "planar": "homography preferred by GRIC: planar scene, not oriented",
                 "rotation": "homography preferred by GRIC: rotation only, no baseline"}[decision],
    )
    log.debug("two-view: %s, %d/%d inliers, GRIC %s", decision, result.num_inliers, n, scores)
    return result
