"""Images that show the same thing twice: identical files and frames of a camera standing still.

A folder often holds the same photograph twice (a copy under another name) or, from a video or a
camera on a tripod, frames taken from one place. Such a pair has no baseline: its relative
orientation is a rotation at best, a triplet with it is degenerate, and a sequence breaks there.
One image of each group is kept (the first in the files' natural order) and the others are listed
in the report as duplicates of it, before any matching is done.

Each image gets a :class:`Fingerprint` while it is decoded: the SHA-256 of the file's bytes and a
thumbnail of its grey values (the larger side ``thumbnail_px``, area-averaged, so sensor noise is
averaged away). Two images are

- *identical* when their bytes are (same digest), whatever the names;
- *near-identical* when they have the same size and the image motion between them is at most
  ``max_motion_px`` pixels of the full-resolution image: the translation that phase correlation of
  the two thumbnails finds, plus the RMS motion left after it, estimated from the brightness
  constancy equation as ``sqrt(2 * sum(d^2) / sum(|grad|^2))`` over the thumbnail (``d`` the
  difference of the aligned thumbnails, normalized for gain and offset: an exposure change alone
  does not count as motion). Noise and lighting changes only raise the estimate, so the test errs
  towards keeping an image. A thumbnail without texture has no measurable motion and is kept.

Candidate pairs come from a cheap screening: the normalized cross-correlation of 32-pixel versions
of the thumbnails (all pairs of equal size, one matrix product), at least ``screen_ncc``.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from sfm.validation import at_least, in_range

log = logging.getLogger("sfm")

#: Larger side of the screening images, pixels.
_SCREEN_PX = 32


@dataclass(frozen=True)
class DuplicateOptions:
    """Options of :func:`find_duplicates`.

    Attributes
    ----------
    enabled : look for duplicates at all
    max_motion_px : near-identical: image motion at most this many full-resolution pixels
    screen_ncc : pairs whose 32-pixel versions correlate at least this much are checked closely
    thumbnail_px : larger side of the thumbnails the motion is measured on, pixels
    """

    enabled: bool = True
    max_motion_px: float = 1.0
    screen_ncc: float = 0.9
    thumbnail_px: int = 256

    def __post_init__(self) -> None:
        at_least("max_motion_px", self.max_motion_px, 0.0)
        in_range("screen_ncc", self.screen_ncc, -1.0, 1.0)
        at_least("thumbnail_px", self.thumbnail_px, 16)


@dataclass(frozen=True, eq=False)
class Fingerprint:
    """What :func:`find_duplicates` needs of an image.

    Attributes
    ----------
    digest : SHA-256 of the file's bytes (hex)
    shape : (H, W) of the decoded image
    thumbnail : (h, w) float32 grey values, the larger side at most ``thumbnail_px``
    """

    digest: str
    shape: tuple[int, int]
    thumbnail: np.ndarray


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def _shrink(gray: np.ndarray, side: int) -> np.ndarray:
    h, w = gray.shape
    scale = min(1.0, side / max(h, w))
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    a = np.asarray(gray, dtype=np.float32)
    return a.copy() if size == (w, h) else cv2.resize(a, size, interpolation=cv2.INTER_AREA)


def fingerprint(path: str | Path, gray: np.ndarray, options: DuplicateOptions | None = None) -> Fingerprint:
    """The :class:`Fingerprint` of the image file ``path`` whose grey values are ``gray`` ((H, W))."""
    opt = DuplicateOptions() if options is None else options
    return Fingerprint(file_digest(path), tuple(gray.shape), _shrink(gray, opt.thumbnail_px))


def _normalized(a: np.ndarray) -> np.ndarray | None:
    a = np.asarray(a, dtype=np.float64)
    a = a - a.mean()
    s = a.std()
    return a / s if s > 1e-9 else None


def image_motion(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """``(translation, residual)``: the motion between two thumbnails of one size in their pixels,
    the global translation by phase correlation and the RMS motion left after it (see the module
    docstring; ``inf`` where either has no texture)."""
    na, nb = _normalized(a), _normalized(b)
    if na is None or nb is None or na.shape != nb.shape or min(na.shape) < 8:
        return float("inf"), float("inf")
    window = cv2.createHanningWindow(na.shape[::-1], cv2.CV_64F)
    (dx, dy), _ = cv2.phaseCorrelate(na, nb, window)
    shift = float(np.hypot(dx, dy))
    h, w = na.shape
    warp = np.array([[1.0, 0.0, -dx], [0.0, 1.0, -dy]])
    nb = cv2.warpAffine(nb, warp, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    m = int(np.ceil(shift)) + 2
    if h <= 2 * m + 4 or w <= 2 * m + 4:
        return shift, float("inf")
    na, nb = na[m:-m, m:-m], nb[m:-m, m:-m]
    na, nb = _normalized(na), _normalized(nb)
    if na is None or nb is None:
        return shift, float("inf")
    gy, gx = np.gradient(0.5 * (na + nb))
    energy = float(np.sum(gx * gx + gy * gy))
    if energy <= 1e-12:
        return shift, float("inf")
    return shift, float(np.sqrt(2.0 * np.sum((na - nb) ** 2) / energy))


def _screen(prints: Sequence[Fingerprint]) -> np.ndarray:
    """(n, n) normalized cross-correlation of the 32-pixel versions (-inf between other sizes)."""
    n = len(prints)
    out = np.full((n, n), -np.inf)
    groups: dict[tuple, list[int]] = {}
    for k, p in enumerate(prints):
        groups.setdefault(p.shape, []).append(k)
    for members in groups.values():
        if len(members) < 2:
            continue
        small = [_shrink(prints[k].thumbnail, _SCREEN_PX) for k in members]
        if len({a.shape for a in small}) != 1:
            continue
        vecs = np.stack([np.zeros(a.size) if (v := _normalized(a)) is None else v.ravel() / np.sqrt(a.size)
                         for a in small])
        ncc = vecs @ vecs.T
        out[np.ix_(members, members)] = ncc
    return out


def find_duplicates(names: Sequence[str], prints: Sequence[Fingerprint],
                    options: DuplicateOptions | None = None) -> dict[int, dict]:
    """The images to leave out as duplicates: ``{index: {"of": name, "why": ..., ...}}``.

    ``names`` and ``prints`` are in the files' order; of each group of duplicates the first is
    kept and the others name it (``of``). ``why`` is ``"identical bytes"`` or ``"near-identical"``
    with the measured ``motion_px`` (full-resolution pixels) and the screening correlation."""
    opt = DuplicateOptions() if options is None else options
    out: dict[int, dict] = {}
    if not opt.enabled or len(prints) < 2:
        return out
    first_of: dict[str, int] = {}
    for j, p in enumerate(prints):
        if p.digest in first_of:
            out[j] = {"of": names[first_of[p.digest]], "why": "identical bytes"}
        else:
            first_of[p.digest] = j
    ncc = _screen(prints)
    for j in range(len(prints)):
        if j in out:
            continue
        for i in np.flatnonzero(ncc[:j, j] >= opt.screen_ncc):
            i = int(i)
            if i in out:
                continue
            a, b = prints[i], prints[j]
            scale = max(a.shape) / max(a.thumbnail.shape)  # full-resolution pixels per thumbnail pixel
            shift, residual = image_motion(a.thumbnail, b.thumbnail)
            motion = (shift + residual) * scale
            if motion <= opt.max_motion_px:
                out[j] = {"of": names[i], "why": "near-identical", "motion_px": round(motion, 3),
                          "translation_px": round(shift * scale, 3), "screen_ncc": round(float(ncc[i, j]), 4)}
                break
    for j, entry in sorted(out.items()):
        log.warning("%s: left out as a duplicate of %s (%s%s)", names[j], entry["of"], entry["why"],
                    f", image motion {entry['motion_px']} px" if "motion_px" in entry else "")
    return out
