"""Model, point cloud and report files: readable by pycolmap and Open3D, in COLMAP's convention."""

import json

import numpy as np
import open3d as o3d
import pycolmap
import pytest

from sfm.bundle import problem_from_scene
from sfm.outputs import point_colors, write_colmap_model, write_ply, write_report
from sfm.synthetic import SceneOptions, make_scene


@pytest.fixture(scope="module")
def problem():
    scene = make_scene(SceneOptions(n_cameras=4, n_points=50, noise_px=0.0), np.random.default_rng(0))
    return problem_from_scene(scene, noise_free=True)


def test_colmap_model_round_trip(tmp_path, problem):
    names = [f"img_{v}.jpg" for v in range(problem.n_images)]
    colors = np.tile(np.array([[10, 200, 30]], np.uint8), (problem.n_points, 1))
    out = write_colmap_model(tmp_path / "sparse" / "0", problem, names, colors)
    assert {"cameras.bin", "images.bin", "points3D.bin"} <= {p.name for p in out.iterdir()}
    rec = pycolmap.Reconstruction(str(out))
    assert rec.num_reg_images() == problem.n_images and rec.num_points3D() == problem.n_points
    assert sorted(im.name for im in rec.images.values()) == sorted(names)
    assert (rec.points3D[1].color == [10, 200, 30]).all()
    # noise-free observations: COLMAP reprojects them with zero error (its pixel convention applied)
    assert rec.compute_mean_reprojection_error() < 1e-6
    # a second write replaces the model folder whole
    write_colmap_model(out, problem, names)
    assert pycolmap.Reconstruction(str(out)).num_points3D() == problem.n_points
    assert sorted(p.name for p in (tmp_path / "sparse").iterdir()) == ["0"]


def test_colours_from_images(problem):
    images = [np.full((768, 1024, 3), 40 * (v + 1), np.uint8) for v in range(problem.n_images)]
    colors = point_colors(problem, images)
    counts = np.zeros((problem.n_points, problem.n_images))
    np.add.at(counts, (problem.point_index, problem.image_index), 1)
    expected = (counts * 40 * (np.arange(problem.n_images) + 1)).sum(1) / counts.sum(1)
    np.testing.assert_allclose(colors[:, 0], np.rint(expected), atol=0.5)


def test_ply_and_report(tmp_path):
    pts = np.random.default_rng(1).normal(size=(100, 3))
    col = np.random.default_rng(2).integers(0, 256, (100, 3)).astype(np.uint8)
    path = write_ply(tmp_path / "points.ply", pts, col)
    cloud = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(cloud.points), pts, atol=1e-6)
    np.testing.assert_allclose(np.asarray(cloud.colors) * 255, col, atol=0.51)
    assert path.read_bytes().startswith(b"ply\nformat binary")
    rep = write_report(tmp_path / "report.json", {"sigma0": np.float64(0.3), "bad": float("nan"), "n": np.int64(3),
                                                   "a": np.arange(3)})
    assert json.loads(rep.read_text()) == {"sigma0": 0.3, "bad": None, "n": 3, "a": [0, 1, 2]}
