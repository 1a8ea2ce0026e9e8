"""The whole engine on a rendered sequence with exact ground truth (:mod:`sfm.render`)."""

import json

import cv2
import numpy as np
import pycolmap
import pytest

from datasets import FOUNTAIN_SAMPLE
from matching.image_io import load_image
from sfm.cli import main
from sfm.evaluation import evaluate_reconstruction
from sfm.render import RenderOptions, render_sequence


@pytest.fixture(scope="module")
def textures():
    return [load_image(FOUNTAIN_SAMPLE / "images" / n).gray for n in ("0002.jpg", "0004.jpg", "0006.jpg")]


def test_rendered_views_agree_with_their_poses(textures):
    """A pixel of image 0 seen on the back wall, carried to image 1 through the wall plane and the
    true poses, shows the same grey value there (noise-free rendering)."""
    seq = render_sequence(textures, RenderOptions(images=2, noise_sigma=0.0, supersample=1))
    cam, (p0, p1) = seq.camera, seq.cam_from_world
    wall_y = RenderOptions().wall_distance_m
    rng = np.random.default_rng(1)
    px = rng.uniform([100, 60], [540, 200], (400, 2)).round()  # upper half: the back wall
    rays = np.column_stack([px, np.ones(len(px))]) @ np.linalg.inv(cam.K).T @ p0.rotation  # world directions
    c0 = p0.center
    X = c0 + ((wall_y - c0[1]) / rays[:, 1])[:, None] * rays
    x1 = p1.apply(X) @ cam.K.T
    x1 = x1[:, :2] / x1[:, 2:]
    inside = (x1 >= 2).all(1) & (x1[:, 0] < cam.width - 3) & (x1[:, 1] < cam.height - 3)
    assert inside.sum() > 200
    v1 = cv2.remap(seq.images[1].astype(np.float32), x1[inside].astype(np.float32)[:, None, :], None,
                   cv2.INTER_LINEAR)[:, 0]
    v0 = seq.images[0][px[inside, 1].astype(int), px[inside, 0].astype(int)]
    diff = np.abs(v1 - v0)
    assert np.median(diff) < 0.01  # grey levels in [0, 1]: agreement up to the interpolation
    # and a wrong pose does not agree: shifting the wall point by 5 cm moves it several pixels
    x1_wrong = p1.apply(X + [0.05, 0.0, 0.0]) @ cam.K.T
    x1_wrong = (x1_wrong[:, :2] / x1_wrong[:, 2:])[inside]
    ok = (x1_wrong >= 2).all(1) & (x1_wrong[:, 0] < cam.width - 3) & (x1_wrong[:, 1] < cam.height - 3)
    v_wrong = cv2.remap(seq.images[1].astype(np.float32), x1_wrong[ok].astype(np.float32)[:, None, :], None,
                        cv2.INTER_LINEAR)[:, 0]
    assert np.median(np.abs(v_wrong - v0[ok])) > 2 * np.median(diff)


def test_render_options_are_validated(textures):
    for bad in ({"images": 1}, {"focal_px": 0.0}, {"supersample": 0}, {"noise_sigma": -1.0}, {"width": 10.5}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            RenderOptions(**bad)
    with pytest.raises(ValueError, match="textures"):
        render_sequence(textures[:2])


def test_engine_recovers_the_rendered_sequence(textures, tmp_path):
    seq = render_sequence(textures, RenderOptions(images=6), rng=7)
    root = seq.write(tmp_path / "scene")
    out = tmp_path / "out"
    assert main(["reconstruct", str(root / "images"), "-o", str(out), "--camera", str(root / "cameras.txt"), "-q"]) == 0
    res = evaluate_reconstruction(pycolmap.Reconstruction(str(out / "sparse" / "0")),
                                  pycolmap.Reconstruction(str(root / "gt")))
    assert res["registered"] == 6 and res["points3D"] > 300
    # metres: consecutive cameras 0.35 m apart, the walls 4 to 8 m away; noise of 1 grey level
    assert 1e-6 < res["pos_err_median"] < 2e-3
    assert res["pos_err_max"] < 5e-3
    assert 1e-5 < res["rot_err_median_deg"] < 0.02
    assert 1e-3 < res["mean_reproj_px"] < 0.1
    report = json.loads((out / "report.json").read_text())
    assert report["not_oriented"] == {}
    model = report["stages"]["final_adjustment"]["models"][0]
    assert 0.002 < model["sigma0"] < 0.5
    # camera-centre covariances in the gauge of the final adjustment (image 0 fixed): the first
    # centre is fixed, the others' standard deviations far below the spacing of 0.35 m (model units)
    covs = [np.array(e["center_cov"]) for e in model["per_image"].values()]
    assert len(covs) == 6 and all(c.shape == (3, 3) for c in covs)
    stds = np.array([np.sqrt(max(np.linalg.eigvalsh(c).max(), 0.0)) for c in covs])
    assert stds[0] < 1e-9 and np.all(stds[1:] > 1e-7) and np.all(stds[1:] < 0.05)
