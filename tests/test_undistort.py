"""``sfm undistort``: pinhole cameras without blank borders, resampled images, moved observations."""

import cv2
import numpy as np
import pycolmap
import pytest

from sfm.bundle import BundleProblem
from sfm.bundle.colmap_io import from_pycolmap
from sfm.cli import main
from sfm.geometry.camera import Camera
from sfm.geometry.rigid import Rigid3
from sfm.outputs import write_colmap_model
from sfm.undistort import undistorted_camera

W, H = 320, 240


def _camera(k: float) -> Camera:
    return Camera("SIMPLE_RADIAL", W, H, [300.0, 159.5, 119.5, k], 1)


def _outside(cam: Camera, target: Camera) -> bool:
    """Some pixel of the undistorted image (camera ``target``) looks outside the image of ``cam``."""
    mx, my = cam.undistortion_maps(target)
    return bool(mx.min() < -0.5 or mx.max() > W - 0.5 or my.min() < -0.5 or my.max() > H - 0.5)


@pytest.mark.parametrize("k", [0.08, -0.08, 0.03])
def test_the_pinhole_camera_has_no_blank_pixels_and_no_more_zoom_than_needed(k):
    cam = _camera(k)
    target = undistorted_camera(cam)
    assert target.model == "PINHOLE" and (target.width, target.height) == (W, H)
    np.testing.assert_array_equal(target.principal_point, cam.principal_point)
    scale = target.focal[0] / cam.focal[0]
    assert target.focal[0] == target.focal[1]
    # pincushion (k > 0) zooms in, barrel (k < 0) out; by about k times the squared corner radius (less
    # the half pixel beyond the outer pixel centres, which may be looked at too)
    corner = np.hypot(W / 2, H / 2) / 300.0
    assert 0.3 * abs(k) * corner**2 < abs(scale - 1.0) < 1.5 * abs(k) * corner**2
    assert (scale > 1.0) == (k > 0)
    assert not _outside(cam, target)
    zoomed_out = Camera.pinhole(*(target.focal * 0.995), *target.principal_point, W, H)
    assert _outside(cam, zoomed_out)  # tight: 0.5 % more field of view leaves blank pixels


def test_without_distortion_the_camera_keeps_its_focal_length():
    for cam in (_camera(0.0), Camera.pinhole(310.0, 305.0, 160.2, 118.7, W, H)):
        target = undistorted_camera(cam)
        assert target.model == "PINHOLE"
        np.testing.assert_array_equal(target.focal, cam.focal)
        np.testing.assert_array_equal(target.principal_point, cam.principal_point)


def _texture(xn: np.ndarray) -> np.ndarray:
    """(N, 3) RGB in [0, 255] of the scene seen along normalized directions ``xn : (N, 2)``."""
    x, y = xn[:, 0], xn[:, 1]
    r = 128 + 90 * np.sin(9.0 * x) * np.cos(7.0 * y)
    g = 128 + 90 * np.cos(11.0 * x + 3.0 * y)
    b = 128 + 60 * np.sin(5.0 * (x * x + y * y) * 10.0)
    return np.stack([r, g, b], axis=1)


def _scene(tmp_path, k: float = 0.08):
    """A model of two images of ``_camera(k)`` with exact (distorted) observations, and the images."""
    cam = _camera(k)
    rng = np.random.default_rng(5)
    points = np.c_[rng.uniform(-1.5, 1.5, 60), rng.uniform(-1.0, 1.0, 60), rng.uniform(4.0, 6.0, 60)]
    poses = (Rigid3.identity(), Rigid3.from_axis_angle(np.array([0.0, 0.05, 0.0]), np.array([-0.4, 0.0, 0.0])))
    img_idx, pt_idx, pixels = [], [], []
    for v, pose in enumerate(poses):
        xy = cam.img_from_cam(pose.apply(points))
        ok = np.isfinite(xy).all(axis=1) & (xy[:, 0] > 0) & (xy[:, 0] < W - 1) & (xy[:, 1] > 0) & (xy[:, 1] < H - 1)
        img_idx += [v] * int(ok.sum())
        pt_idx += np.flatnonzero(ok).tolist()
        pixels.append(xy[ok])
    problem = BundleProblem(cameras=(cam,), image_camera=np.zeros(2, np.int64), poses=poses, points=points,
                            image_index=np.array(img_idx), point_index=np.array(pt_idx), pixels=np.vstack(pixels))
    model = tmp_path / "model"
    colors = rng.integers(0, 256, (len(points), 3)).astype(np.uint8)
    write_colmap_model(model, problem, ["a.png", "b.png"], colors)
    images = tmp_path / "images"
    images.mkdir()
    gx, gy = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    grid = np.c_[gx.ravel(), gy.ravel()]
    for name in ("a.png", "b.png"):  # the scene through the distorting lens
        rgb = _texture(cam.cam_from_img(grid)).reshape(H, W, 3)
        cv2.imwrite(str(images / name), cv2.cvtColor(np.clip(np.rint(rgb), 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    return model, images, problem, colors


def test_images_and_observations_are_those_a_pinhole_camera_would_see(tmp_path):
    model, images, problem, colors = _scene(tmp_path)
    out = tmp_path / "und"
    assert main(["undistort", str(model), str(images), "-o", str(out), "--text", "-q"]) == 0
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert {p.name for p in (out / "sparse" / "0").iterdir()} >= {"cameras.bin", "images.bin", "points3D.bin",
                                                                   "cameras.txt", "images.txt", "points3D.txt"}
    assert [c.model.name for c in rec.cameras.values()] == ["PINHOLE"]
    back, ids = from_pycolmap(rec)
    target = back.cameras[0]
    np.testing.assert_allclose(target.focal, undistorted_camera(problem.cameras[0]).focal, rtol=1e-12)
    np.testing.assert_array_equal(back.points, problem.points)
    assert np.array_equal([rec.points3D[int(p)].color for p in ids.point3D_ids], colors)
    # every observation where the pinhole camera sees its point (the input ones were exact)
    for v, pose in enumerate(back.poses):
        sel = back.image_index == v
        seen = target.img_from_cam(pose.apply(back.points[back.point_index[sel]]))
        assert np.abs(back.pixels[sel] - seen).max() < 1e-6
    assert np.abs(back.pixels - problem.pixels).max() > 1.0  # the lens had moved them by pixels
    # the images: the scene as the pinhole camera sees it (8-bit rounding, bilinear resampling)
    gx, gy = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    ideal = _texture(target.cam_from_img(np.c_[gx.ravel(), gy.ravel()])).reshape(H, W, 3)
    for name in ("a.png", "b.png"):
        got = cv2.cvtColor(cv2.imread(str(out / "images" / name)), cv2.COLOR_BGR2RGB).astype(float)
        err = np.abs(got - ideal)[2:-2, 2:-2]
        assert 0.05 < err.mean() < 1.0 and np.percentile(err, 99) < 3.0
        original = cv2.cvtColor(cv2.imread(str(images / name)), cv2.COLOR_BGR2RGB).astype(float)
        assert np.abs(original - ideal)[2:-2, 2:-2].mean() > 5.0 * err.mean()  # the lens made a difference to undo


def test_bad_input_gives_a_message(tmp_path, capsys):
    model, images, _, _ = _scene(tmp_path)

    def run(*args):
        code = main(["undistort", *map(str, args), "-q"])
        err = capsys.readouterr().err
        assert "Traceback" not in err
        return code, err

    code, err = run(tmp_path / "nothing", images, "-o", tmp_path / "o1")
    assert code == 2 and "nothing" in err and "no such folder" in err
    code, err = run(model, tmp_path / "nothing", "-o", tmp_path / "o2")
    assert code == 2 and "no such folder" in err
    (images / "b.png").unlink()
    code, err = run(model, images, "-o", tmp_path / "o3")
    assert code == 2 and "b.png" in err and "no such image" in err
    assert not (tmp_path / "o3" / "images").exists()  # found before anything is written
    cv2.imwrite(str(images / "b.png"), np.zeros((H // 2, W // 2, 3), np.uint8))
    code, err = run(model, images, "-o", tmp_path / "o4")
    assert code == 2 and "b.png" in err and f"{W}x{H}" in err and f"{W // 2}x{H // 2}" in err
    assert not (tmp_path / "o4" / "sparse").exists()
