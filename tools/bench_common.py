"""Shared pieces of the benchmarks in ``tools/``: data sets, ground truth, SIFT, pose errors.

Data sets
    The real image sets live in ``/work/shared/datasets/<set>/`` (see its README): ``images/``,
    ``cameras.txt`` (COLMAP text, one shared camera) and, for the sets with reference poses,
    ``gt/`` (a COLMAP text model, images matched by file name). :func:`load_dataset` reads one
    set and raises :class:`DatasetError` with a readable message when it is missing or broken.

Correspondences
    OpenCV SIFT (:class:`SiftParams`) on the full-resolution grey image, then a 2-nearest-neighbour
    ratio test with an exact (brute-force L2) matcher. Keypoints are in our pixel convention
    already (OpenCV puts the centre of the top-left pixel at (0, 0), as :mod:`sfm.conventions`).
    Features and matches are cached as ``.npz`` per set under the cache folder, keyed by the image
    file names and sizes, the SIFT parameters and the OpenCV version, so reruns skip extraction.
    :func:`undistorted_correspondences` maps raw keypoints to the undistorted pixels of the pinhole
    camera ``K`` of the set (identical up to rounding for PINHOLE sets).

Errors
    :func:`pose_errors_deg`: rotation error = angle of ``R_est R_true^T``; translation error =
    angle between the estimated and true translation directions (0..180, sign not folded).
    A missing estimate counts as 180 deg for both.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from sfm.geometry.camera import Camera, read_cameras_txt
from sfm.geometry.rigid import Rigid3, angle_between_deg, rotation_angle_deg

#: Where the shared real image sets are.
DATASETS_ROOT = Path("/work/shared/datasets")

#: Default folder of the feature and match caches.
DEFAULT_CACHE = Path("~/.cache/mayer-sfm/bench").expanduser()

#: The sets with ground-truth (or reference) poses, in the order the benchmarks report them.
GT_SETS: tuple[str, ...] = (
    "strecha_fountain-P11",
    "strecha_Herz-Jesus-P8",
    "strecha_entry-P10",
    "middlebury_templeSparseRing",
    "middlebury_dinoSparseRing",
    "kitti_snippet1",
    "gtsfm_lund_door",
)

#: Image file extensions considered part of a set.
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".ppm", ".pgm", ".bmp")

#: An error counted for a pose that a method did not return, in degrees.
FAILURE_ERROR_DEG = 180.0


class DatasetError(Exception):
    """A data set folder is missing or unreadable; the message says which file and why."""


def log(message: str) -> None:
    """Write a progress or warning line to stderr (stdout is reserved for results)."""
    print(message, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Dataset:
    """One image set with its intrinsics and reference poses.

    Attributes
    ----------
    name : folder name under the data set root
    root : the set's folder
    image_names : file names in ``images/`` sorted by name
    camera : the shared camera of ``cameras.txt`` (may have distortion)
    pinhole : PINHOLE camera with the same ``K`` and no distortion; the camera of
        :func:`undistorted_correspondences`
    cam_from_world : image file name -> reference pose, for the images that have one
    """

    name: str
    root: Path
    image_names: tuple[str, ...]
    camera: Camera
    pinhole: Camera
    cam_from_world: dict[str, Rigid3]

    @property
    def image_paths(self) -> list[Path]:
        return [self.root / "images" / n for n in self.image_names]

    def consecutive_pairs(self) -> list[tuple[int, int]]:
        """Pairs ``(i, i + 1)`` of indices into :attr:`image_names` where both have a reference pose."""
        return [
            (i, i + 1)
            for i in range(len(self.image_names) - 1)
            if self.image_names[i] in self.cam_from_world and self.image_names[i + 1] in self.cam_from_world
        ]

    def relative_pose(self, i: int, j: int) -> Rigid3:
        """Reference ``cam_j_from_cam_i`` of two image indices."""
        return relative_pose(self.cam_from_world[self.image_names[i]], self.cam_from_world[self.image_names[j]])


def relative_pose(cam1_from_world: Rigid3, cam2_from_world: Rigid3) -> Rigid3:
    """``cam2_from_cam1 = cam2_from_world * cam1_from_world^-1``."""
    return cam2_from_world * cam1_from_world.inverse()


def discover_sets(root: Path = DATASETS_ROOT) -> list[str]:
    """Names of the folders under ``root`` that have a ``gt/`` folder, sorted by name."""
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / "gt").is_dir())


def read_gt_poses(gt_dir: Path) -> dict[str, Rigid3]:
    """Reference ``cam_from_world`` by image file name from a COLMAP model folder."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(gt_dir))
    return {im.name: Rigid3.from_pycolmap(im.cam_from_world()) for im in rec.images.values()}


def load_dataset(name: str, root: Path = DATASETS_ROOT) -> Dataset:
    """Read the set ``root/name``: image list, ``cameras.txt`` and ``gt/``.

    Raises
    ------
    DatasetError
        The folder, its images, its ``cameras.txt`` (exactly one camera) or its ``gt/`` model is
        missing or unreadable, or no two images share the reference.
    """
    folder = root / name
    if not folder.is_dir():
        raise DatasetError(f"{name}: no folder {folder}")
    image_dir = folder / "images"
    if not image_dir.is_dir():
        raise DatasetError(f"{name}: no images/ folder in {folder}")
    image_names = tuple(sorted(p.name for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS))
    if len(image_names) < 2:
        raise DatasetError(f"{name}: fewer than 2 images in {image_dir}")
    cameras_txt = folder / "cameras.txt"
    if not cameras_txt.is_file():
        raise DatasetError(f"{name}: no cameras.txt in {folder}")
    try:
        cameras = read_cameras_txt(cameras_txt)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{name}: cannot read {cameras_txt}: {exc}") from exc
    if len(cameras) != 1:
        raise DatasetError(f"{name}: {cameras_txt} has {len(cameras)} cameras, expected exactly one shared camera")
    camera = next(iter(cameras.values()))
    gt_dir = folder / "gt"
    if not gt_dir.is_dir():
        raise DatasetError(f"{name}: no gt/ folder (reference poses) in {folder}")
    try:
        poses = read_gt_poses(gt_dir)
    except Exception as exc:  # pycolmap raises its own exception types for unreadable models
        raise DatasetError(f"{name}: cannot read the reference model {gt_dir}: {exc}") from exc
    dataset = Dataset(name, folder, image_names, camera, camera.undistorted(), poses)
    if not dataset.consecutive_pairs():
        raise DatasetError(f"{name}: no two consecutive images of {image_dir} have reference poses in {gt_dir}")
    return dataset


@dataclass(frozen=True)
class SiftParams:
    """OpenCV SIFT and ratio-test settings (OpenCV's defaults except ``nfeatures``).

    Attributes
    ----------
    nfeatures : cap on features per image (the strongest are kept)
    contrast_threshold, edge_threshold, sigma, n_octave_layers : as ``cv2.SIFT_create``
    ratio : Lowe's ratio test, keep a match if ``d1 < ratio * d2``
    """

    nfeatures: int = 8000
    contrast_threshold: float = 0.04
    edge_threshold: float = 10.0
    sigma: float = 1.6
    n_octave_layers: int = 3
    ratio: float = 0.8

    def feature_fields(self) -> dict:
        """The parameters that determine the features (not the matching)."""
        return {
            "nfeatures": self.nfeatures,
            "contrast_threshold": self.contrast_threshold,
            "edge_threshold": self.edge_threshold,
            "sigma": self.sigma,
            "n_octave_layers": self.n_octave_layers,
            "opencv": cv2.__version__,
        }

    def create(self) -> cv2.SIFT:
        return cv2.SIFT_create(
            nfeatures=self.nfeatures,
            nOctaveLayers=self.n_octave_layers,
            contrastThreshold=self.contrast_threshold,
            edgeThreshold=self.edge_threshold,
            sigma=self.sigma,
        )


def read_gray(path: Path) -> np.ndarray:
    """The image at ``path`` as uint8 grey ``(H, W)``; :class:`DatasetError` if unreadable."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise DatasetError(f"cannot read image {path}")
    return image


def extract_sift(image: np.ndarray, params: SiftParams) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints and descriptors of a grey image.

    Returns
    -------
    xy : (N, 2) keypoint positions, pixels (top-left pixel centre at 0)
    descriptors : (N, 128) uint8 (OpenCV's float SIFT values are integers 0..255)
    """
    keypoints, desc = params.create().detectAndCompute(image, None)
    if not keypoints:
        return np.zeros((0, 2)), np.zeros((0, 128), np.uint8)
    xy = np.array([kp.pt for kp in keypoints], dtype=np.float64)
    return xy, np.asarray(desc).astype(np.uint8)


def match_ratio(desc1: np.ndarray, desc2: np.ndarray, ratio: float, mutual: bool = False) -> np.ndarray:
    """Exact 2-NN matching (L2) from image 1 to image 2 with Lowe's ratio test.

    Parameters
    ----------
    desc1, desc2 : (N1, 128), (N2, 128) descriptors
    ratio : keep a match if its distance is below ``ratio`` times the second best
    mutual : also require that the match of ``i1`` is ``i2``'s nearest neighbour in image 1

    Returns
    -------
    (M, 2) int64 index pairs ``(i1, i2)`` into the two descriptor arrays
    """
    if len(desc1) == 0 or len(desc2) < 2:
        return np.zeros((0, 2), np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    d1, d2 = desc1.astype(np.float32), desc2.astype(np.float32)
    knn = matcher.knnMatch(d1, d2, k=2)
    kept = [(m[0].queryIdx, m[0].trainIdx) for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    pairs = np.array(kept, dtype=np.int64).reshape(-1, 2)
    if mutual and len(pairs):
        nearest = np.array([(m.queryIdx, m.trainIdx) for m in matcher.match(d2, d1)], dtype=np.int64).reshape(-1, 2)
        back = np.full(len(d2), -1, np.int64)
        back[nearest[:, 0]] = nearest[:, 1]
        pairs = pairs[back[pairs[:, 1]] == pairs[:, 0]]
    return pairs


def _digest(payload: dict) -> str:
    return hashlib.sha1(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``path`` atomically (a crash leaves no half-written cache file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _load_npz(path: Path) -> dict[str, np.ndarray] | None:
    """The arrays of a cache file, or None when it is absent or unreadable."""
    if not path.is_file():
        return None
    try:
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        log(f"ignoring unreadable cache file {path}: {exc}")
        return None


def _features_key(dataset: Dataset, params: SiftParams) -> str:
    files = [(p.name, p.stat().st_size) for p in dataset.image_paths]
    return _digest({"set": dataset.name, "images": files, "sift": params.feature_fields()})


def load_features(
    dataset: Dataset, params: SiftParams, cache_dir: Path
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """SIFT of every image of the set, from the cache or extracted (then cached).

    Returns
    -------
    xy : per image, (N_i, 2) keypoints, raw pixels
    descriptors : per image, (N_i, 128) uint8
    """
    path = cache_dir / dataset.name / f"features-{_features_key(dataset, params)}.npz"
    cached = _load_npz(path)
    n = len(dataset.image_names)
    if cached is not None and all(f"xy_{i}" in cached and f"desc_{i}" in cached for i in range(n)):
        log(f"{dataset.name}: SIFT features from cache {path}")
        return [cached[f"xy_{i}"] for i in range(n)], [cached[f"desc_{i}"] for i in range(n)]
    xy, desc = [], []
    start = time.perf_counter()
    for image_path in tqdm(dataset.image_paths, desc=f"{dataset.name} SIFT", file=sys.stderr, leave=False):
        image = read_gray(image_path)
        if image.shape != (dataset.camera.height, dataset.camera.width):
            raise DatasetError(
                f"{dataset.name}: {image_path.name} is {image.shape[1]}x{image.shape[0]}, "
                f"cameras.txt says {dataset.camera.width}x{dataset.camera.height}"
            )
        p, d = extract_sift(image, params)
        xy.append(p)
        desc.append(d)
    elapsed = time.perf_counter() - start
    log(f"{dataset.name}: SIFT on {n} images in {elapsed:.1f} s ({elapsed / n:.2f} s per image), "
        f"median {int(np.median([len(p) for p in xy]))} features per image")
    _save_npz(path, {**{f"xy_{i}": p for i, p in enumerate(xy)}, **{f"desc_{i}": d for i, d in enumerate(desc)}})
    return xy, desc


def load_correspondences(
    dataset: Dataset, pairs: list[tuple[int, int]], params: SiftParams, cache_dir: Path, mutual: bool = False
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Ratio-test SIFT correspondences of image index pairs, from the cache or computed (then cached).

    With ``mutual`` a match must also be the nearest neighbour in the other direction
    (:func:`match_ratio`); such matches are cached under their own key.

    The cache file holds, per pair ``(i, j)``, the matched keypoints ``x1_i_j``, ``x2_i_j`` and their
    indices ``idx_i_j`` (M, 2) into the features of the two images.

    Returns
    -------
    per pair ``(i, j)``: ``(x_i, x_j)``, each (M, 2) raw pixels of images ``i`` and ``j``
    """
    payload = {"features": _features_key(dataset, params), "ratio": params.ratio, "pairs": pairs}
    key = _digest({**payload, "mutual": True} if mutual else payload)
    path = cache_dir / dataset.name / f"matches-{key}.npz"
    cached = _load_npz(path)
    if cached is not None and all(f"x1_{i}_{j}" in cached and f"x2_{i}_{j}" in cached for i, j in pairs):
        log(f"{dataset.name}: correspondences from cache {path}")
        return [(cached[f"x1_{i}_{j}"], cached[f"x2_{i}_{j}"]) for i, j in pairs]
    xy, desc = load_features(dataset, params, cache_dir)
    start = time.perf_counter()
    arrays: dict[str, np.ndarray] = {}
    for i, j in tqdm(pairs, desc=f"{dataset.name} matching", file=sys.stderr, leave=False):
        idx = match_ratio(desc[i], desc[j], params.ratio, mutual)
        arrays[f"idx_{i}_{j}"] = idx
        arrays[f"x1_{i}_{j}"] = xy[i][idx[:, 0]]
        arrays[f"x2_{i}_{j}"] = xy[j][idx[:, 1]]
    log(f"{dataset.name}: matched {len(pairs)} pairs in {time.perf_counter() - start:.1f} s")
    _save_npz(path, arrays)
    return [(arrays[f"x1_{i}_{j}"], arrays[f"x2_{i}_{j}"]) for i, j in pairs]


def undistorted_correspondences(camera: Camera, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Raw pixels of ``camera`` -> pixels of ``camera.undistorted()``, for both images of a pair.

    Parameters
    ----------
    camera : the camera of both images
    x1, x2 : (M, 2) matched raw pixels

    Returns
    -------
    (M', 2) each, undistorted pixels; rows where the distortion cannot be inverted are dropped
    """
    u1, u2 = camera.undistort_points(x1), camera.undistort_points(x2)
    keep = np.isfinite(u1).all(axis=1) & np.isfinite(u2).all(axis=1)
    return u1[keep], u2[keep]


def is_usable(estimate: Rigid3 | None) -> bool:
    """Whether an estimated relative pose exists and has a translation direction (non-zero ``t``)."""
    return estimate is not None and bool(np.linalg.norm(estimate.translation) > 0)


def pose_errors_deg(estimate: Rigid3 | None, truth: Rigid3) -> tuple[float, float]:
    """Rotation and translation-direction errors of a relative pose, in degrees.

    Parameters
    ----------
    estimate : estimated ``cam2_from_cam1`` (translation up to scale), or None for a failure
    truth : reference ``cam2_from_cam1``

    Returns
    -------
    rotation error : angle of ``R_est R_true^T``, 0..180
    translation error : angle between ``t_est`` and ``t_true``, 0..180 (no sign folding);
        both are :data:`FAILURE_ERROR_DEG` for a failure or a zero estimated translation
    """
    if not is_usable(estimate):
        return FAILURE_ERROR_DEG, FAILURE_ERROR_DEG
    rot = float(rotation_angle_deg(estimate.rotation, truth.rotation))
    trans = float(angle_between_deg(estimate.translation, truth.translation))
    return rot, trans


def colmap_reconstruct(images: Path, camera: Camera, folder: Path) -> tuple[list, float]:
    """COLMAP (pycolmap) on ``images`` with the known intrinsics held fixed, into ``folder`` (emptied first).

    Delegates to :func:`sfm.colmap_reference.colmap_reconstruct` with its default options (SIFT,
    exhaustive matching up to 100 images, sequential above, incremental mapping, seed 0; COLMAP's
    log in ``folder/colmap.log``; ``folder/colmap_run.json`` records the options and the timings
    per stage, which ``sfm compare --colmap folder`` reads). Returns all its models, most
    registered images first, and the wall time (empty list when COLMAP made no model).
    """
    import shutil

    from sfm.colmap_reference import colmap_reconstruct as run_colmap

    shutil.rmtree(folder, ignore_errors=True)
    run = run_colmap(images, folder, camera)
    if not run.success:
        log(f"COLMAP on {images}: {run.message}")
    return run.models, run.timings["total"]
