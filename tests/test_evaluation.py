"""Robust similarity alignment and pose errors against a reference."""

import json

import numpy as np
import pycolmap
import pytest

from sfm.cli import main
from sfm.evaluation import Similarity, absolute_trajectory_error, align_centers, evaluate_poses, umeyama
from sfm.geometry.rigid import Rigid3, so3_exp
from sfm.synthetic import SceneOptions, make_scene


def _scene(seed=0, n=12):
    scene = make_scene(SceneOptions(n_cameras=n, n_points=60, layout="sequence"), np.random.default_rng(seed))
    return {f"{i:04d}.jpg": p for i, p in enumerate(scene.cams_from_world)}


def _moved(poses, sim: Similarity, noise=0.0, rng=None):
    """The same cameras expressed in a frame a with x_ref = s R x_a + t."""
    out = {}
    for k, v in poses.items():
        c = sim.rotation.T @ (v.center - sim.translation) / sim.scale
        if noise:
            c = c + rng.normal(0, noise, 3)
        out[k] = Rigid3.from_center(v.rotation @ sim.rotation, c)
    return out


def test_umeyama_is_exact_on_noise_free_points():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4, 10, 3))
    R = so3_exp(rng.normal(size=(4, 3)))
    y = 1.7 * np.einsum("kij,knj->kni", R, x) + np.array([1.0, -2.0, 0.5])
    s, R_est, t = umeyama(x, y)
    np.testing.assert_allclose(s, 1.7, rtol=1e-12)
    np.testing.assert_allclose(R_est, R, atol=1e-12)


def test_exact_alignment_and_zero_errors():
    ref = _scene()
    sim = Similarity(0.37, so3_exp(np.array([0.4, -1.0, 0.2])), np.array([3.0, 1.0, -2.0]))
    res = evaluate_poses(_moved(ref, sim), ref)
    assert res["common"] == 12 and res["alignment"]["inliers"] == 12
    assert res["pos_err_max"] < 1e-9 and res["rot_err_max_deg"] < 1e-8
    assert res["alignment"]["scale"] == pytest.approx(0.37, rel=1e-9)
    ate = res["ate"]
    assert ate["images"] == 12 and not ate["collinear"]
    assert ate["ate_max"] < 1e-9 and ate["scale"] == pytest.approx(0.37, rel=1e-9)


def test_two_wrong_cameras_do_not_spoil_the_alignment():
    rng = np.random.default_rng(2)
    ref = _scene(2)
    sim = Similarity(2.0, so3_exp(np.array([0.1, 0.2, -0.3])), np.zeros(3))
    model = _moved(ref, sim, noise=1e-3, rng=rng)
    for k in list(model)[3:5]:
        model[k] = Rigid3.from_center(model[k].rotation, model[k].center + 5.0)
    res = evaluate_poses(model, ref)
    assert res["alignment"]["inliers"] == 10
    errs = sorted(v["pos_err"] for v in res["per_image"].values())
    # the noise of 1e-3 in model units is 2e-3 in reference units per axis
    assert 1e-4 < res["pos_err_median"] < 1e-2 and errs[-1] > 5.0
    # the good cameras fix the similarity: its scale to the noise level
    assert res["alignment"]["scale"] == pytest.approx(2.0, rel=2e-3)


def test_agrees_with_pycolmap_alignment():
    gt = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=1000, height=800, params=[900, 900, 500, 400], camera_id=1)
    gt.add_camera_with_trivial_rig(cam)
    ref = _scene(3)
    model_rec = pycolmap.Reconstruction()
    model_rec.add_camera_with_trivial_rig(cam)
    sim = Similarity(3.0, so3_exp(np.array([0.5, 0.1, 0.0])), np.array([1.0, 0.0, 0.0]))
    rng = np.random.default_rng(4)
    model = _moved(ref, sim, noise=1e-3, rng=rng)
    for i, name in enumerate(sorted(ref), start=1):
        for rec, poses in ((gt, ref), (model_rec, model)):
            im = pycolmap.Image(name=name, camera_id=1, image_id=i)
            rec.add_image_with_trivial_frame(im, poses[name].to_pycolmap())
    ours = evaluate_poses(model, ref)
    theirs = pycolmap.align_reconstructions_via_proj_centers(model_rec, gt, max_proj_center_error=0.1)
    assert theirs is not None
    assert ours["alignment"]["scale"] == pytest.approx(theirs.scale, rel=1e-3)


def test_cli_evaluate_and_bad_input(tmp_path, capsys):
    ref = _scene(5)
    cam = pycolmap.Camera(model="PINHOLE", width=1000, height=800, params=[900, 900, 500, 400], camera_id=1)
    sim = Similarity(0.5, so3_exp(np.array([0.0, 0.3, 0.0])), np.array([0.0, 1.0, 0.0]))
    for label, poses in (("gt", ref), ("model", _moved(ref, sim))):
        rec = pycolmap.Reconstruction()
        rec.add_camera_with_trivial_rig(cam)
        for i, name in enumerate(sorted(poses), start=1):
            rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i), poses[name].to_pycolmap())
        (tmp_path / label).mkdir()
        rec.write(str(tmp_path / label))
    assert main(["evaluate", str(tmp_path / "model"), str(tmp_path / "gt")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["registered"] == 12 and out["images"] == 12 and out["pos_err_max"] < 1e-9
    assert out["ate"]["images"] == 12 and out["ate"]["ate_max"] < 1e-9 and "per_image" not in out
    (tmp_path / "empty").mkdir()
    assert main(["evaluate", str(tmp_path / "empty"), str(tmp_path / "gt")]) == 2
    assert "not a COLMAP model" in capsys.readouterr().err
    other = pycolmap.Reconstruction()
    other.add_camera_with_trivial_rig(cam)
    other.add_image_with_trivial_frame(pycolmap.Image(name="zzz.jpg", camera_id=1, image_id=1), ref["0000.jpg"].to_pycolmap())
    (tmp_path / "other").mkdir()
    other.write(str(tmp_path / "other"))
    assert main(["evaluate", str(tmp_path / "other"), str(tmp_path / "gt")]) == 2
    assert "in common" in capsys.readouterr().err


def test_collinear_centres_take_the_rotation_from_the_cameras():
    rng = np.random.default_rng(7)
    ref = {f"{i:02d}.jpg": Rigid3.from_center(so3_exp(rng.normal(0, 0.2, 3)), np.array([i * 1.0, 0.0, 0.0]))
           for i in range(8)}
    sim = Similarity(1.5, so3_exp(np.array([0.3, 0.2, -0.4])), np.array([0.0, 2.0, 1.0]))
    model = _moved(ref, sim, noise=1e-4, rng=rng)
    res = evaluate_poses(model, ref)
    # centres on a line leave the roll about it free; the cameras' rotations fix it
    assert res["rot_err_max_deg"] < 1e-6 and 1e-6 < res["pos_err_max"] < 1e-3


def test_ate_recovers_an_exact_similarity():
    rng = np.random.default_rng(11)
    dst = rng.normal(size=(20, 3)) * 5.0
    sim = Similarity(2.5, so3_exp(np.array([0.7, -0.2, 1.1])), np.array([4.0, -1.0, 3.0]))
    src = (dst - sim.translation) @ sim.rotation / sim.scale  # dst = s R src + t
    fit, errors, collinear = absolute_trajectory_error(src, dst)
    assert not collinear and errors.max() < 1e-12 * 5.0 * 20
    assert fit.scale == pytest.approx(2.5, rel=1e-12)
    np.testing.assert_allclose(fit.rotation, sim.rotation, atol=1e-12)
    np.testing.assert_allclose(fit.translation, sim.translation, atol=1e-11)


def test_ate_of_noisy_centres_is_the_noise_and_least_squares():
    rng = np.random.default_rng(12)
    ref = _scene(12, n=40)
    sim = Similarity(0.5, so3_exp(np.array([0.2, 0.4, -0.1])), np.array([0.0, 1.0, 2.0]))
    sigma = 2e-3  # model units, 1e-3 in reference units per axis
    model = _moved(ref, sim, noise=sigma, rng=rng)
    res = evaluate_poses(model, ref)
    ate = res["ate"]
    # least squares with 7 parameters on 3N coordinates: E|r|^2 = (3N - 7) / N (s sigma)^2
    n = 40
    expected = sigma * sim.scale * np.sqrt((3 * n - 7) / n)
    assert 0.75 * expected < ate["ate_rmse"] < 1.25 * expected
    assert 0.3 * expected < ate["ate_median"] < ate["ate_rmse"] < ate["ate_max"] < 4 * expected
    assert ate["scale"] == pytest.approx(sim.scale, rel=5e-3)
    # the plain least-squares fit over all images has the smallest sum of squares of any similarity
    pos = np.array([v["pos_err"] for v in res["per_image"].values()])
    assert ate["ate_rmse"] <= np.sqrt(np.mean(pos ** 2)) + 1e-15
    ate_per = np.array([v["ate_err"] for v in res["per_image"].values()])
    assert np.sqrt(np.mean(ate_per ** 2)) == pytest.approx(ate["ate_rmse"], rel=1e-12)


def test_ate_is_free_of_a_rotation_bias_of_the_reference_orientations():
    """A straight 60-unit path whose reference orientations all carry the same 0.5 deg yaw bias: the
    camera-rotation alignment turns the model by the bias (lateral errors growing to 0.26 at the
    ends), the centre-only alignment does not (errors at the noise level)."""
    rng = np.random.default_rng(13)
    n = 61
    bias = so3_exp(np.array([0.0, 0.0, np.deg2rad(0.5)]))
    true, ref = {}, {}
    for i in range(n):
        c = np.array([i - 30.0, 0.3 * np.sin(i / 5.0), 0.1 * np.cos(i / 7.0)])  # near-straight, not collinear
        R = so3_exp(rng.normal(0, 0.05, 3))
        true[f"{i:03d}.png"] = Rigid3.from_center(R, c)
        ref[f"{i:03d}.png"] = Rigid3.from_center(R @ bias, c)
    sim = Similarity(0.1, so3_exp(np.array([1.0, 0.5, -0.3])), np.array([5.0, 0.0, -1.0]))
    model = _moved(true, sim, noise=1e-2, rng=rng)  # 1e-3 in reference units per axis
    res = evaluate_poses(model, ref)
    # rotation alignment: lateral error |x| * 0.5 deg, median |x| = 15
    assert 0.8 * 15 * np.deg2rad(0.5) < res["pos_err_median"] < 1.2 * 15 * np.deg2rad(0.5)
    assert 0.8 * 30 * np.deg2rad(0.5) < res["pos_err_max"] < 1.2 * 30 * np.deg2rad(0.5)
    ate = res["ate"]
    assert not ate["collinear"] and ate["images"] == n
    assert 5e-4 < ate["ate_median"] < 3e-3 and ate["ate_max"] < 6e-3


def test_ate_of_collinear_centres():
    rng = np.random.default_rng(14)
    lam = np.sort(rng.uniform(-10, 10, 15))
    direction = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    src = np.array([1.0, 0.0, 3.0]) + lam[:, None] * direction
    sim = Similarity(3.0, so3_exp(np.array([0.3, -0.6, 0.9])), np.array([0.0, 2.0, 1.0]))
    # exactly on a line: the residuals are zero whatever the rotation about it
    fit, errors, collinear = absolute_trajectory_error(src, sim.apply(src))
    assert collinear and errors.max() < 1e-10 and fit.scale == pytest.approx(3.0, rel=1e-12)
    # noisy reference: the residuals of the 1-D least-squares fit b_i ~ lambda_i v (centred)
    dst = sim.apply(src) + rng.normal(0, 0.05, src.shape)
    fit, errors, collinear = absolute_trajectory_error(src, dst)
    a = lam - lam.mean()
    b = dst - dst.mean(axis=0)
    v = (a[:, None] * b).sum(axis=0) / (a * a).sum()
    expected = np.linalg.norm(b - a[:, None] * v, axis=1)
    assert collinear
    np.testing.assert_allclose(errors, expected, rtol=1e-9, atol=1e-12)
    assert fit.scale == pytest.approx(np.linalg.norm(v), rel=1e-9)
    assert 0.05 < np.sqrt(np.mean(errors ** 2)) < 0.1  # 0.05 * sqrt(3 - 4/15 ...) about 0.08
    # fewer than 3 centres: an error, not a fit
    with pytest.raises(ValueError, match="at least 3"):
        absolute_trajectory_error(src[:2], dst[:2])


def test_collinear_cameras_report_an_ate_too():
    rng = np.random.default_rng(15)
    ref = {f"{i:02d}.jpg": Rigid3.from_center(so3_exp(rng.normal(0, 0.2, 3)), np.array([i * 1.0, 0.0, 0.0]))
           for i in range(8)}
    model = _moved(ref, Similarity(1.5, so3_exp(np.array([0.3, 0.2, -0.4])), np.array([0.0, 2.0, 1.0])))
    res = evaluate_poses(model, ref)
    assert res["ate"]["collinear"] and res["ate"]["images"] == 8 and res["ate"]["ate_max"] < 1e-9
