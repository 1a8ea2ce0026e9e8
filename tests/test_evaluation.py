"""Robust similarity alignment and pose errors against a reference."""

import json

import numpy as np
import pycolmap
import pytest

from sfm.cli import main
from sfm.evaluation import Similarity, align_centers, evaluate_poses, umeyama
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
