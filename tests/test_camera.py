"""Tests of sfm.geometry.camera: projection against pycolmap, undistortion, Jacobians, cameras.txt."""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from sfm.conventions import COLMAP_PIXEL_OFFSET, make_rng
from sfm.geometry.camera import CAMERA_MODELS, Camera, read_cameras_txt, write_cameras_txt

MODELS = tuple(CAMERA_MODELS)
DISTORTED_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV")
SEEDS = range(6)
# copies of ../shared/datasets/{gtsfm_lund_door,strecha_fountain-P11}/cameras.txt
LUND_DOOR = Path(__file__).parent / "data" / "cameras_lund_door.txt"
FOUNTAIN = Path(__file__).parent / "data" / "cameras_fountain.txt"
SIZES = ((640, 480), (1296, 1936), (3072, 2048), (1000, 1000))


def random_camera(model: str, rng: np.random.Generator, camera_id: int = 1) -> Camera:
    """A camera with realistic random parameters (distortion invertible over the whole image)."""
    width, height = SIZES[rng.integers(len(SIZES))]
    f = rng.uniform(1.0, 1.6) * max(width, height)
    fy = f * rng.uniform(0.98, 1.02)
    cx = width / 2 - 0.5 + rng.uniform(-0.03, 0.03) * width
    cy = height / 2 - 0.5 + rng.uniform(-0.03, 0.03) * height
    k1, k2 = rng.uniform(-0.2, 0.1), rng.uniform(-0.03, 0.03)
    p1, p2 = rng.uniform(-2e-3, 2e-3, 2)
    params = {
        "SIMPLE_PINHOLE": [f, cx, cy],
        "PINHOLE": [f, fy, cx, cy],
        "SIMPLE_RADIAL": [f, cx, cy, k1],
        "RADIAL": [f, cx, cy, k1, k2],
        "OPENCV": [f, fy, cx, cy, k1, k2, p1, p2],
    }[model]
    return Camera(model, width, height, params, camera_id)


def pixels_in_image(cam: Camera, rng: np.random.Generator, n: int = 400) -> np.ndarray:
    """(n, 2) uniform pixels over the image ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``, corners included."""
    xy = np.c_[rng.uniform(-0.5, cam.width - 0.5, n), rng.uniform(-0.5, cam.height - 0.5, n)]
    w, h = cam.width - 0.5, cam.height - 0.5
    corners = np.array([[-0.5, -0.5], [w, -0.5], [-0.5, h], [w, h]])
    return np.vstack([xy, corners])


def normalized_in_view(cam: Camera, rng: np.random.Generator, n: int = 400) -> np.ndarray:
    """(n, 2) normalized points whose projections fall in (or near) the image."""
    half = np.array([cam.width, cam.height]) / (2 * cam.focal)
    return rng.uniform(-1.0, 1.0, (n, 2)) * half


# ---------------------------------------------------------------------- projection vs pycolmap


@pytest.mark.parametrize("model", MODELS)
def test_img_from_cam_equals_pycolmap(model):
    for seed in SEEDS:
        rng = make_rng(seed)
        cam = random_camera(model, rng)
        points = np.c_[normalized_in_view(cam, rng), np.ones(400)] * rng.uniform(0.5, 50.0, (400, 1))
        ours = cam.img_from_cam(points)
        theirs = cam.to_pycolmap().img_from_cam(points)
        np.testing.assert_allclose(ours + COLMAP_PIXEL_OFFSET, theirs, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours, cam.img_from_normalized(points[:, :2] / points[:, 2:]), rtol=0, atol=1e-9)


def test_colmap_distortion_formulas_by_hand():
    """One point worked out by hand with COLMAP's formulas for each distorted model."""
    u, v = 0.3, -0.2
    r2 = u * u + v * v
    s1, s2 = 1 - 0.1 * r2, 1 - 0.1 * r2 + 0.02 * r2**2
    cases = {
        "SIMPLE_RADIAL": ([500.0, 100.0, 50.0, -0.1], (u * s1, v * s1)),
        "RADIAL": ([500.0, 100.0, 50.0, -0.1, 0.02], (u * s2, v * s2)),
    }
    k1, k2, p1, p2 = -0.1, 0.02, 1e-3, -2e-3
    radial = k1 * r2 + k2 * r2 * r2
    xd = u + u * radial + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
    yd = v + v * radial + 2 * p2 * u * v + p1 * (r2 + 2 * v * v)
    for model, (params, (ex, ey)) in cases.items():
        got = Camera(model, 200, 100, params).img_from_normalized(np.array([[u, v]]))
        np.testing.assert_allclose(got[0], [500 * ex + 100, 500 * ey + 50], rtol=0, atol=1e-12)
    opencv = Camera("OPENCV", 200, 100, [500.0, 510.0, 100.0, 50.0, k1, k2, p1, p2])
    got = opencv.img_from_normalized(np.array([[u, v]]))
    np.testing.assert_allclose(got[0], [500 * xd + 100, 510 * yd + 50], rtol=0, atol=1e-12)


def test_img_from_cam_behind_camera_is_nan():
    cam = random_camera("OPENCV", make_rng(1))
    out = cam.img_from_cam(np.array([[0.1, 0.2, -1.0], [0.1, 0.2, 0.0], [0.1, 0.2, 2.0]]))
    assert np.isnan(out[:2]).all()
    np.testing.assert_allclose(out[2], cam.img_from_normalized(np.array([[0.05, 0.1]]))[0], rtol=0, atol=1e-12)
    theirs = cam.to_pycolmap().img_from_cam(np.array([[0.1, 0.2, -1.0]]))
    assert np.isnan(theirs).all()


# ---------------------------------------------------------------------- back-projection


@pytest.mark.parametrize("model", MODELS)
def test_cam_from_img_inverts_img_from_normalized(model):
    for seed in SEEDS:
        rng = make_rng(100 + seed)
        cam = random_camera(model, rng)
        xy = pixels_in_image(cam, rng)
        xn = cam.cam_from_img(xy)
        assert np.isfinite(xn).all()
        np.testing.assert_allclose(cam.img_from_normalized(xn), xy, rtol=0, atol=1e-9)
        xn_true = normalized_in_view(cam, rng)
        np.testing.assert_allclose(cam.cam_from_img(cam.img_from_normalized(xn_true)), xn_true, rtol=0, atol=1e-12)
        theirs = cam.to_pycolmap().cam_from_img(xy + COLMAP_PIXEL_OFFSET)
        np.testing.assert_allclose(xn, theirs, rtol=0, atol=1e-9)


def test_cam_from_img_is_nan_where_distortion_cannot_be_inverted():
    """Strong barrel distortion: u (1 + k r^2) peaks at r^2 = 1 / (3 |k|); beyond the peak there is no inverse."""
    cam = Camera("SIMPLE_RADIAL", 1000, 1000, [500.0, 499.5, 499.5, -0.3])
    peak = np.sqrt(1 / 0.9) * (1 - 0.3 / 0.9)  # largest distorted radius, normalized
    xy = np.array([[499.5 + 500 * 0.5 * peak, 499.5], [499.5 + 500 * 1.5 * peak, 499.5]])
    xn = cam.cam_from_img(xy)
    assert np.isfinite(xn[0]).all() and np.isnan(xn[1]).all()
    np.testing.assert_allclose(cam.img_from_normalized(xn[:1]), xy[:1], rtol=0, atol=1e-9)


@pytest.mark.parametrize("model", MODELS)
def test_rays_are_unit_bearings(model):
    rng = make_rng(7)
    cam = random_camera(model, rng)
    xy = pixels_in_image(cam, rng)
    rays = cam.rays(xy)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, rtol=0, atol=1e-14)
    assert (rays[:, 2] > 0).all()
    np.testing.assert_allclose(cam.img_from_cam(rays * 3.0), xy, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------- Jacobians


def central_differences(fun, x: np.ndarray, h: np.ndarray) -> np.ndarray:
    """(N, 2, len(x)) derivative of ``fun(x) -> (N, 2)`` by central differences with steps ``h``."""
    cols = []
    for k in range(len(x)):
        e = np.zeros_like(x)
        e[k] = h[k]
        cols.append((fun(x + e) - fun(x - e)) / (2 * h[k]))
    return np.stack(cols, -1)


@pytest.mark.parametrize("model", MODELS)
def test_jacobians_equal_central_differences(model):
    for seed in SEEDS:
        rng = make_rng(200 + seed)
        cam = random_camera(model, rng)
        xn = normalized_in_view(cam, rng, 50)
        pixels, d_xn, d_params = cam.img_from_normalized_jacobian(xn)
        np.testing.assert_allclose(pixels, cam.img_from_normalized(xn), rtol=0, atol=1e-12)
        assert d_xn.shape == (50, 2, 2) and d_params.shape == (50, 2, len(cam.params))

        fd_xn = np.stack(
            [central_differences(lambda p: cam.img_from_normalized(p[None]), x, np.full(2, 1e-6))[0] for x in xn]
        )
        np.testing.assert_allclose(d_xn, fd_xn, rtol=1e-6, atol=1e-6 * np.abs(fd_xn).max())

        def project(params):
            return Camera(model, cam.width, cam.height, params).img_from_normalized(xn)

        h = 1e-6 * np.maximum(np.abs(cam.params), 1e-2)
        fd_params = central_differences(project, np.array(cam.params), h)
        for k in range(len(cam.params)):
            scale = np.abs(fd_params[:, :, k]).max()
            np.testing.assert_allclose(d_params[:, :, k], fd_params[:, :, k], rtol=1e-6, atol=1e-6 * scale)


# ---------------------------------------------------------------------- properties, constructors


def test_properties_per_model():
    cams = {
        "SIMPLE_PINHOLE": Camera("SIMPLE_PINHOLE", 100, 80, [90.0, 49.0, 39.0]),
        "PINHOLE": Camera("PINHOLE", 100, 80, [90.0, 91.0, 49.0, 39.0]),
        "SIMPLE_RADIAL": Camera("SIMPLE_RADIAL", 100, 80, [90.0, 49.0, 39.0, 0.01]),
        "RADIAL": Camera("RADIAL", 100, 80, [90.0, 49.0, 39.0, 0.0, 0.0]),
        "OPENCV": Camera("OPENCV", 100, 80, [90.0, 91.0, 49.0, 39.0, 0.0, 0.0, 0.0, 1e-4]),
    }
    for model, cam in cams.items():
        assert cam.param_names == CAMERA_MODELS[model]
        fy = 91.0 if model in ("PINHOLE", "OPENCV") else 90.0
        np.testing.assert_array_equal(cam.focal, [90.0, fy])
        np.testing.assert_array_equal(cam.principal_point, [49.0, 39.0])
        np.testing.assert_array_equal(cam.K, [[90.0, 0, 49.0], [0, fy, 39.0], [0, 0, 1]])
        np.testing.assert_array_equal(cam.undistorted().params, [90.0, fy, 49.0, 39.0])
    assert [cams[m].has_distortion for m in MODELS] == [False, False, True, False, True]


def test_pinhole_and_from_K():
    cam = Camera.pinhole(800.0, 810.0, 319.5, 239.5, 640, 480, camera_id=3)
    assert cam.model == "PINHOLE" and cam.camera_id == 3
    assert Camera.from_K(cam.K, 640, 480, camera_id=3) == cam
    assert Camera.from_K(2.0 * cam.K, 640, 480, camera_id=3) == cam
    with pytest.raises(ValueError, match="skew"):
        Camera.from_K(np.array([[800.0, 1.0, 319.5], [0, 810, 239.5], [0, 0, 1]]), 640, 480)
    with pytest.raises(ValueError, match="upper triangular"):
        Camera.from_K(np.array([[800.0, 0, 319.5], [0, 810, 239.5], [0.1, 0, 1]]), 640, 480)
    with pytest.raises(ValueError, match="K: expected shape"):
        Camera.from_K(np.eye(2), 640, 480)


def test_params_read_only_and_hashable():
    cam = random_camera("OPENCV", make_rng(3))
    with pytest.raises(ValueError):
        cam.params[0] = 1.0
    same = Camera(cam.model, cam.width, cam.height, np.array(cam.params), cam.camera_id)
    assert cam == same and hash(cam) == hash(same)
    assert cam != cam.scaled(0.5)
    assert len({cam, same}) == 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("PINHOLE", 100, 80, [0.0, 90.0, 49.0, 39.0]), "focal length must be > 0"),
        (("SIMPLE_RADIAL", 100, 80, [-5.0, 49.0, 39.0, 0.0]), "focal length must be > 0"),
        (("OPENCV", 100, 80, [90.0, np.nan, 49.0, 39.0, 0, 0, 0, 0]), "focal length must be > 0"),
        (("PINHOLE", 100, 80, [np.inf, 90.0, 49.0, 39.0]), "focal length must be > 0"),
        (("FISHEYE", 100, 80, [90.0, 49.0, 39.0]), "unknown model 'FISHEYE'; known models: SIMPLE_PINHOLE, PINHOLE"),
        (("RADIAL", 100, 80, [90.0, 49.0, 39.0, 0.0]), "RADIAL has 5 params"),
        (("RADIAL", 100, 80, [90.0, 49.0, np.nan, 0.0, 0.0]), "params must be finite"),
        (("PINHOLE", 0, 80, [90.0, 90.0, 49.0, 39.0]), "width must be >= 1"),
        (("PINHOLE", 100, -3, [90.0, 90.0, 49.0, 39.0]), "height must be >= 1"),
        (("PINHOLE", 100.5, 80, [90.0, 90.0, 49.0, 39.0]), "width must be an integer"),
        (("PINHOLE", 100, 80, ["a", 90.0, 49.0, 39.0]), "params must be numbers"),
    ],
)
def test_invalid_camera_raises(args, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        Camera(*args)


def test_invalid_points_raise():
    cam = random_camera("OPENCV", make_rng(0))
    with pytest.raises(ValueError, match="xy: expected shape"):
        cam.cam_from_img(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="x_cam: expected shape"):
        cam.img_from_cam(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="xn: 1 row"):
        cam.img_from_normalized(np.array([[0.0, np.nan]]))
    with pytest.raises(ValueError, match="factor"):
        cam.scaled(0.0)


# ---------------------------------------------------------------------- pycolmap conversion, scaling


@pytest.mark.parametrize("model", MODELS)
def test_pycolmap_round_trip(model):
    cam = random_camera(model, make_rng(11), camera_id=5)
    pc = cam.to_pycolmap()
    assert pc.model.name == model and (pc.width, pc.height, pc.camera_id) == (cam.width, cam.height, 5)
    expected = np.array(cam.params)
    expected[[cam.param_names.index("cx"), cam.param_names.index("cy")]] += 0.5
    np.testing.assert_array_equal(np.asarray(pc.params), expected)
    back = Camera.from_pycolmap(pc)
    assert back.model == model and back.camera_id == 5
    np.testing.assert_allclose(back.params, cam.params, rtol=0, atol=1e-12)
    unset = pycolmap.Camera(model=model, width=cam.width, height=cam.height, params=np.asarray(pc.params))
    assert Camera.from_pycolmap(unset).camera_id == 1
    fisheye = pycolmap.Camera(model="OPENCV_FISHEYE", width=100, height=80, params=[90, 90, 50, 40, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="unsupported model 'OPENCV_FISHEYE'"):
        Camera.from_pycolmap(fisheye)


@pytest.mark.parametrize("model", MODELS)
def test_scaled_projection_follows_pixel_convention(model):
    for seed, factor in zip(SEEDS, (0.5, 0.25, 2.0, 1 / 3, 0.8, 1.5)):
        rng = make_rng(300 + seed)
        cam = random_camera(model, rng)
        small = cam.scaled(factor)
        xn = normalized_in_view(cam, rng)
        expected = (cam.img_from_normalized(xn) + 0.5) * factor - 0.5
        np.testing.assert_allclose(small.img_from_normalized(xn), expected, rtol=0, atol=1e-9)
        assert (small.width, small.height) == (round(cam.width * factor), round(cam.height * factor))
        np.testing.assert_allclose(small.cam_from_img(expected), xn, rtol=0, atol=1e-11)


@pytest.mark.parametrize("model", MODELS)
def test_scaled_by_half_equals_pycolmap_rescale(model):
    cam = random_camera(model, make_rng(17))  # all SIZES are even, so pycolmap's per-axis scale is exactly 0.5
    pc = cam.to_pycolmap()
    pc.rescale(0.5)
    theirs = Camera.from_pycolmap(pc)
    ours = cam.scaled(0.5)
    assert (ours.width, ours.height) == (theirs.width, theirs.height)
    np.testing.assert_allclose(ours.params, theirs.params, rtol=1e-15, atol=1e-12)


# ---------------------------------------------------------------------- undistortion


@pytest.mark.parametrize("model", MODELS)
def test_undistort_points_is_pinhole_projection_of_rays(model):
    rng = make_rng(21)
    cam = random_camera(model, rng)
    pinhole = cam.undistorted()
    assert pinhole.model == "PINHOLE" and (pinhole.width, pinhole.height) == (cam.width, cam.height)
    xy = pixels_in_image(cam, rng)
    und = cam.undistort_points(xy)
    np.testing.assert_allclose(und, pinhole.img_from_normalized(cam.cam_from_img(xy)), rtol=0, atol=1e-9)
    np.testing.assert_allclose(pinhole.cam_from_img(und), cam.cam_from_img(xy), rtol=0, atol=1e-12)
    np.testing.assert_allclose(cam.img_from_normalized(pinhole.cam_from_img(und)), xy, rtol=0, atol=1e-9)


@pytest.mark.parametrize("model", MODELS)
def test_undistortion_map_values(model):
    rng = make_rng(31)
    cam = random_camera(model, rng).scaled(0.25)
    map_x, map_y = cam.undistortion_maps()
    assert map_x.shape == map_y.shape == (cam.height, cam.width)
    assert map_x.dtype == map_y.dtype == np.float32
    rows, cols = rng.integers(0, cam.height, 300), rng.integers(0, cam.width, 300)
    rays = cam.undistorted().cam_from_img(np.c_[cols, rows].astype(np.float64))
    expected = cam.img_from_normalized(rays)
    got = np.c_[map_x[rows, cols], map_y[rows, cols]]
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-4)  # float32 resolution
    np.testing.assert_allclose(cam.undistort_points(got.astype(np.float64)), np.c_[cols, rows], rtol=0, atol=1e-3)


def render_dots(width: int, height: int, centres: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W) float32 image of Gaussian dots at ``centres : (N, 2)`` pixels (our convention)."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    d2 = (xs[..., None] - centres[:, 0]) ** 2 + (ys[..., None] - centres[:, 1]) ** 2
    return np.exp(-d2 / (2 * sigma**2)).sum(-1).astype(np.float32)


def centroids(image: np.ndarray, guesses: np.ndarray, radius: int) -> np.ndarray:
    """(N, 2) intensity centroids in square windows of half-size ``radius`` around ``guesses : (N, 2)``."""
    out = []
    for gx, gy in np.rint(guesses).astype(int):
        win = image[gy - radius : gy + radius + 1, gx - radius : gx + radius + 1].astype(np.float64)
        ys, xs = np.mgrid[gy - radius : gy + radius + 1, gx - radius : gx + radius + 1]
        out.append([(win * xs).sum() / win.sum(), (win * ys).sum() / win.sum()])
    return np.array(out)


@pytest.mark.parametrize(
    "params",
    [[300.0, 305.0, 161.0, 118.0, -0.25, 0.05, 2e-3, -1e-3], [280.0, 275.0, 155.0, 122.0, 0.1, -0.02, -1e-3, 2e-3]],
)
def test_undistortion_maps_move_dots_where_undistort_points_says(params):
    cam = Camera("OPENCV", 320, 240, params)
    gx, gy = np.meshgrid(np.linspace(30, 290, 6), np.linspace(30, 210, 5))
    distorted = cam.img_from_normalized(cam.undistorted().cam_from_img(np.c_[gx.ravel(), gy.ravel()]))
    image = render_dots(cam.width, cam.height, distorted, sigma=1.8)
    map_x, map_y = cam.undistortion_maps()
    warped = cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    expected = cam.undistort_points(distorted)
    np.testing.assert_allclose(expected, np.c_[gx.ravel(), gy.ravel()], rtol=0, atol=1e-9)
    found = centroids(warped, expected, radius=8)
    np.testing.assert_allclose(found, expected, rtol=0, atol=0.05)
    # the dots did move: in the distorted image they are off the grid by up to several pixels
    assert np.abs(distorted - expected).max() > 3.0


# ---------------------------------------------------------------------- cameras.txt


def test_read_real_lund_door():
    cams = read_cameras_txt(LUND_DOOR)
    assert list(cams) == [1]
    cam = cams[1]
    assert (cam.model, cam.width, cam.height, cam.camera_id) == ("SIMPLE_RADIAL", 1296, 1936, 1)
    np.testing.assert_array_equal(cam.params, [2435.38, 648 - 0.5, 968 - 0.5, -0.0336422])


def test_read_real_fountain():
    cams = read_cameras_txt(FOUNTAIN)
    cam = cams[1]
    assert (cam.model, cam.width, cam.height) == ("PINHOLE", 3072, 2048)
    np.testing.assert_array_equal(cam.params, [2759.48, 2764.16, 1520.69 - 0.5, 1006.81 - 0.5])


def test_write_read_round_trip(tmp_path):
    rng = make_rng(41)
    cams = {i: random_camera(model, rng, camera_id=i) for i, model in zip((7, 1, 3, 12, 4), MODELS)}
    path = tmp_path / "cameras.txt"
    path.write_text("old content\n")
    write_cameras_txt(path, cams)
    back = read_cameras_txt(path)
    assert list(back) == sorted(cams)
    for i, cam in cams.items():
        assert back[i] == cam  # repr() of floats round-trips exactly
    assert os.listdir(tmp_path) == ["cameras.txt"]  # no temporary file left behind
    lines = [l for l in path.read_text().splitlines() if not l.startswith("#")]
    first = lines[0].split()
    assert first[:4] == ["1", cams[1].model, str(cams[1].width), str(cams[1].height)]
    cx_col = 4 + cams[1].param_names.index("cx")
    assert float(first[cx_col]) == cams[1].params[cams[1].param_names.index("cx")] + 0.5


def test_write_real_file_round_trip(tmp_path):
    cams = read_cameras_txt(LUND_DOOR)
    write_cameras_txt(tmp_path / "c.txt", cams)
    data = [l.split() for l in (tmp_path / "c.txt").read_text().splitlines() if not l.startswith("#")]
    assert data[0][:4] == ["1", "SIMPLE_RADIAL", "1296", "1936"]
    np.testing.assert_array_equal([float(v) for v in data[0][4:]], [2435.38, 648, 968, -0.0336422])


def test_write_rejects_bad_input(tmp_path):
    cam = random_camera("PINHOLE", make_rng(0), camera_id=2)
    with pytest.raises(ValueError, match="differs from camera_id"):
        write_cameras_txt(tmp_path / "c.txt", {1: cam})
    with pytest.raises(ValueError, match="at least one camera"):
        write_cameras_txt(tmp_path / "c.txt", {})
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    ("body", "lineno", "message"),
    [
        ("1 FISHEYE 100 80 90 50 40\n", 3, "unknown model 'FISHEYE'"),
        ("1 PINHOLE 100 80 90 90 50\n", 3, "PINHOLE needs 4 params"),
        ("1 PINHOLE 100 80 90 90 50 40\n2 SIMPLE_RADIAL 100 80 90 50 abc 0.1\n", 4, "param cy is not a number: 'abc'"),
        ("x PINHOLE 100 80 90 90 50 40\n", 3, "CAMERA_ID is not an integer"),
        ("1 PINHOLE 100.5 80 90 90 50 40\n", 3, "WIDTH is not an integer"),
        ("1 PINHOLE 100 80 0 90 50 40\n", 3, "focal length must be > 0"),
        ("1 PINHOLE 100 80 90 90 50 nan\n", 3, "params must be finite"),
        ("1 PINHOLE\n", 3, "got 2 field(s)"),
        ("\n1 PINHOLE 100 80 90 90 50 40\n1 PINHOLE 100 80 90 90 50 40\n", 5, "camera id 1 appears twice"),
    ],
)
def test_bad_cameras_txt_names_file_and_line(tmp_path, body, lineno, message):
    path = tmp_path / "bad_cameras.txt"
    path.write_text("# comment\n# another\n" + body)
    with pytest.raises(ValueError, match=re.escape(f"{path}:{lineno}: ") + ".*" + re.escape(message)):
        read_cameras_txt(path)


def test_cameras_txt_without_cameras(tmp_path):
    path = tmp_path / "empty.txt"
    path.write_text("# only comments\n\n   \n")
    with pytest.raises(ValueError, match=re.escape(f"{path}: no cameras")):
        read_cameras_txt(path)
