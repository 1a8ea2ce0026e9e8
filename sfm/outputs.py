"""The files a reconstruction is delivered in: COLMAP binary model, coloured PLY, JSON report.

Everything is written through :func:`sfm.io_utils.atomic_path`: a model folder, a PLY or a
report is either complete or not there (an older one stays until the new one is whole).
Pixels and principal points move to COLMAP's convention (+0.5) only here, in the conversion.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from sfm.bundle.colmap_io import to_pycolmap
from sfm.bundle.problem import BundleProblem
from sfm.io_utils import atomic_path, write_text_atomic


def point_colors(problem: BundleProblem, images: Sequence[np.ndarray]) -> np.ndarray:
    """Mean RGB colour of each point over its observations (nearest pixel).

    Parameters
    ----------
    problem : the model; observation ``i`` of image ``image_index[i]`` at ``pixels[i]``
    images : per image of the problem, an ``(H, W, 3)`` uint8 RGB image

    Returns
    -------
    (P, 3) uint8
    """
    if len(images) != problem.n_images:
        raise ValueError(f"images: expected {problem.n_images} images, got {len(images)}")
    rgb = np.zeros((problem.n_observations, 3))
    for v, image in enumerate(images):
        obs = np.flatnonzero(problem.image_index == v)
        h, w = image.shape[:2]
        cols = np.clip(np.rint(problem.pixels[obs, 0]).astype(np.int64), 0, w - 1)
        rows = np.clip(np.rint(problem.pixels[obs, 1]).astype(np.int64), 0, h - 1)
        rgb[obs] = image[rows, cols, :3]
    sums = np.zeros((problem.n_points, 3))
    np.add.at(sums, problem.point_index, rgb)
    counts = np.bincount(problem.point_index, minlength=problem.n_points)[:, None]
    return np.clip(np.rint(sums / np.maximum(counts, 1)), 0, 255).astype(np.uint8)


def to_colmap_model(problem: BundleProblem, image_names: Sequence[str], colors: np.ndarray | None = None):
    """The model as a ``pycolmap.Reconstruction`` with the images' file names and point colours."""
    if len(image_names) != problem.n_images:
        raise ValueError(f"image_names: expected {problem.n_images} names, got {len(image_names)}")
    rec = to_pycolmap(problem, drop_covariances=True)
    for v, name in enumerate(image_names):
        rec.images[v + 1].name = str(name)
    if colors is not None:
        colors = np.asarray(colors, dtype=np.uint8)
        if colors.shape != (problem.n_points, 3):
            raise ValueError(f"colors: expected shape ({problem.n_points}, 3), got {colors.shape}")
        for p in range(problem.n_points):
            rec.points3D[p + 1].color = colors[p]
    rec.update_point_3d_errors()
    return rec


def write_colmap_model(folder: str | Path, problem: BundleProblem, image_names: Sequence[str],
                       colors: np.ndarray | None = None) -> Path:
    """Write ``cameras.bin``, ``images.bin``, ``points3D.bin`` (and rigs, frames) into ``folder``."""
    rec = to_colmap_model(problem, image_names, colors)
    with atomic_path(folder, directory=True) as tmp:
        rec.write_binary(str(tmp))
    return Path(folder)


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """A binary PLY point cloud (Open3D) with optional uint8 RGB colours."""
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape:
            raise ValueError(f"colors: expected shape {points.shape}, got {colors.shape}")
        cloud.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False, compressed=False):
            raise OSError(f"{path}: Open3D could not write the point cloud")
    return Path(path)


def _jsonable(value):
    """Numbers, arrays and paths as JSON values; NaN and infinities as null."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, Path):
        return str(value)
    return value


def write_report(path: str | Path, report: dict) -> Path:
    """The report as indented JSON (NaN and infinities written as null)."""
    write_text_atomic(path, json.dumps(_jsonable(report), indent=2) + "\n")
    return Path(path)
