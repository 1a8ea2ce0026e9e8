"""Evaluation of a reconstruction against a reference: robust similarity alignment and errors.

The alignment maps the model's world frame to the reference's, ``x_ref = s R x_model + t``,
estimated from the cameras of the images both have (matched by file name): least median of
squares over three-centre samples (Umeyama's closed form, batched), then least squares on the
centres within 3 robust standard deviations, twice (:func:`align_centers`). The rotation is then
taken from the cameras' rotations of those inliers (their chordal mean of ``R_ref^T R_model``),
and scale and translation again from the centres: along a sequence the centres lie close to a
line or a plane, which leaves the rotation about it weakly determined by the centres alone.

Beside it, :func:`absolute_trajectory_error` gives the absolute trajectory error as the SLAM
benchmarks define it (TUM RGB-D, KITTI odometry): the similarity from the camera centres alone,
Umeyama's closed form in plain least squares over all common images (no outlier rejection), and
the residual centre distances after it. It carries none of the reference's own rotation bias,
which the camera-rotation alignment above spreads along a long, near-straight path.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from sfm.conventions import make_rng
from sfm.geometry.rigid import Rigid3, rotation_angle_deg
from sfm.validation import as_points, same_length


@dataclass(frozen=True)
class Similarity:
    """``x_b = scale * rotation @ x_a + translation`` (``b_from_a``)."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Points ``(N, 3)`` of frame a in frame b."""
        return self.scale * np.asarray(x, dtype=np.float64) @ self.rotation.T + self.translation

    def transform_pose(self, cam_from_a: Rigid3) -> Rigid3:
        """``cam_from_b`` of a camera given as ``cam_from_a`` (the scale goes into the translation)."""
        R = cam_from_a.rotation @ self.rotation.T
        t = self.scale * cam_from_a.translation - R @ self.translation
        return Rigid3(R, t)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares similarities ``dst ~ s R src + t`` for stacks of point sets (Umeyama 1991).

    Parameters
    ----------
    src, dst : (..., N, 3) corresponding points
    with_scale : estimate the scale (else 1)

    Returns
    -------
    s : (...,), R : (..., 3, 3), t : (..., 3)
    """
    mu_s, mu_d = src.mean(axis=-2), dst.mean(axis=-2)
    a, b = src - mu_s[..., None, :], dst - mu_d[..., None, :]
    cov = np.swapaxes(b, -1, -2) @ a / src.shape[-2]
    U, S, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(S.shape)
    D[..., 2] = d
    R = (U * D[..., None, :]) @ Vt
    var = np.mean(np.sum(a * a, axis=-1), axis=-1)
    s = np.where(var > 0, np.sum(S * D, axis=-1) / np.where(var > 0, var, 1.0), 1.0) if with_scale else np.ones(var.shape)
    t = mu_d - s[..., None] * np.einsum("...ij,...j->...i", R, mu_s)
    return s, R, t


def align_centers(src: np.ndarray, dst: np.ndarray, rng: np.random.Generator | int | None = 0,
                  max_samples: int = 2000) -> tuple[Similarity, np.ndarray]:
    """Robust similarity from camera centres ``src`` (model) to ``dst`` (reference).

    Parameters
    ----------
    src, dst : (N, 3) centres, N >= 3, not all on one line
    rng : seeds the sampling when there are more than ``max_samples`` triples
    max_samples : every triple is tried when there are at most this many

    Returns
    -------
    similarity : Similarity ``ref_from_model``
    inliers : (N,) bool, the centres used in the final least-squares fit
    """
    src = as_points("src", src, 3, 3)
    dst = as_points("dst", dst, 3, 3)
    same_length(("src", "dst"), src, dst)
    n = len(src)
    triples = list(itertools.combinations(range(n), 3))
    if len(triples) > max_samples:
        gen = make_rng(rng)
        triples = [tuple(gen.choice(n, 3, replace=False)) for _ in range(max_samples)]
    idx = np.array(triples)
    s, R, t = umeyama(src[idx], dst[idx])
    pred = s[:, None, None] * np.einsum("kij,nj->kni", R, src) + t[:, None, :]
    res = np.linalg.norm(pred - dst[None], axis=2)
    ok = np.isfinite(res).all(axis=1) & (s > 0)
    if not ok.any():
        raise ValueError("src: the camera centres are degenerate (coincident or collinear)")
    med = np.where(ok, np.median(res, axis=1), np.inf)
    k = int(np.argmin(med))
    sim = Similarity(float(s[k]), R[k], t[k])
    inliers = np.ones(n, bool)
    for _ in range(2):
        r = np.linalg.norm(sim.apply(src) - dst, axis=1)
        scale = 1.4826 * float(np.median(r))
        spread = float(np.linalg.norm(dst - dst.mean(axis=0), axis=1).mean())
        inliers = r <= max(3.0 * scale, 1e-9 * spread)
        if inliers.sum() < 3:
            break
        s1, R1, t1 = umeyama(src[inliers], dst[inliers])
        sim = Similarity(float(s1), R1, t1)
    return sim, inliers


def _rotation_from_cameras(sim: Similarity, model: list[Rigid3], reference: list[Rigid3], src: np.ndarray,
                           dst: np.ndarray, inliers: np.ndarray) -> Similarity:
    """The similarity with its rotation from the inlier cameras' rotations, scale and shift from their centres."""
    idx = np.flatnonzero(inliers)
    M = sum(reference[i].rotation.T @ model[i].rotation for i in idx)
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    a = src[idx] - src[idx].mean(axis=0)
    b = dst[idx] - dst[idx].mean(axis=0)
    denom = float((a * a).sum())
    scale = float(((a @ R.T) * b).sum() / denom) if denom > 0 else sim.scale
    return Similarity(scale, R, dst[idx].mean(axis=0) - scale * R @ src[idx].mean(axis=0))


def align_poses(model: dict[str, Rigid3], reference: dict[str, Rigid3],
                rng=0) -> tuple[Similarity, list[str], np.ndarray]:
    """The similarity ``reference_from_model`` that :func:`evaluate_poses` applies: robust (LMedS)
    on the camera centres of the common images (:func:`align_centers`), the rotation then from the
    inlier cameras' rotations and scale and shift from their centres.

    Returns the similarity, the common image names (sorted) and the (N,) inlier mask of the centres.
    """
    names = sorted(set(model) & set(reference))
    if len(names) < 3:
        raise ValueError(f"model: {len(names)} image(s) in common with the reference, at least 3 are needed to align")
    src = np.array([model[k].center for k in names])
    dst = np.array([reference[k].center for k in names])
    sim, inliers = align_centers(src, dst, rng)
    sim = _rotation_from_cameras(sim, [model[k] for k in names], [reference[k] for k in names], src, dst, inliers)
    return sim, names, inliers


#: Centres whose second singular value (of the centred model centres) is at most this fraction of
#: the first lie on a line: the rotation about it is then undetermined (the residuals are not).
COLLINEAR_RATIO = 1e-6


def absolute_trajectory_error(src: np.ndarray, dst: np.ndarray) -> tuple[Similarity, np.ndarray, bool]:
    """The SLAM benchmarks' absolute trajectory error of camera centres ``src`` (model) to ``dst`` (reference).

    One least-squares similarity (:func:`umeyama`, with scale) over all the centres, no outlier
    rejection. For centres on a line the rotation about it is arbitrary, but every rotation that
    maps the line onto the fitted one gives the same residuals, so they are still well-defined.

    Parameters
    ----------
    src, dst : (N, 3) centres, N >= 3

    Returns
    -------
    similarity : Similarity ``ref_from_model``
    errors : (N,) distances ``|s R src + t - dst|`` (reference units)
    collinear : whether the model centres lie on a line (the rotation about it is undetermined)
    """
    src = as_points("src", src, 3, 3)
    dst = as_points("dst", dst, 3, 3)
    same_length(("src", "dst"), src, dst)
    s, R, t = umeyama(src, dst)
    sim = Similarity(float(s), R, t)
    errors = np.linalg.norm(sim.apply(src) - dst, axis=1)
    sv = np.linalg.svd(src - src.mean(axis=0), compute_uv=False)
    collinear = bool(sv[1] <= COLLINEAR_RATIO * sv[0]) if sv[0] > 0 else True
    return sim, errors, collinear


def evaluate_poses(model: dict[str, Rigid3], reference: dict[str, Rigid3], rng=0) -> dict:
    """Errors of the camera poses ``model`` (name -> cam_from_world) against ``reference``.

    Returns a JSON-ready dict: common images, alignment, camera-centre errors (reference
    units) and rotation errors (degrees) after the robust similarity alignment, and ``ate``: the
    absolute trajectory error (:func:`absolute_trajectory_error`, least squares on the centres of
    all common images; ``ate_rmse``, ``ate_median``, ``ate_max`` in reference units, its ``scale``,
    the number of ``images`` used and whether their centres are ``collinear``). ``per_image``
    holds each image's ``pos_err``, ``rot_err_deg`` and ``ate_err``.
    """
    sim, names, inliers = align_poses(model, reference, rng)
    src = np.array([model[k].center for k in names])
    dst = np.array([reference[k].center for k in names])
    pos = np.linalg.norm(sim.apply(src) - dst, axis=1)
    rot = np.array([rotation_angle_deg(sim.transform_pose(model[k]).rotation, reference[k].rotation) for k in names])
    ate_sim, ate, collinear = absolute_trajectory_error(src, dst)
    return {
        "common": len(names),
        "pos_err_median": float(np.median(pos)), "pos_err_max": float(pos.max()),
        "rot_err_median_deg": float(np.median(rot)), "rot_err_max_deg": float(rot.max()),
        "alignment": {"scale": sim.scale, "inliers": int(inliers.sum())},
        "ate": {"ate_rmse": float(np.sqrt(np.mean(ate ** 2))), "ate_median": float(np.median(ate)),
                "ate_max": float(ate.max()), "scale": ate_sim.scale, "images": len(names), "collinear": collinear,
                "method": "Umeyama similarity from the camera centres alone, least squares over all common images "
                          "(no outlier rejection)"},
        "per_image": {k: {"pos_err": float(p), "rot_err_deg": float(r), "ate_err": float(a)}
                      for k, p, r, a in zip(names, pos, rot, ate)},
    }


def poses_of(reconstruction) -> dict[str, Rigid3]:
    """name -> cam_from_world of the registered images of a ``pycolmap.Reconstruction``."""
    out = {}
    for image in reconstruction.images.values():
        if image.has_pose:
            out[image.name] = Rigid3.from_pycolmap(image.cam_from_world())
    return out


def evaluate_reconstruction(model, reference, rng=0) -> dict:
    """:func:`evaluate_poses` for two ``pycolmap.Reconstruction`` plus counts and reprojection error."""
    poses = poses_of(model)
    ref = poses_of(reference)
    result = {"registered": len(set(poses) & set(ref)), "images": len(ref), "points3D": int(model.num_points3D()),
              "mean_reproj_px": float(model.compute_mean_reprojection_error()) if model.num_points3D() else None}
    result.update(evaluate_poses(poses, ref, rng))
    return result
