"""The images and their features on disk for the length of a run, memory-mapped where they are used.

``sfm reconstruct`` would otherwise hold every decoded image and its pyramid in memory from the
first stage to the last: about 150 MB per 6-Mpixel image (grey values in float64, the colours, the
coarser levels), so that a few hundred photographs of a 24-Mpixel camera fill a 24 GB machine.
Instead each image is decoded by a worker, written here (grey values, colours, pyramid levels,
one ``.npy`` file each) and opened again with ``numpy.load(mmap_mode="r")``: the arrays are views
of the files, their pages are read on first use and shared by every process that maps them, and
the operating system drops them again under memory pressure. A pair task then names its two
images by their (small, picklable) :class:`StoredFeatures` and maps just those two
(:func:`opened` keeps the last few mapped in each process).

The values are those of :func:`matching.image_io.load_image` and
:func:`matching.pairs.prepare_image` bit for bit (``.npy`` files hold the arrays exactly).
Each file is written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from matching.foerstner import Points
from matching.image_io import Image
from matching.pairs import ImageFeatures
from matching.pyramid import Pyramid

#: Features kept mapped per process by :func:`opened` (a pair task needs two; the sequence
#: order visits each image in a few consecutive pairs).
OPENED_MAX = 8


def _save(path: Path, array: np.ndarray) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.save(fh, np.ascontiguousarray(array), allow_pickle=False)
    os.replace(tmp, path)


def _map(path: Path) -> np.ndarray:
    """The array of ``path`` as a read-only plain ndarray view of the memory-mapped file."""
    return np.asarray(np.load(path, mmap_mode="r", allow_pickle=False))


@dataclass(frozen=True)
class StoredImage:
    """A decoded image in the store: ``folder/key.gray.npy`` ((H, W) float64) and
    ``folder/key.color.npy`` ((H, W, 3) uint8), and what :class:`matching.image_io.Image` says of it."""

    folder: Path
    key: str
    source: Path
    shape: tuple[int, int]
    bit_depth: int
    orientation_applied: int

    def file(self, what: str) -> Path:
        """The file of ``what`` (``gray``, ``color``, ``level<l>``) of this image."""
        return self.folder / f"{self.key}.{what}.npy"

    def open(self) -> Image:
        """The :class:`matching.image_io.Image`, its arrays mapped from the files (read-only)."""
        return Image(gray=_map(self.file("gray")), color=_map(self.file("color")), path=self.source,
                     bit_depth=self.bit_depth, orientation_applied=self.orientation_applied)


@dataclass(frozen=True)
class StoredFeatures:
    """The features of a :class:`StoredImage`: pyramid levels 1.. in ``folder/key.level<l>.npy``
    (level 0 is the image's grey file), the Förstner points of every level (held here, small) and the
    seconds :func:`matching.pairs.prepare_image` took."""

    image: StoredImage
    levels: int
    sigma: float
    points: tuple[Points, ...]
    seconds: float

    def open(self) -> ImageFeatures:
        """The :class:`matching.pairs.ImageFeatures`, every pyramid level mapped from its file."""
        img = self.image
        levels = (_map(img.file("gray")), *(_map(img.file(f"level{lv}")) for lv in range(1, self.levels)))
        return ImageFeatures(Pyramid(levels, self.sigma), self.points, self.seconds)


def store_image(folder: str | os.PathLike, key: str, image: Image) -> StoredImage:
    """Write ``image`` into the store ``folder`` under ``key`` (a file-name stem)."""
    stored = StoredImage(Path(folder), key, Path(image.path), tuple(image.gray.shape), image.bit_depth,
                         image.orientation_applied)
    _save(stored.file("gray"), np.asarray(image.gray, dtype=np.float64))
    _save(stored.file("color"), np.asarray(image.color, dtype=np.uint8))
    return stored


def store_features(stored: StoredImage, features: ImageFeatures) -> StoredFeatures:
    """Write the pyramid levels 1.. of ``features`` (of the image ``stored``) beside it."""
    if features.shape != stored.shape:
        raise ValueError(f"features: of an image of {features.shape}, the stored image is {stored.shape}")
    for level in range(1, len(features.pyramid)):
        _save(stored.file(f"level{level}"), features.pyramid[level])
    return StoredFeatures(stored, len(features.pyramid), features.pyramid.sigma, tuple(features.points),
                          features.seconds)


_OPENED: OrderedDict[tuple[str, str], ImageFeatures] = OrderedDict()


def opened(entry: StoredFeatures) -> ImageFeatures:
    """``entry.open()``, kept for the next call in this process (the last :data:`OPENED_MAX`), so
    that the correlation patches it caches are computed once per process and image."""
    key = (str(entry.image.folder), entry.image.key)
    features = _OPENED.pop(key, None)
    if features is None:
        features = entry.open()
    _OPENED[key] = features
    while len(_OPENED) > OPENED_MAX:
        _OPENED.popitem(last=False)
    return features


def forget(folder: str | os.PathLike) -> None:
    """Drop this process's mapped features of the store ``folder`` (before it is removed)."""
    for key in [k for k in _OPENED if k[0] == str(Path(folder))]:
        del _OPENED[key]
