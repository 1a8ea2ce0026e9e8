"""Gaussian image pyramids in our pixel convention.

Level 0 is the original image; level ``l + 1`` is level ``l`` low-passed and subsampled by 2.
The low-pass is a Gaussian of standard deviation ``sqrt(sigma**2 - 1/4)`` followed by the mean
of each 2 x 2 block (a box of variance 1/4 per axis), so that the whole anti-aliasing filter
has the standard deviation ``sigma`` (default 1.0, in pixels of the finer level, the same as
the 5-tap binomial kernel of Burt and Adelson used by ``cv2.pyrDown``). The 2 x 2 block
``(2i, 2i + 1)`` becomes pixel ``i``: unlike ``cv2.pyrDown``, whose pixel ``i`` is centred on
the finer pixel ``2i`` (a shift of a quarter of a coarse pixel), the centre of coarse pixel
``i`` is at finer coordinate ``2i + 0.5``, so with the centre of the top-left pixel at
(0, 0) on every level (see :mod:`sfm.conventions`)::

    x_l = (x_0 + 0.5) / 2**l - 0.5          (same for y)

An odd last row or column is dropped before the block mean (``H_{l+1} = H_l // 2``).

Noise: white noise of standard deviation ``s`` on level 0 is, on level ``l``, stationary
correlated noise; :func:`noise_kernel` gives the 1-D kernel ``k_l`` with which it equals white
noise of standard deviation ``s`` on the level-``l`` grid filtered by ``k_l (x) k_l`` (the
pyramid is separable), so that noise propagation on a level can use the level-0 noise.

Number of levels: halve while the next level's geometric-mean side ``sqrt(H * W)`` is at
least ``top_size / sqrt(2)``; the top level is then within a factor of about ``sqrt(2)`` of
``top_size x top_size`` pixels in area-equivalent side (Mayer extracts points "at a resolution
of about 100 x 100 pixels"). Examples with the default ``top_size = 100``: 3072 x 2048 gives 6
levels up to 96 x 64, 640 x 480 gives 3 levels up to 160 x 120.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from numbers import Integral

import cv2
import numpy as np
from scipy.ndimage import convolve1d

from sfm.validation import as_points, positive

#: Default size of the top level, pixels (geometric-mean side).
DEFAULT_TOP_SIZE = 100.0
#: Default standard deviation of the anti-aliasing filter, pixels of the finer level.
DEFAULT_SIGMA = 1.0
#: Variance per axis of the 2 x 2 block mean, pixels^2 of the finer level.
_BOX_VARIANCE = 0.25


@dataclass(frozen=True)
class Pyramid:
    """An image pyramid.

    Attributes
    ----------
    levels : tuple of (H_l, W_l) float64 arrays (read-only), level 0 = the original image
    sigma : standard deviation of the anti-aliasing filter of each halving, pixels of the finer level
    """

    levels: tuple[np.ndarray, ...]
    sigma: float

    def __len__(self) -> int:
        return len(self.levels)

    def __getitem__(self, level: int) -> np.ndarray:
        return self.levels[level]

    def __iter__(self):
        return iter(self.levels)

    @property
    def shapes(self) -> tuple[tuple[int, int], ...]:
        """``(H_l, W_l)`` of every level."""
        return tuple(lv.shape for lv in self.levels)


def _check_level(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < 0:
        raise ValueError(f"{name}: must be an integer >= 0, got {value!r}")
    return int(value)


def pyramid_shapes(shape: tuple[int, int], *, top_size: float = DEFAULT_TOP_SIZE) -> tuple[tuple[int, int], ...]:
    """The ``(H_l, W_l)`` of every level of the pyramid of an image of ``shape = (H, W)``.

    Raises
    ------
    ValueError
        If the image itself is smaller than the top level (``sqrt(H * W) < top_size / sqrt(2)``).
    """
    top_size = positive("top_size", top_size)
    if len(shape) != 2 or any(isinstance(s, bool) or not isinstance(s, Integral) or s < 1 for s in shape):
        raise ValueError(f"shape: expected (H, W) with positive integers, got {shape!r}")
    min_side = top_size / math.sqrt(2.0)
    h, w = int(shape[0]), int(shape[1])
    if math.sqrt(h * w) < min_side:
        raise ValueError(
            f"image of {w} x {h} px is smaller than the top pyramid level: its geometric-mean side "
            f"{math.sqrt(h * w):.1f} px is below top_size / sqrt(2) = {min_side:.1f} px"
        )
    shapes = [(h, w)]
    while math.sqrt((h // 2) * (w // 2)) >= min_side:
        h, w = h // 2, w // 2
        shapes.append((h, w))
    return tuple(shapes)


def _gaussian_size(sigma: float) -> tuple[float, int]:
    """The Gaussian part of the halving filter of total std ``sigma``: its std and kernel size (0 if none)."""
    sigma_gauss = math.sqrt(sigma * sigma - _BOX_VARIANCE)
    return sigma_gauss, (2 * int(math.ceil(3.0 * sigma_gauss)) + 1 if sigma_gauss > 0.0 else 0)


#: Pixels per band of rows of :func:`_halve` (a band's blurred rows are a temporary, not the whole level).
_BAND_PIXELS = 1 << 21


def _halve(image: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian low-pass then the mean of each 2 x 2 block (total filter std ``sigma``).

    Computed in bands of about :data:`_BAND_PIXELS` pixels of ``image``: each band of output rows
    blurs its input rows with the filter's reach of real rows on either side (the image's own edge
    is reflected as for the whole image), so the result is the same bit for bit as blurring the
    whole image, without a blurred copy of it (a 50-Mpixel float64 level 0 would need 400 MB).
    """
    sigma_gauss, size = _gaussian_size(sigma)
    height, width = image.shape
    h, w = height // 2, width // 2
    out = np.empty((h, w), dtype=image.dtype)
    reach = size // 2
    rows = max(1, _BAND_PIXELS // max(1, 2 * width))  # output rows per band
    for i0 in range(0, h, rows):
        i1 = min(h, i0 + rows)
        lo, hi = 2 * i0, 2 * i1  # the input rows of the band's blocks
        a, b = (max(0, lo - reach), min(height, hi + reach)) if size else (lo, hi)
        band = image[a:b]
        if size:
            band = cv2.GaussianBlur(np.ascontiguousarray(band), (size, size), sigma_gauss, sigmaY=sigma_gauss,
                                    borderType=cv2.BORDER_REFLECT_101)
        # an exact halving with INTER_AREA is the mean of each 2 x 2 block
        out[i0:i1] = cv2.resize(np.ascontiguousarray(band[lo - a : hi - a, : 2 * w]), (w, i1 - i0),
                                interpolation=cv2.INTER_AREA)
    return out


def _read_only(arr: np.ndarray) -> bool:
    """Whether no one can write the memory of ``arr``: it and every array it is a view of are read-only
    (a read-only memory map ends the chain in an ``mmap``, which is not an ndarray)."""
    a = arr
    while isinstance(a, np.ndarray):
        if a.flags.writeable:
            return False
        a = a.base
    return True


def build_pyramid(gray: np.ndarray, *, top_size: float = DEFAULT_TOP_SIZE, sigma: float = DEFAULT_SIGMA) -> Pyramid:
    """The Gaussian pyramid of a grey image (see the module docstring for filter, grid and depth).

    Parameters
    ----------
    gray : (H, W) grey values (any real dtype, converted to float64), finite
    top_size : geometric-mean side of the top level, pixels (the top is within about sqrt(2) of it)
    sigma : standard deviation of the anti-aliasing filter per halving, pixels of the finer level, >= 0.5

    Returns
    -------
    Pyramid with ``levels[0]`` a (read-only) float64 copy of ``gray``, or ``gray`` itself where
    it is a read-only C-contiguous float64 array already (a decoded :class:`matching.image_io.Image` or a
    memory-mapped file of :mod:`sfm.feature_store`: no copy of a full-resolution image).

    Raises
    ------
    ValueError
        If ``gray`` is not a finite 2-D array, ``sigma < 0.5``, or the image is smaller than the top level.
    """
    arr = np.asarray(gray)
    if arr.ndim != 2:
        raise ValueError(f"gray: expected a 2-D (H, W) array, got shape {arr.shape}")
    if arr.dtype != np.float64 or not arr.flags.c_contiguous or not _read_only(arr):
        arr = np.array(arr, dtype=np.float64)
    # NaN propagates into the min, an infinity is the min or the max (no full-size mask)
    if arr.size and not (math.isfinite(arr.min()) and math.isfinite(arr.max())):
        raise ValueError("gray: has NaN or infinite values")
    sigma = positive("sigma", sigma)
    if sigma < math.sqrt(_BOX_VARIANCE):
        raise ValueError(f"sigma: must be >= 0.5 (the 2 x 2 block mean alone), got {sigma!r}")
    shapes = pyramid_shapes(arr.shape, top_size=top_size)
    levels = [arr]
    for _ in shapes[1:]:
        levels.append(_halve(levels[-1], sigma))
    for level in levels:
        level.flags.writeable = False
    return Pyramid(levels=tuple(levels), sigma=sigma)


def level_to_level(xy, from_level: int, to_level: int) -> np.ndarray:
    """Pixel coordinates of level ``from_level`` in level ``to_level`` of the same pyramid.

    ``x_to = (x_from + 0.5) * 2**(from_level - to_level) - 0.5`` (same for y), exact for the
    sampling grid of :func:`build_pyramid` (centre of the top-left pixel at (0, 0) on every level).

    Parameters
    ----------
    xy : (N, 2) pixels of level ``from_level``
    from_level, to_level : levels, integers >= 0

    Returns
    -------
    (N, 2) pixels of level ``to_level``.
    """
    pts = as_points("xy", xy)
    f = _check_level("from_level", from_level)
    t = _check_level("to_level", to_level)
    return (pts + 0.5) * (2.0 ** (f - t)) - 0.5


#: Level-l samples of the 1-D operator used by :func:`noise_kernel` (its middle row is far from the ends).
_NOISE_SAMPLES = 33
#: Largest lag of the level-l noise autocorrelation used by :func:`noise_kernel`, pixels.
_NOISE_MAX_LAG = 8
#: Coefficients of :func:`noise_kernel` below this fraction of the largest are dropped.
_NOISE_KERNEL_TOL = 1e-3


@functools.lru_cache(maxsize=64)
def _noise_kernel(level: int, sigma: float) -> tuple[float, ...]:
    # the 1-D operator from level 0 to level `level`, as a matrix (level-l samples x level-0 samples)
    sigma_gauss, size = _gaussian_size(sigma)
    gauss = cv2.getGaussianKernel(size, sigma_gauss, cv2.CV_64F).ravel() if size else np.ones(1)
    op = np.eye(_NOISE_SAMPLES * 2**level)
    for _ in range(level):
        op = convolve1d(op, gauss, axis=0, mode="constant")
        op = 0.5 * (op[0::2] + op[1::2])
    # autocorrelation of the level-l noise per unit level-0 variance, from the middle row
    i = _NOISE_SAMPLES // 2
    lags = np.arange(_NOISE_MAX_LAG + 1)
    corr = op[i + lags] @ op[i]
    # zero-phase spectral square root: k * k = corr
    n = 4 * (_NOISE_MAX_LAG + 1)
    sym = np.zeros(n)
    sym[lags] = corr
    sym[n - lags[1:]] = corr[1:]
    root = np.real(np.fft.ifft(np.sqrt(np.maximum(np.real(np.fft.fft(sym)), 0.0))))  # circular, root[m] = root[n - m]
    half = n // 2 - 1
    offsets = np.arange(-half, half + 1)
    kernel = root[offsets % n]
    r = int(np.abs(offsets[np.abs(kernel) > _NOISE_KERNEL_TOL * np.abs(kernel).max()]).max())
    kernel = kernel[half - r : half + r + 1]
    return tuple(0.5 * (kernel + kernel[::-1]))


def noise_kernel(level: int, sigma: float = DEFAULT_SIGMA) -> np.ndarray:
    """How white level-0 noise looks on level ``level`` of a pyramid of :func:`build_pyramid`.

    Level-0 white noise of standard deviation ``s`` is, on level ``l`` (away from the image
    edge), the same as level-``l`` white noise of standard deviation ``s`` convolved with
    ``k (x) k``: ``k`` is the zero-phase square root of the noise autocorrelation of one axis,
    so ``k * k`` reproduces it (up to lags of 8 pixels; the rest is negligible).

    Parameters
    ----------
    level : pyramid level, >= 0
    sigma : the pyramid's anti-aliasing filter (:attr:`Pyramid.sigma`), >= 0.5

    Returns
    -------
    (2r + 1,) symmetric kernel; ``[1.0]`` for level 0.
    """
    level = _check_level("level", level)
    sigma = positive("sigma", sigma)
    if sigma < math.sqrt(_BOX_VARIANCE):
        raise ValueError(f"sigma: must be >= 0.5 (the 2 x 2 block mean alone), got {sigma!r}")
    if level == 0:
        return np.ones(1)
    return np.array(_noise_kernel(level, sigma))
