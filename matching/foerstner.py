"""The Förstner interest operator (Förstner and Gülch 1987) with sub-pixel junction points.

Pipeline of :func:`detect` on one grey image ``I`` (values in [0, 1]):

1. Gradients ``g = (gx, gy)``: sampled Gaussian-derivative filters of scale ``sigma_d``
   (``d(o) = o exp(-o^2 / 2 sigma_d^2)``, normalized so that a unit ramp gives a gradient of
   exactly 1; the cross filter is the normalized sampled Gaussian). Gradients closer than
   the filter radius ``ceil(3 sigma_d)`` to the image edge are set to 0 (they would see the
   border), so no border artefact enters the points or their covariances.
2. Structure tensor ``N = G_sigma_i * (g g^T)``, ``w = det N / tr N`` (the inverse of the mean
   variance of a point, up to the noise: ``w = 1 / tr N^-1``), ``q = 4 det N / tr^2 N``
   (roundness in [0, 1]: 1 for an isotropic tensor, 0 on a straight edge).
3. Candidates are the local maxima of ``w`` in a disk of radius ``nms_radius`` (ties broken
   in raster order) with ``q >= q_min`` and ``w >= w_min``, at least ``border`` pixels from the
   image edge. They are refined (5.-7.) strongest first until ``max_points`` pass.
4. Precision threshold relative to the noise: ``w_min = precision_factor * w_noise`` with
   ``w_noise = sigma_n^2 |d|^2 |s|^2 / 2`` (``|d|``, ``|s|`` the Euclidean norms of the 1-D
   derivative and cross kernels), the limit of ``w`` on a homogeneous region with white
   noise of standard deviation ``sigma_n`` for a large window: the noise gradient has
   ``E[g g^T] = sigma_n^2 |d|^2 |s|^2 I``, so ``det N / tr N -> sigma_n^2 |d|^2 |s|^2 / 2``.
   With the default scales the mean ``w`` of pure noise is measured at 0.94 ``w_noise`` (it
   scales with ``sigma_n^2``), its 99.9th percentile at 1.95 and its maximum over 512 x 512
   pixels below 3 ``w_noise``, so the default ``precision_factor = 8`` leaves no point on
   pure noise. For a corner the covariance of 6. is about ``tr cov = 0.07 sigma_n^2 / w``, so
   ``w >= precision_factor w_noise`` means a predicted standard deviation ``sqrt(tr cov)`` of
   about ``1 / sqrt(precision_factor)`` px or better (0.35 px for the default).
   ``sigma_n`` is :func:`estimate_noise` of the image unless given, and never below
   ``noise_floor`` (default: the quantization noise of 8-bit data, ``1 / (255 sqrt(12))``).
   With a ``noise_kernel`` (shaped noise, see 6.) ``|d|`` and ``|s|`` are those of the kernels
   convolved with it (:func:`noise_filters`).
5. Sub-pixel position by Förstner's junction estimate: the point ``x0`` minimizing
   ``sum_k W_k (g_k^T (x0 - x_k))^2``, i.e. the weighted least-squares intersection of the
   lines through each pixel ``x_k`` perpendicular to its gradient (the edge lines), solved as
   ``N x0 = sum_k W_k g_k g_k^T x_k``. The weights ``W_k = exp(-|x_k - x0|^2 / 2 sigma_i^2)``
   (truncated at ``3 sigma_i``) are re-centred on the estimate: the estimate is the root of
   ``F(x0) = sum_k W_k(x0) g_k g_k^T (x_k - x0) = 0`` near the integer maximum, found by three
   fixed-point steps ``x0 <- N(x0)^-1 b(x0)`` from the maximum and then Newton steps
   ``x0 <- x0 + A^-1 F`` (``A = -dF/dx0``, see 6.), :data:`SUBPIXEL_ITERATIONS` in all. So the
   result does not depend on the pixel the maximum fell on, and a point-symmetric junction
   (an X or checkerboard corner) is found exactly. A point whose last step is longer than
   1e-3 px (not converged), whose estimate moves more than ``max_shift`` pixels from its
   maximum or leaves the image, whose system is singular, or whose predicted standard
   deviation is above ``max_std`` is dropped, and of estimates closer than
   :data:`DUPLICATE_DISTANCE` (maxima that converged to the same junction) only the
   strongest is kept.
   Known bias: for an L-corner (the vertex of a blurred wedge) the junction estimate lies
   about 0.2 px inside the wedge (measured for ``sigma_d = 0.7`` and an edge blur of 0.7 px;
   it grows with the blur); for matching, both images share that bias for the same corner.
6. Covariance by first-order propagation of the image noise through the estimator: white
   noise of ``sigma_n^2``, or on a pyramid level the level-0 white noise as the pyramid's
   filters shaped it (``noise_kernel``; :func:`detect_pyramid` does this), including the
   dependence of the re-centred weights on ``x0``: at the solution
   ``F = sum_k W_k g_k g_k^T (x_k - x0) = 0``, so ``dx0 = A^-1 sum_k U_k dg_k`` with
   ``U_k = W_k ((g_k^T r_k) I + g_k r_k^T)``, ``r_k = x_k - x0`` and
   ``A = N - sum_k W_k (g_k^T r_k) g_k r_k^T / sigma_i^2``; the gradient noise is the
   derivative filters applied to the pixel noise, so ``dx0 = A^-1 sum_j V_j n_j`` with ``V``
   the convolution of ``U`` with the filters, and ``cov = sigma_n^2 A^-1 (sum_j V_j V_j^T) A^-T``.
   (The residual variance ``s0^2`` of the estimate is no good scale here: on a blurred edge
   the lines through the pixels beside the edge miss the junction by their distance to the
   edge even without noise, so ``s0`` measures the blur, not the noise.) On synthetic corners
   with white noise the mean squared normalized error is 1.9 to 2.1 (the chi-square mean is 2),
   on pyramid levels 1 and 2 of them 2.0.
7. Orientation: the angle of the eigenvector of ``N`` (final window) of the largest
   eigenvalue, the dominant gradient direction, ``0.5 atan2(2 N_xy, N_xx - N_yy)``; its
   180-degree ambiguity is resolved by the sign of the weighted mean gradient
   ``sum_k W_k g_k`` of the window (the vector points to the brighter side), so the
   orientation turns with the image. It is ill-defined where ``N`` is nearly isotropic
   (``q`` near 1) or the mean gradient is nearly zero (an X-junction).

Arithmetic and shortcuts (they change the results only at the level of rounding): the
gradients, the maps of 2. and 3. and the iteration of 5. are float32; the converged
estimates are then polished by float64 Newton steps on the same (float32) gradients, and the
system of 6. and 7. is float64 except for the convolutions of 6. (float32, a relative error of
about 1e-6). Against float64 throughout, positions move by about 1e-6 px (99 % below 5e-5 px
on fountain-P11; up to 1e-3 px for the few points in a thousand whose iteration oscillates
within the 1e-3 px convergence limit), covariances by about 1e-4 relative. An estimate whose
step falls below 1e-5 px has settled and is not iterated further (the float64 polish
follows); one still held at ``max_shift + 0.5`` px from its maximum after the fourth Newton
step has drifted away and is dropped (none of those came back within ``max_shift`` on the
fountain-P11 and templeSparseRing levels). The patches are gathered around the maxima only
(one gather fetches both gradients: they are stored interleaved) and batched with the points
along the last axis, so that every elementwise product runs along the long axis; the BLAS
products are the same as those of a points-first layout (the same bits). NMS is a dilation.
On a 3072 x 2048 image the pyramid, the noise estimate and the six levels take about 0.7 s on
one core (the previous float64 implementation 4.6 s).

Memory: the full-image work (the float32 grey values, the gradients, the tensor, ``w`` and its
NMS) runs in bands of rows of about :data:`IMAGE_BAND_PIXELS` pixels, each with the filters'
reach of real rows beyond it, so the results are those of the whole image bit for bit; only the
zero-padded interleaved gradients (8 bytes per pixel) are as large as the image. On an
8192 x 6144 image, :func:`matching.pairs.prepare_image` (with the banded pyramid) peaks at 620 MB
of anonymous memory instead of 1990 MB, in 3.9 to 4.6 s instead of 5.8 to 6.0 s (busy machine).

:func:`detect_pyramid` adapts the scales to small levels (:meth:`FoerstnerOptions.for_level`):
the number of local maxima of ``w`` falls with ``sigma_i^2``, so a 96 x 64 level with
``sigma_i = 2`` has only about 35 of them (13 points on fountain-P11); with ``sigma_i`` about
``sqrt(H W) / 256`` (at least 1.1) and the NMS radius scaled with it, small levels get about
three times as many points at the same repeatability.

Angles are radians in (-pi, pi], measured from the x axis towards the y axis (down).
Pixel coordinates follow :mod:`sfm.conventions`. Noise and grey values are in the units of
the image (e.g. [0, 1]); ``w`` is in (grey values / px)^2.

Reference: W. Förstner and E. Gülch, "A fast operator for detection and precise location of
distinct points, corners and centres of circular features", ISPRS Intercommission Workshop,
Interlaken, 1987.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from dataclasses import dataclass
from numbers import Integral

import cv2
import numpy as np
from scipy.spatial import cKDTree
from threadpoolctl import ThreadpoolController

from matching.pyramid import Pyramid, level_to_level, noise_kernel as pyramid_noise_kernel
from sfm.validation import in_range, positive

log = logging.getLogger("sfm")
_BLAS = ThreadpoolController()

#: Iterations of the re-centred sub-pixel estimate: fixed-point steps ``x0 = N^-1 b``, then Newton steps.
SUBPIXEL_ITERATIONS = 10
#: The first iterations that are fixed-point steps (robust far from the solution; Newton converges fast near it).
_FIXED_POINT_ITERATIONS = 3
#: An estimate whose last step is longer than this has not converged and is dropped, pixels.
_CONVERGENCE_PX = 1e-3
#: 1.4826: the standard deviation of a normal variable per unit median absolute value.
_MAD_TO_SIGMA = 1.4826
#: The noise estimator's high-pass: the product of two second differences; the Euclidean norm is 6.
_NOISE_KERNEL = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]])
#: Derivative scale of the gradient that picks the flat pixels for :func:`estimate_noise`, pixels.
NOISE_GRADIENT_SIGMA = 1.0
#: An estimate of the (float32) iteration whose step is shorter than this has settled, at about the
#: level of its rounding: it is not iterated further but polished in float64, pixels.
_SETTLED_PX = 1e-5
#: A float64 polishing step shorter than this leaves an error of the order of its square, pixels.
_POLISHED_PX = 1e-5
#: Float64 Newton steps at most of :func:`_polish`.
_POLISH_ITERATIONS = 3
#: From this iteration on (0-based; the fourth Newton step), an estimate held at ``max_shift + 0.5``
#: px from its maximum has drifted away and is dropped.
_DRIFT_ITERATIONS = 6
#: Images with more pixels than this are sampled by :func:`estimate_noise` (a grid of tiles with about this many).
NOISE_SAMPLE_PIXELS = 1 << 19
#: Side of the interior of a tile of :func:`estimate_noise`, pixels.
_NOISE_TILE = 32
#: Points sub-pixel estimated at once (bounds the memory of the batched arrays).
_CHUNK = 1024
#: A batch of points whose count is a multiple of this is padded by :data:`_EXTRA_COLUMNS` copies of a point in
#: :func:`_iterate`: rows of a multiple of 4 KiB in its (P^2, N) arrays make the CPU stall on false store-to-load
#: dependencies (4K aliasing); the broadcast products of :func:`_weights_columns` were 6 times slower for
#: N = 1024 than for N = 1000, the iteration of a full chunk of :data:`_CHUNK` points 1.4 times.
_ALIASED_COLUMNS = 512
_EXTRA_COLUMNS = 8
#: Pixels per band of rows of the full-image arithmetic of :func:`_w_map` (its temporaries stay in the cache).
_BAND_ELEMENTS = 1 << 18
#: Pixels per band of rows of :func:`_level_gradients` and :func:`_candidates`: the grey values in float32,
#: the structure tensor, ``w`` and its dilation exist for one band at a time, not for the whole image (a
#: 50-Mpixel level 0 would need 200 MB for each of them).
IMAGE_BAND_PIXELS = 1 << 21
#: Estimates closer than this are one point (two maxima that converged to the same junction), pixels.
DUPLICATE_DISTANCE = 0.5


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < minimum:
        raise ValueError(f"{name}: must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_nonnegative(name: str, value) -> float:
    v = float(value)
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
    return v


@dataclass(frozen=True)
class FoerstnerOptions:
    """Options of :func:`detect` (see the module docstring for the method).

    Attributes
    ----------
    sigma_d : derivative scale, pixels (standard deviation of the Gaussian-derivative filters)
    sigma_i : integration scale, pixels (standard deviation of the structure-tensor window and
        of the sub-pixel weights, truncated at ``3 sigma_i``)
    precision_factor : ``w_min`` as a multiple of ``w_noise`` (the ``w`` of pure white noise of the
        image's noise level for a large window), >= 0; 0 disables the precision threshold
    q_min : roundness threshold in [0, 1); 0.5 keeps tensors whose eigenvalue ratio
        ``lambda_2 / lambda_1`` is at least ``3 - 2 sqrt(2) = 0.17``
    nms_radius : non-maximum suppression radius, pixels (a point is the largest ``w`` in this disk)
    max_points : at most this many points: the maxima are refined in order of decreasing ``w``
        until this many pass
    border : integer maxima closer than this to the image edge are not used, pixels; ``None``:
        ``ceil(3 sigma_d) + 1``, just inside the band of zeroed gradients (a window reaching
        into the band uses the valid gradients only, and its covariance says so)
    max_shift : largest distance of the sub-pixel estimate from its integer maximum, pixels
        (the maximum of ``w`` lies about ``0.9 sigma_i`` from a corner, up to ``1.5 sigma_i`` for
        an acute one)
    max_std : largest predicted standard deviation of a point (square root of the largest
        eigenvalue of its covariance), pixels; points the junction model does not fit (blobs,
        curved edges) have large ones and are rarely found again in another view
    noise_floor : smallest noise standard deviation used, grey values (default: the
        quantization noise of 8-bit data in [0, 1] units), >= 0
    side_per_sigma_i : scale rule of :func:`detect_pyramid` (see :meth:`for_level`): a level
        whose geometric-mean side ``sqrt(H W)`` is below ``side_per_sigma_i * sigma_i`` pixels is
        searched with the smaller integration scale ``sqrt(H W) / side_per_sigma_i``; ``None``:
        ``sigma_i`` on every level
    min_sigma_i : smallest integration scale of that rule, pixels
    """

    sigma_d: float = 0.7
    sigma_i: float = 2.0
    precision_factor: float = 8.0
    q_min: float = 0.5
    nms_radius: int = 2
    max_points: int = 4000
    border: int | None = None
    max_shift: float = 4.0
    max_std: float = 1.0
    noise_floor: float = 1.0 / (255.0 * math.sqrt(12.0))
    side_per_sigma_i: float | None = 256.0
    min_sigma_i: float = 1.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "sigma_d", positive("sigma_d", self.sigma_d))
        object.__setattr__(self, "sigma_i", positive("sigma_i", self.sigma_i))
        object.__setattr__(self, "precision_factor", _check_nonnegative("precision_factor", self.precision_factor))
        object.__setattr__(self, "q_min", in_range("q_min", self.q_min, 0.0, 1.0, hi_open=True))
        object.__setattr__(self, "nms_radius", _check_int("nms_radius", self.nms_radius, 1))
        object.__setattr__(self, "max_points", _check_int("max_points", self.max_points, 1))
        if self.border is not None:
            object.__setattr__(self, "border", _check_int("border", self.border, 0))
        object.__setattr__(self, "max_shift", positive("max_shift", self.max_shift))
        object.__setattr__(self, "max_std", positive("max_std", self.max_std))
        object.__setattr__(self, "noise_floor", _check_nonnegative("noise_floor", self.noise_floor))
        if self.side_per_sigma_i is not None:
            object.__setattr__(self, "side_per_sigma_i", positive("side_per_sigma_i", self.side_per_sigma_i))
        object.__setattr__(self, "min_sigma_i", positive("min_sigma_i", self.min_sigma_i))

    def for_level(self, shape: tuple[int, int]) -> "FoerstnerOptions":
        """The options :func:`detect_pyramid` uses on a level of ``shape = (H, W)`` pixels.

        The integration scale is ``min(sigma_i, max(min_sigma_i, sqrt(H W) / side_per_sigma_i))``
        and the NMS radius is scaled with it (rounded, at least 1); the rest is unchanged.
        With the defaults, levels of at least 512 x 512 pixels (in area) keep ``sigma_i = 2``,
        and the points of a small level are not limited by too few windows fitting into it:
        the number of local maxima of ``w`` falls with the square of ``sigma_i``, while the
        repeatability of the points stays about the same down to ``sigma_i = 1`` (measured on
        fountain-P11 and templeSparseRing levels under similarity warps).
        """
        if self.side_per_sigma_i is None:
            return self
        side = math.sqrt(float(shape[0]) * float(shape[1]))
        sigma_i = min(self.sigma_i, max(self.min_sigma_i, side / self.side_per_sigma_i))
        if sigma_i == self.sigma_i:
            return self
        nms_radius = max(1, round(self.nms_radius * sigma_i / self.sigma_i))
        return dataclasses.replace(self, sigma_i=sigma_i, nms_radius=nms_radius)

    @property
    def window_radius(self) -> int:
        """Radius of the sub-pixel window, ``ceil(3 sigma_i)`` pixels."""
        return int(math.ceil(3.0 * self.sigma_i))

    @property
    def effective_border(self) -> int:
        """``border``, or its default ``ceil(3 sigma_d) + 1``."""
        if self.border is not None:
            return self.border
        return _kernel_radius(self.sigma_d) + 1


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class Points:
    """Förstner points of one pyramid level.

    Attributes
    ----------
    xy : (N, 2) sub-pixel positions, pixels of level ``level`` (read-only)
    level : pyramid level, >= 0 (0 = the original image)
    cov : (N, 2, 2) covariance of ``xy``, px^2 of level ``level`` (read-only)
    orientation : (N,) dominant gradient direction, radians in (-pi, pi] (read-only)
    w : (N,) ``det N / tr N`` at the integer maximum, (grey values / px)^2 (read-only)
    q : (N,) ``4 det N / tr^2 N`` at the integer maximum, in [0, 1] (read-only)
    """

    xy: np.ndarray
    level: int
    cov: np.ndarray
    orientation: np.ndarray
    w: np.ndarray
    q: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "level", _check_int("level", self.level, 0))
        xy = np.array(self.xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"xy: expected shape (N, 2), got {xy.shape}")
        n = len(xy)
        cov = np.array(self.cov, dtype=np.float64)
        if cov.shape != (n, 2, 2):
            raise ValueError(f"cov: expected shape ({n}, 2, 2), got {cov.shape}")
        object.__setattr__(self, "xy", _readonly(xy))
        object.__setattr__(self, "cov", _readonly(cov))
        for name in ("orientation", "w", "q"):
            a = np.array(getattr(self, name), dtype=np.float64)
            if a.shape != (n,):
                raise ValueError(f"{name}: expected shape ({n},), got {a.shape}")
            object.__setattr__(self, name, _readonly(a))

    def __len__(self) -> int:
        return len(self.xy)

    def xy_level0(self) -> np.ndarray:
        """(N, 2) positions in pixels of level 0 (see :func:`matching.pyramid.level_to_level`)."""
        return level_to_level(self.xy, self.level, 0)

    def cov_level0(self) -> np.ndarray:
        """(N, 2, 2) covariances in px^2 of level 0 (``cov * 4**level``)."""
        return self.cov * 4.0**self.level

    @classmethod
    def empty(cls, level: int = 0) -> "Points":
        """No points, at ``level``."""
        return cls(np.zeros((0, 2)), level, np.zeros((0, 2, 2)), np.zeros(0), np.zeros(0), np.zeros(0))


def _as_gray(gray) -> tuple[np.ndarray, float, float]:
    """``gray`` as a contiguous float64 array, with its smallest and largest value."""
    arr = np.asarray(gray)
    if arr.ndim != 2:
        raise ValueError(f"gray: expected a 2-D (H, W) array, got shape {arr.shape}")
    if min(arr.shape) < 3:
        raise ValueError(f"gray: image of {arr.shape[1]} x {arr.shape[0]} px is too small (at least 3 x 3)")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    lo, hi = float(arr.min()), float(arr.max())  # NaN propagates, an infinity is the min or the max
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError("gray: has NaN or infinite values")
    return arr, lo, hi


def _kernel_radius(sigma: float) -> int:
    return int(math.ceil(3.0 * sigma))


def gaussian_kernels(sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The sampled 1-D Gaussian and Gaussian-derivative kernels of :func:`gradients`.

    Parameters
    ----------
    sigma : standard deviation, pixels

    Returns
    -------
    smooth : (2r + 1,) Gaussian, sum 1, ``r = ceil(3 sigma)``
    deriv : (2r + 1,) ``o exp(-o^2 / 2 sigma^2)`` for offsets ``o = -r..r``, scaled so that
        ``sum_o deriv(o) o = 1`` (correlation with it gives the derivative of a ramp exactly)
    """
    r = _kernel_radius(sigma)
    o = np.arange(-r, r + 1, dtype=np.float64)
    smooth = np.exp(-0.5 * (o / sigma) ** 2)
    smooth /= smooth.sum()
    deriv = o * smooth
    deriv /= (deriv * o).sum()
    return smooth, deriv


def _gradients_into(gray: np.ndarray, sigma_d: float, gx: np.ndarray, gy: np.ndarray) -> None:
    """Write the gradients of ``gray`` into ``gx``, ``gy`` (same shape and dtype, float32 or float64)."""
    smooth, deriv = gaussian_kernels(sigma_d)
    depth = cv2.CV_32F if gx.dtype == np.float32 else cv2.CV_64F
    cv2.sepFilter2D(gray, depth, deriv, smooth, dst=gx, borderType=cv2.BORDER_REFLECT_101)
    cv2.sepFilter2D(gray, depth, smooth, deriv, dst=gy, borderType=cv2.BORDER_REFLECT_101)
    r = min(_kernel_radius(sigma_d), (min(gray.shape) + 1) // 2)
    for g in (gx, gy):
        g[:r], g[-r:], g[:, :r], g[:, -r:] = 0.0, 0.0, 0.0, 0.0


def gradients(gray: np.ndarray, sigma_d: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian-derivative gradients, zero within the filter radius of the image edge.

    Parameters
    ----------
    gray : (H, W) float64 image
    sigma_d : derivative scale, pixels

    Returns
    -------
    gx, gy : (H, W) float64 derivatives along x (columns) and y (rows), grey values per pixel
    """
    arr = np.ascontiguousarray(gray, dtype=np.float64)
    gx, gy = np.empty_like(arr), np.empty_like(arr)
    _gradients_into(arr, sigma_d, gx, gy)
    return gx, gy


def _noise_tiles(arr: np.ndarray, margin: int) -> np.ndarray:
    """About :data:`NOISE_SAMPLE_PIXELS` / ``T^2`` tiles of ``(T + 2 margin)^2`` pixels on a regular grid.

    ``T`` is :data:`_NOISE_TILE`; the grid spans the image, with as many tiles per row and
    column as the aspect ratio asks for. Returns ``(n, T + 2 margin, T + 2 margin)``.
    """
    height, width = arr.shape
    side = _NOISE_TILE + 2 * margin
    count = NOISE_SAMPLE_PIXELS // _NOISE_TILE**2
    rows = int(np.clip(round(math.sqrt(count * height / width)), 1, height // side))
    cols = int(np.clip(count // rows, 1, width // side))
    ys = np.round(np.linspace(0, height - side, rows)).astype(np.int64)
    xs = np.round(np.linspace(0, width - side, cols)).astype(np.int64)
    windows = np.lib.stride_tricks.sliding_window_view(arr, (side, side))
    return windows[np.ix_(ys, xs)].reshape(rows * cols, side, side)


def estimate_noise(gray) -> float:
    """Robust standard deviation of white noise in an image.

    The image is filtered with ``[1 -2 1]^T [1 -2 1]`` (a product of two second differences:
    it removes any function ``f(x) + g(y)``, so ramps and axis-parallel edges vanish, and it is
    small on smooth texture); for white noise of standard deviation ``sigma`` the response has
    standard deviation ``6 sigma``. Over the flatter half of the interior pixels (squared
    gradient magnitude, Gaussian derivative of scale :data:`NOISE_GRADIENT_SIGMA`, at most its
    median) ``sigma = 1.4826 median|response| / 6``. The selection does not bias the estimate
    on noise: the filter is even and the derivative filters odd, so for white Gaussian noise
    the response and the gradient are uncorrelated, hence independent; it keeps edges and
    texture out of the median. Dense texture still biases the estimate upwards (by about 3 %
    at 2 grey levels on :func:`matching.synthetic_images.make_texture`); spatially correlated
    noise (demosaicing, JPEG, pyramid levels above 0) is seen only by its high-frequency part.

    An image of more than :data:`NOISE_SAMPLE_PIXELS` pixels is sampled: the same estimate over
    the interiors of a regular grid of tiles with about that many pixels in all (the median of
    half a million values has a relative standard error of about 0.2 %; on 8-bit images, whose
    responses take few distinct values, the median may land on a neighbouring one: on the 11
    fountain-P11 images 7 estimates are the same as over the whole image, the others differ by
    0.3 to 1.9 %).

    Parameters
    ----------
    gray : (H, W) image, at least 3 x 3

    Returns
    -------
    Noise standard deviation in grey values of the image.
    """
    arr, _, _ = _as_gray(gray)
    return _estimate_noise(arr)


def _estimate_noise(arr: np.ndarray) -> float:
    """:func:`estimate_noise` of a contiguous float64 image checked by :func:`_as_gray`."""
    b = _kernel_radius(NOISE_GRADIENT_SIGMA)
    side = _NOISE_TILE + 2 * b
    if arr.size > NOISE_SAMPLE_PIXELS and min(arr.shape) >= side:
        tiles = _noise_tiles(arr, b)
        # the tiles stacked along the rows: a tile's interior sees only its own pixels through either filter
        stacked = tiles.reshape(-1, side)
        response = cv2.filter2D(stacked, cv2.CV_64F, _NOISE_KERNEL, borderType=cv2.BORDER_REFLECT_101)
        gx, gy = gradients(stacked, NOISE_GRADIENT_SIGMA)
        response, gx, gy = (a.reshape(tiles.shape)[:, b:-b, b:-b] for a in (response, gx, gy))
    else:
        response = cv2.filter2D(arr, cv2.CV_64F, _NOISE_KERNEL, borderType=cv2.BORDER_REFLECT_101)
        gx, gy = gradients(arr, NOISE_GRADIENT_SIGMA)
        # the interior, where neither filter sees the image edge (fall back to all of it on tiny images)
        if min(arr.shape) > 2 * b + 2:
            response, gx, gy = (a[b:-b, b:-b] for a in (response, gx, gy))
    g2 = gx * gx + gy * gy
    flat = g2 <= np.median(g2)
    return float(_MAD_TO_SIGMA * np.median(np.abs(response[flat])) / 6.0)


def _as_noise_kernel(noise_kernel) -> np.ndarray | None:
    if noise_kernel is None:
        return None
    k = np.asarray(noise_kernel, dtype=np.float64)
    if k.ndim != 1 or len(k) % 2 != 1 or not np.isfinite(k).all() or not np.allclose(k, k[::-1], rtol=0, atol=1e-12 * np.abs(k).max()):
        raise ValueError(f"noise_kernel: expected a finite symmetric 1-D kernel of odd length, got {k!r}")
    return k


def noise_filters(sigma_d: float, noise_kernel=None) -> tuple[np.ndarray, np.ndarray]:
    """The 1-D kernels that turn white noise into the gradient noise of :func:`gradients`.

    Parameters
    ----------
    sigma_d : derivative scale, pixels
    noise_kernel : (K,) symmetric kernel shaping the image noise (``k (x) k`` applied to white
        noise, see :func:`matching.pyramid.noise_kernel`); ``None``: white image noise

    Returns
    -------
    smooth, deriv : the kernels of :func:`gaussian_kernels`, convolved with ``noise_kernel``
    """
    smooth, deriv = gaussian_kernels(sigma_d)
    k = _as_noise_kernel(noise_kernel)
    if k is None:
        return smooth, deriv
    return np.convolve(smooth, k), np.convolve(deriv, k)


def noise_w(noise_sigma: float, sigma_d: float, noise_kernel=None) -> float:
    """``w_noise = sigma_n^2 |d|^2 |s|^2 / 2``: ``w`` of pure noise for a large window.

    Parameters
    ----------
    noise_sigma : noise standard deviation, grey values
    sigma_d : derivative scale, pixels
    noise_kernel : see :func:`noise_filters` (``|d|``, ``|s|`` are then those of the shaped noise)

    Returns
    -------
    (grey values / px)^2
    """
    smooth, deriv = noise_filters(sigma_d, noise_kernel)
    return 0.5 * noise_sigma**2 * float(deriv @ deriv) * float(smooth @ smooth)


def interest_maps(gray, options: FoerstnerOptions | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The Förstner maps ``w = det N / tr N`` and ``q = 4 det N / tr^2 N`` (0 where ``tr N = 0``).

    Computed in float64 throughout: the reference for :func:`detect`, which computes ``w`` in
    float32 to select its candidates.

    Parameters
    ----------
    gray : (H, W) image
    options : scales (``sigma_d``, ``sigma_i``); default :class:`FoerstnerOptions`

    Returns
    -------
    w : (H, W) (grey values / px)^2
    q : (H, W) in [0, 1]
    """
    options = FoerstnerOptions() if options is None else options
    arr, _, _ = _as_gray(gray)
    tensor = _tensor(*gradients(arr, options.sigma_d), options.sigma_i)
    return _w_map(*tensor), _roundness(*tensor)


def _tensor(gx: np.ndarray, gy: np.ndarray, sigma_i: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The structure tensor ``G_sigma_i * (g g^T)``: ``N_xx, N_xy, N_yy`` in the dtype of the gradients."""
    size = 2 * _kernel_radius(sigma_i) + 1
    out = []
    for a, b in ((gx, gx), (gx, gy), (gy, gy)):
        product = np.multiply(a, b)
        cv2.GaussianBlur(product, (size, size), sigma_i, dst=product, sigmaY=sigma_i, borderType=cv2.BORDER_REFLECT_101)
        out.append(product)
    return out[0], out[1], out[2]


def _w_map(nxx: np.ndarray, nxy: np.ndarray, nyy: np.ndarray) -> np.ndarray:
    """``w = det N / tr N`` (``det`` clamped at 0; 0 where ``tr N = 0``), in the dtype of ``N``.

    ``tr N = 0`` only where ``N = 0`` (``N_xx, N_yy >= 0`` and ``N_xy^2 <= N_xx N_yy``), where the
    clamped ``det`` is 0 too: dividing by ``max(tr N, tiny)`` gives the 0. Computed in bands of
    rows of about :data:`_BAND_ELEMENTS` pixels (the temporaries stay in the cache).
    """
    height, width = nxx.shape
    w = np.empty_like(nxx)
    rows = max(1, _BAND_ELEMENTS // width)
    scratch = np.empty((min(rows, height), width), dtype=w.dtype)
    tiny = np.finfo(w.dtype).tiny
    for r0 in range(0, height, rows):
        a, b, c, out = nxx[r0 : r0 + rows], nxy[r0 : r0 + rows], nyy[r0 : r0 + rows], w[r0 : r0 + rows]
        tmp = scratch[: len(out)]
        np.multiply(a, c, out=out)
        np.multiply(b, b, out=tmp)
        out -= tmp
        np.maximum(out, 0.0, out=out)
        np.add(a, c, out=tmp)
        np.maximum(tmp, tiny, out=tmp)
        np.divide(out, tmp, out=out)
    return w


def _roundness(nxx: np.ndarray, nxy: np.ndarray, nyy: np.ndarray) -> np.ndarray:
    """``q = 4 det N / tr^2 N`` in [0, 1] (0 where ``tr N = 0``)."""
    det = np.maximum(nxx * nyy - nxy * nxy, 0.0)
    tr = nxx + nyy
    positive_tr = tr > 0.0
    safe = np.where(positive_tr, tr, 1.0)
    return np.where(positive_tr, np.clip(4.0 * det / (safe * safe), 0.0, 1.0), 0.0)


def _nms_kernel(radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Disk of all neighbours (a dilation kernel) and the offsets ``(K, 2)`` (dy, dx) before the centre in raster order."""
    o = np.arange(-radius, radius + 1)
    oy, ox = np.meshgrid(o, o, indexing="ij")
    disk = (ox * ox + oy * oy) <= radius * radius
    full = disk.copy()
    full[radius, radius] = False
    earlier = disk & ((oy < 0) | ((oy == 0) & (ox < 0)))
    return full.astype(np.uint8), np.stack([oy[earlier], ox[earlier]], -1)


def _maxima(w: np.ndarray, radius: int, w_min: float, border: int, *, first_row: int = 0, height: int | None = None,
            rows: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (raster order) of the pixels at least ``border`` from the edge with ``w >= w_min``,
    ``w > 0``, and the largest ``w`` in their disk of ``radius`` (of equal ones the first in raster order).

    ``w`` may be a band of rows of the map (:func:`_candidates`): its row 0 is row ``first_row`` of a
    map of ``height`` rows, and only its rows ``rows = (lo, hi)`` are searched, which must have ``radius``
    rows of the map on either side within the band (or the map's edge); rows are those of ``w``.
    """
    band_height, width = w.shape
    height = band_height if height is None else height
    lo, hi = (0, band_height) if rows is None else rows
    empty = np.zeros(0, dtype=np.int64)
    if 2 * border >= min(height, width):
        return empty, empty
    full, earlier = _nms_kernel(radius)
    largest = cv2.dilate(w, full, borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
    # w > 0 and w >= w_min in one comparison (in w's dtype; the smallest positive value stands for 0),
    # with the largest neighbour in the same one
    threshold = max(w.dtype.type(w_min), np.finfo(w.dtype).smallest_subnormal)
    np.maximum(largest, threshold, out=largest)
    mask = w >= largest
    # the searched rows, at least border from the map's top and bottom edge
    top, bottom = max(lo, border - first_row, 0), min(hi, height - border - first_row)
    mask[:top], mask[max(top, bottom):] = False, False
    if border:
        mask[:, :border], mask[:, -border:] = False, False
    index = np.flatnonzero(mask)
    rows, cols = np.divmod(index, width)
    # a plateau: drop a pixel with an equal neighbour before it (the dilation makes no neighbour larger);
    # neighbours (K, N), points last
    flat = w.ravel()
    value = flat[index]
    if border >= radius:  # every neighbour is in the image
        tied = flat[(earlier[:, 0] * width + earlier[:, 1])[:, None] + index] == value
    else:
        ny, nx = earlier[:, 0, None] + rows, earlier[:, 1, None] + cols
        inside = (ny >= 0) & (ny < band_height) & (nx >= 0) & (nx < width)
        tied = inside & (w[np.clip(ny, 0, band_height - 1), np.clip(nx, 0, width - 1)] == value)
    first = ~tied.any(axis=0)
    return rows[first], cols[first]


#: The item type holding a pair ``(gx, gy)`` of gradients of a dtype (one gather fetches both).
_PAIR_ITEM = {np.dtype(np.float32): np.dtype(np.float64), np.dtype(np.float64): np.dtype(np.complex128)}


@dataclass(frozen=True, eq=False)
class _Gradients:
    """Gradients with ``pad`` pixels of zeros on every side, interleaved, from which patches are gathered.

    ``pairs`` is (H + 2 pad, W + 2 pad, 2) float32 or float64: pixel (x, y) of the image has
    ``gx = pairs[y + pad, x + pad, 0]`` and ``gy = pairs[y + pad, x + pad, 1]``; ``packed`` is the
    same memory (H + 2 pad, W + 2 pad) with each pair as one item (:data:`_PAIR_ITEM`), so that a
    patch of both gradients is one gather of neighbouring memory. Every patch must lie within the
    padded arrays (``|offset| <= pad`` beyond the image).
    """

    pairs: np.ndarray
    pad: int
    packed: np.ndarray = dataclasses.field(init=False, repr=False)
    _windows: dict = dataclasses.field(init=False, repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        packed = self.pairs.reshape(-1, 2).view(_PAIR_ITEM[self.pairs.dtype]).reshape(self.pairs.shape[:2])
        object.__setattr__(self, "packed", packed)

    @property
    def dtype(self) -> type:
        return self.pairs.dtype.type

    def gather_rows(self, centers: np.ndarray, half: int) -> np.ndarray:
        """Patches around the pixels ``centers (N, 2)`` as rows ``(N, P^2)``, ``P = 2 half + 1``, of packed pairs, raster order."""
        size = 2 * half + 1
        windows = self._windows.get(size)
        if windows is None:
            windows = self._windows[size] = np.lib.stride_tricks.sliding_window_view(self.packed, (size, size))
        o = self.pad - half
        return windows[centers[:, 1] + o, centers[:, 0] + o].reshape(len(centers), size * size)

    def image(self) -> tuple[np.ndarray, np.ndarray]:
        """``gx`` and ``gy`` (H, W) of the image, strided views of :attr:`pairs` without the padding."""
        p = self.pad
        inner = self.pairs[p : self.pairs.shape[0] - p, p : self.pairs.shape[1] - p]
        return inner[..., 0], inner[..., 1]

    def split(self, packed: np.ndarray) -> np.ndarray:
        """Packed pairs ``(...)`` (C-contiguous) as a view ``(..., 2)`` of ``gx`` and ``gy``."""
        return packed.view(self.pairs.dtype).reshape(packed.shape + (2,))

    def gather(self, centers: np.ndarray, half: int, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
        """Patches ``(N, P, P)`` of ``gx`` and ``gy`` around the pixels ``centers (N, 2)``, in ``dtype``."""
        both = self.split(self.gather_rows(centers, half))
        size = 2 * half + 1
        shape = (len(centers), size, size)
        return both[..., 0].astype(dtype).reshape(shape), both[..., 1].astype(dtype).reshape(shape)

    def gather_columns(self, centers: np.ndarray, half: int, dtype=None) -> tuple[np.ndarray, np.ndarray]:
        """Patches of ``gx`` and ``gy`` around ``centers (N, 2)`` as columns: ``(P^2, N)`` each, raster order.

        ``dtype``: that of the result (``None``: the gradients'). The same values as :meth:`gather`,
        points last (the batched arithmetic of :func:`_iterate` then runs along the long axis).
        """
        both = self.split(self.gather_rows(centers, half))
        dtype = self.dtype if dtype is None else dtype
        return both[..., 0].T.astype(dtype, order="C"), both[..., 1].T.astype(dtype, order="C")


def _level_gradients(gray: np.ndarray, sigma_d: float, pad: int) -> _Gradients:
    """The float32 gradients of a grey image (:func:`_gradients_into` of ``gray`` in float32), zero-padded
    by ``pad`` and interleaved, computed in bands of rows of about :data:`IMAGE_BAND_PIXELS` pixels.

    The same values as :func:`_padded_gradients` of the gradients of the whole image, bit for bit: a
    band is filtered from the filter's reach of real rows beyond it (the rows within that reach of the
    image's edge are zeroed, as are the columns), and only the padded array is as large as the image
    (no float32 copy of the image and no separate gradient images beside it).
    """
    height, width = gray.shape
    step = max(1, IMAGE_BAND_PIXELS // max(1, width))
    if step >= height:  # one band: the whole image, as it always was
        gray32 = gray.astype(np.float32)
        gx, gy = np.empty_like(gray32), np.empty_like(gray32)
        _gradients_into(gray32, sigma_d, gx, gy)
        del gray32
        return _padded_gradients(gx, gy, pad)
    pairs = np.empty((height + 2 * pad, width + 2 * pad, 2), dtype=np.float32)
    pairs[:pad], pairs[height + pad :], pairs[:, :pad], pairs[:, width + pad :] = 0.0, 0.0, 0.0, 0.0
    smooth, deriv = gaussian_kernels(sigma_d)
    reach = _kernel_radius(sigma_d)
    for r0 in range(0, height, step):
        r1 = min(height, r0 + step)
        a, b = max(0, r0 - reach), min(height, r1 + reach)
        band = gray[a:b].astype(np.float32)
        gx = cv2.sepFilter2D(band, cv2.CV_32F, deriv, smooth, borderType=cv2.BORDER_REFLECT_101)
        gy = cv2.sepFilter2D(band, cv2.CV_32F, smooth, deriv, borderType=cv2.BORDER_REFLECT_101)
        cv2.merge([gx[r0 - a : r1 - a], gy[r0 - a : r1 - a]], dst=pairs[pad + r0 : pad + r1, pad : pad + width])
    r = min(reach, (min(gray.shape) + 1) // 2)
    inner = pairs[pad : pad + height, pad : pad + width]
    inner[:r], inner[-r:], inner[:, :r], inner[:, -r:] = 0.0, 0.0, 0.0, 0.0
    return _Gradients(pairs, pad)


def _padded_gradients(gx: np.ndarray, gy: np.ndarray, pad: int) -> _Gradients:
    """The gradients ``gx``, ``gy`` (H, W) (float32 or float64, kept) interleaved and zero-padded by ``pad``."""
    height, width = gx.shape
    pairs = np.empty((height + 2 * pad, width + 2 * pad, 2), dtype=gx.dtype)
    pairs[:pad], pairs[-pad:], pairs[:, :pad], pairs[:, -pad:] = 0.0, 0.0, 0.0, 0.0
    cv2.merge([gx, gy], dst=pairs[pad:-pad, pad:-pad])
    return _Gradients(pairs, pad)


def _patch_reach(options: FoerstnerOptions) -> int:
    """Padding of the gradients: a window around any estimate within ``max_shift`` of its maximum fits."""
    return options.window_radius + int(math.ceil(options.max_shift)) + 2


def _patch_slack(options: FoerstnerOptions) -> float:
    """How far (per axis, exclusive) an estimate may be from the centre pixel of its patch of half side
    ``window_radius``: a window pixel ``o`` (``|o - d| <= 3 sigma_i`` for an estimate at offset ``d``)
    is then in the patch. At least 1 px."""
    return options.window_radius + 1.0 - 3.0 * options.sigma_i


@functools.lru_cache(maxsize=16)
def _patch_grid(half: int) -> tuple[np.ndarray, np.ndarray]:
    """``(P^2,)`` float64 offsets ``ox``, ``oy`` of the patch pixels from its centre, raster order."""
    o = np.arange(-half, half + 1, dtype=np.float64)
    oy, ox = (np.ascontiguousarray(a.ravel()) for a in np.meshgrid(o, o, indexing="ij"))
    ox.flags.writeable = oy.flags.writeable = False
    return ox, oy


@functools.lru_cache(maxsize=16)
def _moment_basis(half: int, dtype=np.float64) -> np.ndarray:
    """``(P^2, 6)`` monomials ``1, ox, oy, ox^2, ox oy, oy^2`` of the patch offsets, raster order."""
    ox, oy = _patch_grid(half)
    basis = np.stack([np.ones_like(ox), ox, oy, ox * ox, ox * oy, oy * oy], -1).astype(dtype)
    basis.flags.writeable = False
    return basis


def _products(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """``(N, 3, P^2)``: ``gx^2, gx gy, gy^2`` of patches ``(N, P, P)``, in their dtype."""
    n, size = len(gx), gx.shape[1] * gx.shape[2]
    gx, gy = gx.reshape(n, size), gy.reshape(n, size)
    out = np.empty((n, 3, size), dtype=gx.dtype)
    np.multiply(gx, gx, out=out[:, 0])
    np.multiply(gx, gy, out=out[:, 1])
    np.multiply(gy, gy, out=out[:, 2])
    return out


def _system(products: np.ndarray, offset: np.ndarray, half: int, sigma_i: float, wts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``N``, ``F`` and ``A`` (float64) of the junction estimate (module docstring, 5. and 6.) at ``center = pixel + offset``.

    All sums are ``S_p(a, b) = sum_k W_k P_k r_x^a r_y^b`` for the gradient products
    ``P = gx^2, gx gy, gy^2`` (``products (N, 3, P^2)``) and ``a + b <= 2``: one matrix product
    of the weighted products with :func:`_moment_basis` (moments about the centre pixel), then
    the binomial shift to moments about ``center`` (``r = o - offset``, ``|offset| <`` :func:`_patch_slack`).
    The weights (``wts (N, P^2)`` if given: :func:`_weights_columns` transposed) and the moments
    are computed in the dtype of ``products``.
    """
    n, dtype = len(products), products.dtype.type
    if wts is None:
        wts = _weights_columns(offset, half, sigma_i, dtype).T
    size = products.shape[2]
    m = ((wts.reshape(n, 1, size) * products).reshape(3 * n, size) @ _moment_basis(half, dtype)).reshape(n, 3, 6)
    m = m.astype(np.float64, copy=False)
    dx, dy = offset[:, 0, None], offset[:, 1, None]
    m0, mx, my = m[..., 0], m[..., 1], m[..., 2]
    s10 = mx - dx * m0
    s01 = my - dy * m0
    s20 = m[..., 3] - 2.0 * dx * mx + dx * dx * m0
    s11 = m[..., 4] - dx * my - dy * mx + dx * dy * m0
    s02 = m[..., 5] - 2.0 * dy * my + dy * dy * m0
    xx, xy, yy = 0, 1, 2
    nmat = np.empty((n, 2, 2))
    nmat[:, 0, 0], nmat[:, 0, 1], nmat[:, 1, 0], nmat[:, 1, 1] = m0[:, xx], m0[:, xy], m0[:, xy], m0[:, yy]
    f = np.empty((n, 2))
    f[:, 0], f[:, 1] = s10[:, xx] + s01[:, xy], s10[:, xy] + s01[:, yy]
    dw = np.empty((n, 2, 2))
    dw[:, 0, 0], dw[:, 0, 1] = s20[:, xx] + s11[:, xy], s11[:, xx] + s02[:, xy]
    dw[:, 1, 0], dw[:, 1, 1] = s20[:, xy] + s11[:, yy], s11[:, xy] + s02[:, yy]
    return nmat, f, nmat - dw / sigma_i**2


def _solve2(m: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``m^-1 rhs`` for (N, 2, 2) and (N, 2) (0 where singular), and where ``m`` is regular."""
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    scale = np.maximum(np.abs(m[:, 0, 0]) + np.abs(m[:, 1, 1]), 1e-300)
    regular = np.abs(det) > 1e-12 * scale * scale
    safe = np.where(regular, det, 1.0)
    x = np.empty_like(rhs)
    x[:, 0] = m[:, 1, 1] * rhs[:, 0] - m[:, 0, 1] * rhs[:, 1]
    x[:, 1] = m[:, 0, 0] * rhs[:, 1] - m[:, 1, 0] * rhs[:, 0]
    x /= safe[:, None]
    x[~regular] = 0.0
    return x, regular


def _products_columns(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """``(3, P^2, N)``: ``gx^2, gx gy, gy^2`` of patch columns ``(P^2, N)``, in their dtype."""
    out = np.empty((3,) + gx.shape, dtype=gx.dtype)
    np.multiply(gx, gx, out=out[0])
    np.multiply(gx, gy, out=out[1])
    np.multiply(gy, gy, out=out[2])
    return out


def _weights_columns(offset: np.ndarray, half: int, sigma_i: float, dtype=np.float64) -> np.ndarray:
    """Window weights ``W_k`` around ``center = pixel + offset`` (``offset (N, 2)``) as columns ``(P^2, N)``, in ``dtype``.

    ``W_k = exp(-r_y^2 / 2 sigma_i^2) exp(-r_x^2 / 2 sigma_i^2)`` for ``r_k = x_k - center`` with
    ``|r_k| <= 3 sigma_i``, else 0; raster order of the patch offsets ``-half..half``. Points last:
    every product runs along the long axis.
    """
    o = np.arange(-half, half + 1, dtype=dtype)[:, None]
    offset = offset.astype(dtype, copy=False)
    rx = o - offset[:, 0]  # (P, N)
    ry = o - offset[:, 1]
    size = 2 * half + 1
    n = len(offset)
    r2 = np.empty((size, size, n), dtype=dtype)
    np.add((ry**2)[:, None, :], (rx**2)[None, :, :], out=r2)
    scale = dtype(-0.5 / sigma_i**2)
    wts = np.empty((size, size, n), dtype=dtype)
    np.multiply(np.exp(scale * ry * ry)[:, None, :], np.exp(scale * rx * rx)[None, :, :], out=wts)
    inside = np.less_equal(r2, dtype((3.0 * sigma_i) ** 2), out=r2, casting="unsafe")  # 1 or 0, in dtype
    wts *= inside
    return wts.reshape(size * size, n)


def _system_columns(gx: np.ndarray, gy: np.ndarray, offset: np.ndarray, half: int, sigma_i: float, newton: bool) -> tuple[np.ndarray, np.ndarray]:
    """The system of :func:`_system` for patch columns ``gx``, ``gy`` ``(P^2, N)``: ``(M (2, 2, N), F (2, N))``, float64.

    ``M`` is ``A`` (``newton``) or ``N``; only what that needs is computed, by the same arithmetic
    as :func:`_system`: in float32 the same values (the moments are the same BLAS product, passed
    the transposed operand); in float64 BLAS may sum in another order (a relative 1e-16).
    """
    n, dtype = gx.shape[1], gx.dtype.type
    weighted = _products_columns(gx, gy)
    # centred windows (the first iteration) share one column of weights
    weighted *= _weights_columns(offset if offset.any() else offset[:1], half, sigma_i, dtype)
    # (3, N, 6): the same matrix product as :func:`_system` (the transposed operand is passed to BLAS as such)
    m = np.matmul(np.swapaxes(weighted, 1, 2), _moment_basis(half, dtype)).astype(np.float64, copy=False)
    dx, dy = offset[:, 0], offset[:, 1]
    m0, mx, my = m[..., 0], m[..., 1], m[..., 2]
    xx, xy, yy = 0, 1, 2
    f = np.empty((2, n))
    s10 = mx[:2] - dx * m0[:2]  # xx, xy
    s01 = my[1:] - dy * m0[1:]  # xy, yy
    f[0], f[1] = s10[xx] + s01[0], s10[xy] + s01[1]
    mat = np.empty((2, 2, n))
    if not newton:
        mat[0, 0], mat[0, 1], mat[1, 0], mat[1, 1] = m0[xx], m0[xy], m0[xy], m0[yy]
        return mat, f
    dxdx, dxdy, dydy = dx * dx, dx * dy, dy * dy
    s20 = m[:2, :, 3] - 2.0 * dx * mx[:2] + dxdx * m0[:2]  # xx, xy
    s11 = m[..., 4] - dx * my - dy * mx + dxdy * m0
    s02 = m[1:, :, 5] - 2.0 * dy * my[1:] + dydy * m0[1:]  # xy, yy
    c = sigma_i**2
    mat[0, 0] = m0[xx] - (s20[xx] + s11[xy]) / c
    mat[0, 1] = m0[xy] - (s11[xx] + s02[0]) / c
    mat[1, 0] = m0[xy] - (s20[xy] + s11[yy]) / c
    mat[1, 1] = m0[yy] - (s11[xy] + s02[1]) / c
    return mat, f


def _solve2_columns(m: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_solve2` for ``m (2, 2, N)`` and ``rhs (2, N)``: ``m^-1 rhs (N, 2)`` (0 where singular), and where ``m`` is regular."""
    det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    scale = np.maximum(np.abs(m[0, 0]) + np.abs(m[1, 1]), 1e-300)
    regular = np.abs(det) > 1e-12 * scale * scale
    safe = np.where(regular, det, 1.0)
    x = np.empty((rhs.shape[1], 2))
    x[:, 0] = m[1, 1] * rhs[0] - m[0, 1] * rhs[1]
    x[:, 1] = m[0, 0] * rhs[1] - m[1, 0] * rhs[0]
    x /= safe[:, None]
    x[~regular] = 0.0
    return x, regular


def _iterate(grads: _Gradients, pixels: np.ndarray, options: FoerstnerOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The iteration of the sub-pixel estimate from the maxima ``pixels (N, 2)``, in the dtype of the gradients.

    :data:`_FIXED_POINT_ITERATIONS` fixed-point steps, then Newton steps, :data:`SUBPIXEL_ITERATIONS`
    in all; an estimate is held within ``max_shift + 0.5`` px (per axis) of its maximum. A point
    whose step falls below :data:`_SETTLED_PX` is not iterated further; one still held at that
    limit after :data:`_DRIFT_ITERATIONS` has drifted
    away and is dropped. A patch is gathered again only when the estimate has moved more than
    :func:`_patch_slack` (per axis) from the patch's centre pixel.

    Returns
    -------
    center : (N, 2) estimates
    ok : (N,) the systems stayed regular and the point did not drift away
    step : (N,) length of the last step, pixels
    """
    half, slack = options.window_radius, _patch_slack(options)
    n = len(pixels)
    if n % _ALIASED_COLUMNS == 0:  # copies of the last point, dropped at the end (results are per point)
        pixels = np.concatenate([pixels, np.repeat(pixels[-1:], _EXTRA_COLUMNS, axis=0)])
    center = pixels.astype(np.float64)
    ok = np.ones(len(pixels), dtype=bool)
    step_norm = np.zeros(len(pixels))
    limit = options.max_shift + 0.5
    # the state of the active points (compacted together): indices, maxima, estimates, patch centres, patches
    active, pix, x, window = np.arange(len(pixels)), pixels, center.copy(), pixels.copy()
    ok_a, norm = ok.copy(), step_norm.copy()
    gx, gy = grads.gather_columns(window, half)
    for it in range(SUBPIXEL_ITERATIONS):
        d = np.abs(x - window)
        moved = np.maximum(d[:, 0], d[:, 1]) >= slack
        if moved.any():
            window[moved] = np.round(x[moved]).astype(np.int64)
            both = grads.split(grads.gather_rows(window[moved], half))
            gx[:, moved], gy[:, moved] = both[..., 0].T, both[..., 1].T
        mat, f = _system_columns(gx, gy, x - window, half, options.sigma_i, it >= _FIXED_POINT_ITERATIONS)
        step, regular = _solve2_columns(mat, f)
        shift = x + step - pix
        dist = np.abs(shift)
        held = np.maximum(dist[:, 0], dist[:, 1]) > limit
        ok_a &= regular & ~(held & (it >= _DRIFT_ITERATIONS))
        x = pix + np.minimum(np.maximum(shift, -limit), limit)
        norm = np.hypot(step[:, 0], step[:, 1])
        moving = (norm > _SETTLED_PX) & ok_a
        if not moving.all():
            done = np.flatnonzero(~moving)
            at = active[done]
            center[at], ok[at], step_norm[at] = x[done], ok_a[done], norm[done]
            keep = np.flatnonzero(moving)
            active, pix, x, window, ok_a, norm = (v[keep] for v in (active, pix, x, window, ok_a, norm))
            if len(active) == 0:
                break
            gx, gy = np.take(gx, keep, axis=1), np.take(gy, keep, axis=1)
    center[active], ok[active], step_norm[active] = x, ok_a, norm
    return center[:n], ok[:n], step_norm[:n]


def _polish(grads: _Gradients, center: np.ndarray, options: FoerstnerOptions) -> tuple[np.ndarray, np.ndarray]:
    """Float64 Newton steps from estimates ``center (N, 2)`` near their roots.

    A point stops when a step is below :data:`_POLISHED_PX`, after :data:`_POLISH_ITERATIONS`
    steps at most; it fails if its system is singular or a step is longer than 1e-3 px (the
    convergence limit of :func:`_refine`). Returns the estimates and which did not fail.
    """
    half = options.window_radius
    center = center.copy()
    ok = np.ones(len(center), dtype=bool)
    todo = np.arange(len(center))
    for _ in range(_POLISH_ITERATIONS):
        window = np.round(center[todo]).astype(np.int64)
        a, f = _system_columns(*grads.gather_columns(window, half, np.float64), center[todo] - window, half, options.sigma_i, True)
        step, regular = _solve2_columns(a, f)
        norm = np.hypot(step[:, 0], step[:, 1])
        near = regular & (norm <= _CONVERGENCE_PX)
        center[todo[near]] += step[near]
        ok[todo] = near
        todo = todo[near & (norm > _POLISHED_PX)]
        if len(todo) == 0:
            break
    return center, ok


def _refine(grads: _Gradients, pixels: np.ndarray, options: FoerstnerOptions) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel junction estimates ``(N, 2)`` from the maxima ``pixels``, and which converged near them.

    The iteration (:func:`_iterate`) runs in the dtype of the gradients (float32), which leaves
    the estimates about 1e-5 px from the root; those whose last step is at most 1e-3 px are
    polished by float64 Newton steps (:func:`_polish`), so the result is the float64 root of the
    equations of the (float32) gradients. A point converged if no step of either is longer than
    1e-3 px at the end and its estimate is within ``max_shift`` of its maximum.
    """
    center, ok, step = _iterate(grads, pixels, options)
    index = np.flatnonzero(ok & (step <= _CONVERGENCE_PX))
    ok[:] = False
    center[index], ok[index] = _polish(grads, center[index], options)
    ok &= np.hypot(*(center - pixels).T) <= options.max_shift
    return center, ok


@dataclass(frozen=True, eq=False)
class _Junction:
    """The junction system at the final estimates; see the module docstring, 5. to 7."""

    gx: np.ndarray  # (N, P, P) gradient patches
    gy: np.ndarray
    wts: np.ndarray  # (N, P, P) weights W_k
    offset: np.ndarray  # (N, 2) estimate - centre pixel of the patch
    n: np.ndarray  # (N, 2, 2) sum W g g^T
    a: np.ndarray  # (N, 2, 2) A = -dF/dcenter

    def r(self) -> tuple[np.ndarray, np.ndarray]:
        """``r_k = x_k - center``: ``rx``, ``ry`` ``(N, P^2)`` (raster order)."""
        ox, oy = _patch_grid(self.gx.shape[-1] // 2)
        return ox - self.offset[:, 0, None], oy - self.offset[:, 1, None]


def _junction(grads: _Gradients, center: np.ndarray, options: FoerstnerOptions) -> _Junction:
    """Patches, weights and the system of the estimates ``center (N, 2)`` (patches centred on their nearest pixels)."""
    half = options.window_radius
    pixels = np.round(center).astype(np.int64)
    gx, gy = grads.gather(pixels, half)
    offset = center - pixels
    wts = np.ascontiguousarray(_weights_columns(offset, half, options.sigma_i).T)
    nmat, _, a = _system(_products(gx, gy), offset, half, options.sigma_i, wts)
    return _Junction(gx, gy, wts.reshape(gx.shape), offset, nmat, a)


@functools.lru_cache(maxsize=32)
def _convolution_matrix(kernel: tuple[float, ...], n: int) -> np.ndarray:
    """``(n + K - 1, n)`` float32 matrix of the full discrete convolution of a length-``n`` signal with ``kernel``."""
    k = np.array(kernel, dtype=np.float32)
    i, j = np.meshgrid(np.arange(n + len(k) - 1), np.arange(n), indexing="ij")
    lag = i - j
    matrix = np.where((lag >= 0) & (lag < len(k)), k[np.clip(lag, 0, len(k) - 1)], np.float32(0.0))
    matrix.flags.writeable = False
    return matrix


def _convolve_patches(u: np.ndarray, kernel_x: np.ndarray, kernel_y: np.ndarray) -> np.ndarray:
    """Full 2-D convolution of patches ``(..., P, P)`` with ``kernel_y (x) kernel_x``: ``(..., P + Ky - 1, P + Kx - 1)``."""
    size = u.shape[-1]
    tx = _convolution_matrix(tuple(kernel_x), size)
    ty = _convolution_matrix(tuple(kernel_y), size)
    along_x = u.reshape(-1, size) @ tx.T  # rows: (..., y)
    along_x = np.swapaxes(along_x.reshape(*u.shape[:-1], tx.shape[0]), -1, -2)  # (..., x', y)
    both = along_x.reshape(-1, size) @ ty.T  # rows: (..., x')
    return np.swapaxes(both.reshape(*u.shape[:-2], tx.shape[0], ty.shape[0]), -1, -2)


def _covariance_unit(j: _Junction, filters: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Covariance ``(N, 2, 2)`` of the estimate per unit noise variance, and where ``A`` is regular.

    ``dx0 = A^-1 sum_k U_k dg_k`` with ``U_k = W_k ((g_k^T r_k) I + g_k r_k^T)``; ``gx(k) =
    sum_o Kx(o) I(k + o)`` is a correlation, so ``sum_k U_k dgx(k) = sum_j (U * Kx)(j) n_j`` with
    ``*`` the convolution and ``n`` white, and ``cov = A^-1 (sum_j V_j V_j^T) A^-T`` with
    ``V = U * K``; ``filters`` are the kernels of :func:`noise_filters` (symmetric noise shaping
    commutes with the correlation). The convolutions are matrix products with the convolution
    (Toeplitz) matrices of the 1-D kernels, in float32 (a relative error of about 1e-6 in ``cov``).
    """
    n, size = len(j.gx), j.gx.shape[-1]
    rx, ry = j.r()  # (N, P^2): flat, so that every product runs along the long axis
    wgx, wgy = (j.wts * j.gx).reshape(n, size * size), (j.wts * j.gy).reshape(n, size * size)
    # U[:, a, c] = dF_a / dg_c = W g_a r_c + delta_ac W g^T r
    u = np.empty((n, 2, 2, size, size), dtype=np.float32)
    flat = u.reshape(n, 2, 2, size * size)
    np.multiply(wgx, ry, out=flat[:, 0, 1], casting="same_kind")
    np.multiply(wgy, rx, out=flat[:, 1, 0], casting="same_kind")
    wgx *= rx  # W gx rx
    wgy *= ry
    wgr = np.add(wgx, wgy, out=rx)
    np.add(wgx, wgr, out=flat[:, 0, 0], casting="same_kind")
    np.add(wgy, wgr, out=flat[:, 1, 1], casting="same_kind")
    smooth, deriv = (k.astype(np.float32) for k in filters)
    v = _convolve_patches(u[:, :, 0], deriv, smooth) + _convolve_patches(u[:, :, 1], smooth, deriv)
    v = v.reshape(n, 2, v.shape[-2] * v.shape[-1])
    m = (v @ np.swapaxes(v, 1, 2)).astype(np.float64)
    _, regular = _solve2(j.a, np.zeros((n, 2)))
    a_inv = np.linalg.inv(np.where(regular[:, None, None], j.a, np.eye(2)))
    cov = a_inv @ m @ np.swapaxes(a_inv, 1, 2)
    return 0.5 * (cov + np.swapaxes(cov, 1, 2)), regular


def _orientation(j: _Junction) -> np.ndarray:
    """Direction ``(N,)`` of the main eigenvector of ``N``, signed by the window's mean gradient."""
    theta = 0.5 * np.arctan2(2.0 * j.n[:, 0, 1], j.n[:, 0, 0] - j.n[:, 1, 1])
    mean_gx, mean_gy = (j.wts * j.gx).sum(axis=(1, 2)), (j.wts * j.gy).sum(axis=(1, 2))
    flip = mean_gx * np.cos(theta) + mean_gy * np.sin(theta) < 0.0
    orientation = np.where(flip, theta + np.pi, theta)
    return np.where(orientation > np.pi, orientation - 2.0 * np.pi, orientation)


def detect(
    gray,
    options: FoerstnerOptions | None = None,
    *,
    noise_sigma: float | None = None,
    noise_kernel=None,
    level: int = 0,
) -> Points:
    """Förstner points of one image (see the module docstring).

    Parameters
    ----------
    gray : (H, W) grey image (e.g. :attr:`matching.image_io.Image.gray`, values in [0, 1])
    options : default :class:`FoerstnerOptions`
    noise_sigma : standard deviation of the image noise, grey values; ``None``: :func:`estimate_noise`
        (either way at least ``options.noise_floor``)
    noise_kernel : (K,) symmetric kernel: the image noise is white noise of ``noise_sigma``
        convolved with ``noise_kernel (x) noise_kernel`` (a pyramid level: see
        :func:`matching.pyramid.noise_kernel`); ``None``: white
    level : pyramid level recorded in the result (the coordinates are those of ``gray``)

    Returns
    -------
    Points, strongest first; empty (with a logged reason) for a constant image or when no
    point passes the thresholds.
    """
    options = FoerstnerOptions() if options is None else options
    if not isinstance(options, FoerstnerOptions):
        raise ValueError(f"options: expected FoerstnerOptions, got {type(options).__name__}")
    checked = _as_gray(gray)
    level = _check_int("level", level, 0)
    if noise_sigma is not None:
        noise_sigma = _check_nonnegative("noise_sigma", noise_sigma)
    return _detect(checked, options, noise_sigma, noise_kernel, level)


def _detect(checked: tuple[np.ndarray, float, float], options: FoerstnerOptions, noise_sigma: float | None, noise_kernel, level: int) -> Points:
    """:func:`detect` of an image checked by :func:`_as_gray` (``(image, min, max)``), the other arguments checked."""
    arr, lo, hi = checked
    filters = noise_filters(options.sigma_d, noise_kernel)
    height, width = arr.shape
    if lo == hi:
        log.info("foerstner: level %d (%d x %d px) is constant (value %g): no points", level, width, height, lo)
        return Points.empty(level)
    sigma_n = max(_estimate_noise(arr) if noise_sigma is None else noise_sigma, options.noise_floor)
    w_min = options.precision_factor * noise_w(sigma_n, options.sigma_d, noise_kernel)

    grads = _level_gradients(arr, options.sigma_d, _patch_reach(options))
    rows, cols, w, q = _candidates(*grads.image(), w_min, options)
    if len(rows) == 0:
        log.info(
            "foerstner: level %d (%d x %d px): no maximum passes q >= %.2f and w >= %.3g (noise %.3g)",
            level, width, height, options.q_min, w_min, sigma_n,
        )
        return Points.empty(level)
    with _BLAS.limit(limits=1, user_api="blas"):  # small matrix products: threads only cost
        xy, cov, orientation, keep = _accept(grads, np.stack([cols, rows], -1), (height, width), sigma_n, filters, options)
    log.debug(
        "foerstner: level %d (%d x %d px), noise %.3g, w_min %.3g: %d maxima, %d points",
        level, width, height, sigma_n, w_min, len(rows), len(keep),
    )
    if len(keep) == 0:
        log.info("foerstner: level %d (%d x %d px): no sub-pixel estimate passes its checks", level, width, height)
    return Points(xy, level, cov, orientation, w[keep], q[keep])


def _candidates(gx: np.ndarray, gy: np.ndarray, w_min: float, options: FoerstnerOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows, columns, ``w`` and ``q`` of the maxima passing the thresholds and the border, strongest first.

    The maps are computed in the dtype of the gradients ``gx``, ``gy`` (H, W) (float32; they may be
    strided views, as :meth:`_Gradients.image`); ``w`` and ``q`` of the candidates are returned as
    float64. In bands of rows of about :data:`IMAGE_BAND_PIXELS` pixels: each band's tensor is
    blurred from the integration window's reach of real rows beyond the rows of ``w`` it needs, and
    those hold the NMS radius beyond the band's own rows, so every value is the one the whole image
    gives (bit for bit: the filters compute each pixel from the same neighbours the same way), and the
    maxima come out in raster order as from the whole map.
    """
    height, width = gx.shape
    reach_i, radius = _kernel_radius(options.sigma_i), options.nms_radius
    step = max(1, IMAGE_BAND_PIXELS // max(1, width))
    found: list[tuple[np.ndarray, ...]] = []
    for r0 in range(0, height, step):
        r1 = min(height, r0 + step)
        wa, wb = max(0, r0 - radius), min(height, r1 + radius)  # rows of w the band's maxima need
        ta, tb = max(0, wa - reach_i), min(height, wb + reach_i)  # rows of gradients their tensor needs
        nxx, nxy, nyy = (n[wa - ta : wb - ta] for n in _tensor(gx[ta:tb], gy[ta:tb], options.sigma_i))
        w_map = _w_map(nxx, nxy, nyy)
        rows, cols = _maxima(w_map, radius, w_min, options.effective_border, first_row=wa, height=height,
                             rows=(r0 - wa, r1 - wa))
        w = w_map[rows, cols].astype(np.float64)
        q = _roundness(*(n[rows, cols].astype(np.float64) for n in (nxx, nxy, nyy)))
        found.append((rows + wa, cols, w, q))
        del nxx, nxy, nyy, w_map
    rows, cols, w, q = (np.concatenate(parts) for parts in zip(*found))
    passing = q >= options.q_min
    rows, cols, w, q = rows[passing], cols[passing], w[passing], q[passing]
    order = np.argsort(-w, kind="stable")
    return rows[order], cols[order], w[order], q[order]


def _accept(grads: _Gradients, pixels: np.ndarray, shape: tuple[int, int], sigma_n: float, filters, options: FoerstnerOptions):
    """Sub-pixel estimates of the maxima ``pixels (N, 2)``, strongest first, until ``max_points`` pass.

    A point passes if its estimate converged within ``max_shift`` of its maximum, lies in the
    image (``shape = (H, W)``), has a predicted standard deviation of at most ``max_std`` and
    is not within :data:`DUPLICATE_DISTANCE` of a stronger point.

    Returns
    -------
    xy : (M, 2), cov : (M, 2, 2), orientation : (M,), keep : (M,) indices into ``pixels``.
    """
    height, width = shape
    xy, cov, orientation, keep = np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0), np.zeros(0, dtype=np.int64)
    kept = _KeptPoints(shape)
    for start in range(0, len(pixels), _CHUNK):
        chunk = pixels[start : start + _CHUNK]
        center, ok = _refine(grads, chunk, options)
        ok &= (center[:, 0] >= -0.5) & (center[:, 0] <= width - 0.5) & (center[:, 1] >= -0.5) & (center[:, 1] <= height - 0.5)
        index = np.flatnonzero(ok)
        center = center[index]
        j = _junction(grads, center, options)
        cov_unit, regular = _covariance_unit(j, filters)
        part_cov = cov_unit * sigma_n**2
        ok = regular & (np.linalg.eigvalsh(part_cov)[:, 1] <= options.max_std**2)
        unique = ~kept.duplicates(center[ok])
        ok[ok] = unique
        kept.add(center[ok])
        xy = np.concatenate([xy, center[ok]])
        cov = np.concatenate([cov, part_cov[ok]])
        orientation = np.concatenate([orientation, _orientation(j)[ok]])
        keep = np.concatenate([keep, start + index[ok]])
        if len(xy) >= options.max_points:
            break
    n = options.max_points
    return xy[:n], cov[:n], orientation[:n], keep[:n]


class _KeptPoints:
    """The accepted points, hashed into cells of :data:`DUPLICATE_DISTANCE` for the duplicate test.

    Two points closer than the distance lie in the same or in neighbouring cells; the kept points
    are kept sorted by cell.
    """

    _NEIGHBOURS = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)])

    def __init__(self, shape: tuple[int, int]) -> None:
        self.rows = int(math.ceil((shape[0] + 1) / DUPLICATE_DISTANCE)) + 4  # cells per column, with a margin
        self.keys = np.zeros(0, dtype=np.int64)
        self.xy = np.zeros((0, 2))

    def _cells(self, xy: np.ndarray) -> np.ndarray:
        return np.floor(xy / DUPLICATE_DISTANCE).astype(np.int64) + 2

    def duplicates(self, xy: np.ndarray) -> np.ndarray:
        """Which of the points ``xy (M, 2)`` (strongest first) lie within :data:`DUPLICATE_DISTANCE` of a
        kept point or of a stronger one of them (those are dropped)."""
        dup = np.zeros(len(xy), dtype=bool)
        if len(xy) == 0:
            return dup
        if len(self.keys):
            cells = self._cells(xy)[:, None, :] + self._NEIGHBOURS  # (M, 9, 2)
            query = (cells[..., 0] * self.rows + cells[..., 1]).ravel()
            lo, hi = np.searchsorted(self.keys, query, "left"), np.searchsorted(self.keys, query, "right")
            count = hi - lo
            if count.any():
                which = np.repeat(np.arange(len(query)) // len(self._NEIGHBOURS), count)
                other = np.repeat(lo - np.cumsum(count) + count, count) + np.arange(count.sum())
                d = np.hypot(*(xy[which] - self.xy[other]).T)
                dup[which[d <= DUPLICATE_DISTANCE]] = True
        pairs = cKDTree(xy).query_pairs(DUPLICATE_DISTANCE, output_type="ndarray")
        dup[pairs[:, 1]] = True  # pairs (i, j) have i < j: j is the weaker
        return dup

    def add(self, xy: np.ndarray) -> None:
        """Keep the points ``xy (M, 2)``."""
        cells = self._cells(xy)
        keys = np.concatenate([self.keys, cells[:, 0] * self.rows + cells[:, 1]])
        order = np.argsort(keys, kind="stable")
        self.keys, self.xy = keys[order], np.concatenate([self.xy, xy])[order]


def detect_pyramid(pyramid: Pyramid, options: FoerstnerOptions | None = None, *, noise_sigma: float | None = None) -> list[Points]:
    """:func:`detect` on every level of a pyramid, with the noise of level 0 carried to each level.

    The noise is estimated on level 0 (:func:`estimate_noise`, white noise) unless given; on level
    ``l`` it is that noise passed through the pyramid's filters, i.e. white noise of the same
    standard deviation shaped by :func:`matching.pyramid.noise_kernel` ``(l, pyramid.sigma)``, so
    the precision threshold and the covariances of every level refer to the same image noise.
    Each level is searched with ``options.for_level(level shape)``: a smaller integration scale
    on small levels (see :meth:`FoerstnerOptions.for_level`).

    Parameters
    ----------
    pyramid : from :func:`matching.pyramid.build_pyramid`
    options : default :class:`FoerstnerOptions`
    noise_sigma : standard deviation of the noise of level 0, grey values; ``None``: estimated

    Returns
    -------
    One :class:`Points` per level, ``result[l].level == l``, coordinates of that level.
    """
    if not isinstance(pyramid, Pyramid):
        raise ValueError(f"pyramid: expected a Pyramid, got {type(pyramid).__name__}")
    options = FoerstnerOptions() if options is None else options
    if not isinstance(options, FoerstnerOptions):
        raise ValueError(f"options: expected FoerstnerOptions, got {type(options).__name__}")
    checked = None  # level 0 checked once, for the noise estimate and its points
    if noise_sigma is None:
        checked = _as_gray(pyramid[0])
        noise_sigma = _estimate_noise(checked[0])
    noise_sigma = _check_nonnegative("noise_sigma", noise_sigma)
    points = []
    for level, image in enumerate(pyramid.levels):
        level_checked = checked if level == 0 and checked is not None else _as_gray(image)
        kernel = pyramid_noise_kernel(level, pyramid.sigma)
        points.append(_detect(level_checked, options.for_level(image.shape), noise_sigma, kernel, level))
    return points
