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

Angles are radians in (-pi, pi], measured from the x axis towards the y axis (down).
Pixel coordinates follow :mod:`sfm.conventions`. Noise and grey values are in the units of
the image (e.g. [0, 1]); ``w`` is in (grey values / px)^2.

Reference: W. Förstner and E. Gülch, "A fast operator for detection and precise location of
distinct points, corners and centres of circular features", ISPRS Intercommission Workshop,
Interlaken, 1987.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from numbers import Integral

import cv2
import numpy as np
from scipy.spatial import cKDTree

from matching.pyramid import Pyramid, level_to_level, noise_kernel as pyramid_noise_kernel
from sfm.validation import in_range, positive

log = logging.getLogger("sfm")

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
#: Points sub-pixel estimated at once (bounds the memory of the batched arrays).
_CHUNK = 1024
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


def _as_gray(gray) -> np.ndarray:
    arr = np.asarray(gray)
    if arr.ndim != 2:
        raise ValueError(f"gray: expected a 2-D (H, W) array, got shape {arr.shape}")
    if min(arr.shape) < 3:
        raise ValueError(f"gray: image of {arr.shape[1]} x {arr.shape[0]} px is too small (at least 3 x 3)")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise ValueError("gray: has NaN or infinite values")
    return arr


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


def gradients(gray: np.ndarray, sigma_d: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian-derivative gradients, zero within the filter radius of the image edge.

    Parameters
    ----------
    gray : (H, W) float64 image
    sigma_d : derivative scale, pixels

    Returns
    -------
    gx, gy : (H, W) derivatives along x (columns) and y (rows), grey values per pixel
    """
    smooth, deriv = gaussian_kernels(sigma_d)
    gx = cv2.sepFilter2D(gray, cv2.CV_64F, deriv, smooth, borderType=cv2.BORDER_REFLECT_101)
    gy = cv2.sepFilter2D(gray, cv2.CV_64F, smooth, deriv, borderType=cv2.BORDER_REFLECT_101)
    r = min(_kernel_radius(sigma_d), (min(gray.shape) + 1) // 2)
    for g in (gx, gy):
        g[:r], g[-r:], g[:, :r], g[:, -r:] = 0.0, 0.0, 0.0, 0.0
    return gx, gy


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

    Parameters
    ----------
    gray : (H, W) image, at least 3 x 3

    Returns
    -------
    Noise standard deviation in grey values of the image.
    """
    arr = _as_gray(gray)
    response = cv2.filter2D(arr, cv2.CV_64F, _NOISE_KERNEL, borderType=cv2.BORDER_REFLECT_101)
    gx, gy = gradients(arr, NOISE_GRADIENT_SIGMA)
    # the interior, where neither filter sees the image edge (fall back to all of it on tiny images)
    b = _kernel_radius(NOISE_GRADIENT_SIGMA)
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
    gx, gy = gradients(_as_gray(gray), options.sigma_d)
    return _maps(gx, gy, options.sigma_i)


def _maps(gx: np.ndarray, gy: np.ndarray, sigma_i: float) -> tuple[np.ndarray, np.ndarray]:
    size = 2 * _kernel_radius(sigma_i) + 1

    def blur(a: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(a, (size, size), sigma_i, sigmaY=sigma_i, borderType=cv2.BORDER_REFLECT_101)

    nxx, nxy, nyy = blur(gx * gx), blur(gx * gy), blur(gy * gy)
    det = np.maximum(nxx * nyy - nxy * nxy, 0.0)
    tr = nxx + nyy
    positive_tr = tr > 0.0
    safe = np.where(positive_tr, tr, 1.0)
    w = np.where(positive_tr, det / safe, 0.0)
    q = np.where(positive_tr, np.clip(4.0 * det / (safe * safe), 0.0, 1.0), 0.0)
    return w, q


def _nms_kernels(radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Disk kernels for dilation: all neighbours, and those before the centre in raster order."""
    o = np.arange(-radius, radius + 1)
    oy, ox = np.meshgrid(o, o, indexing="ij")
    disk = (ox * ox + oy * oy) <= radius * radius
    full = disk.copy()
    full[radius, radius] = False
    earlier = disk & ((oy < 0) | ((oy == 0) & (ox < 0)))
    return full.astype(np.uint8), earlier.astype(np.uint8)


def _local_maxima(w: np.ndarray, radius: int) -> np.ndarray:
    """Mask of pixels that are the largest ``w`` in their disk; on a plateau the first in raster order."""
    full, earlier = _nms_kernels(radius)
    neg = -np.inf
    max_all = cv2.dilate(w, full, borderType=cv2.BORDER_CONSTANT, borderValue=neg)
    max_earlier = cv2.dilate(w, earlier, borderType=cv2.BORDER_CONSTANT, borderValue=neg)
    return (w >= max_all) & (w > max_earlier)


def _full_convolve(a: np.ndarray, kernel: np.ndarray, axis: int) -> np.ndarray:
    """Full discrete convolution of ``a`` with a 1-D kernel of odd length along ``axis``."""
    n = a.shape[axis]
    shape = list(a.shape)
    shape[axis] += len(kernel) - 1
    out = np.zeros(shape)
    for i, value in enumerate(kernel):
        index = [slice(None)] * a.ndim
        index[axis] = slice(i, i + n)
        out[tuple(index)] += value * a
    return out


@dataclass(frozen=True, eq=False)
class _Patches:
    """Gradient patches around integer maxima: (N, P, P) pixel coordinates and gradients."""

    px: np.ndarray
    py: np.ndarray
    gx: np.ndarray
    gy: np.ndarray


@dataclass(frozen=True, eq=False)
class _Junction:
    """The junction system at ``center``; see the module docstring, 5. and 6."""

    wts: np.ndarray  # (N, P, P) weights W_k
    rx: np.ndarray  # (N, P, P) r_k = x_k - center
    ry: np.ndarray
    wgr: np.ndarray  # (N, P, P) W_k g_k^T r_k
    n: np.ndarray  # (N, 2, 2) sum W g g^T
    f: np.ndarray  # (N, 2) F = sum W g g^T r
    a: np.ndarray  # (N, 2, 2) A = -dF/dcenter


def _patch_reach(options: FoerstnerOptions) -> int:
    """Padding of the gradients: a window around any estimate within ``max_shift`` of its maximum fits."""
    return options.window_radius + int(math.ceil(options.max_shift)) + 2


def _gather(pad_x: np.ndarray, pad_y: np.ndarray, pixels: np.ndarray, half: int, pad: int) -> _Patches:
    """Patches of ``2 half + 1`` pixels around ``pixels (N, 2)`` from gradients padded by ``pad >= half``."""
    o = np.arange(-half, half + 1)
    oy, ox = np.meshgrid(o, o, indexing="ij")
    px = pixels[:, 0, None, None] + ox
    py = pixels[:, 1, None, None] + oy
    return _Patches(px.astype(np.float64), py.astype(np.float64), pad_x[py + pad, px + pad], pad_y[py + pad, px + pad])


def _junction(p: _Patches, center: np.ndarray, sigma_i: float) -> _Junction:
    """Weights, N, F and A of the re-centred junction estimate at ``center (N, 2)``."""
    rx = p.px - center[:, 0, None, None]
    ry = p.py - center[:, 1, None, None]
    r2 = rx * rx + ry * ry
    wts = np.exp(-0.5 * r2 / sigma_i**2) * (r2 <= (3.0 * sigma_i) ** 2)

    def total(a: np.ndarray) -> np.ndarray:
        return a.sum(axis=(1, 2))

    wgx, wgy = wts * p.gx, wts * p.gy
    n_xy = total(wgx * p.gy)
    n = np.stack([np.stack([total(wgx * p.gx), n_xy], -1), np.stack([n_xy, total(wgy * p.gy)], -1)], -2)
    wgr = wgx * rx + wgy * ry
    gx_wgr, gy_wgr = wgr * p.gx, wgr * p.gy
    f = np.stack([total(gx_wgr), total(gy_wgr)], -1)
    dw = np.stack([np.stack([total(gx_wgr * rx), total(gx_wgr * ry)], -1), np.stack([total(gy_wgr * rx), total(gy_wgr * ry)], -1)], -2)
    return _Junction(wts, rx, ry, wgr, n, f, n - dw / sigma_i**2)


def _solve2(m: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``m^-1 rhs`` for (N, 2, 2) and (N, 2) (0 where singular), and where ``m`` is regular."""
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    scale = np.maximum(np.abs(m[:, 0, 0]) + np.abs(m[:, 1, 1]), 1e-300)
    regular = np.abs(det) > 1e-12 * scale * scale
    safe = np.where(regular, det, 1.0)
    x = np.stack([m[:, 1, 1] * rhs[:, 0] - m[:, 0, 1] * rhs[:, 1], m[:, 0, 0] * rhs[:, 1] - m[:, 1, 0] * rhs[:, 0]], -1)
    return np.where(regular[:, None], x / safe[:, None], 0.0), regular


def _window_patches(pad_x: np.ndarray, pad_y: np.ndarray, center: np.ndarray, options: FoerstnerOptions) -> _Patches:
    """Patches that hold the whole window around ``center (N, 2)``: centred on its nearest pixel."""
    return _gather(pad_x, pad_y, np.round(center).astype(np.int64), options.window_radius + 1, _patch_reach(options))


def _refine(pad_x: np.ndarray, pad_y: np.ndarray, pixels: np.ndarray, options: FoerstnerOptions) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel junction estimates ``(N, 2)`` from the maxima ``pixels``, and which converged near them."""
    center = pixels.astype(np.float64)
    ok = np.ones(len(pixels), dtype=bool)
    step = np.zeros_like(center)
    limit = options.max_shift + 0.5
    for it in range(SUBPIXEL_ITERATIONS):
        j = _junction(_window_patches(pad_x, pad_y, center, options), center, options.sigma_i)
        step, regular = _solve2(j.n if it < _FIXED_POINT_ITERATIONS else j.a, j.f)
        ok &= regular
        # a drifting estimate is held near its maximum; it is dropped below
        center = pixels + np.clip(center + step - pixels, -limit, limit)
    ok &= np.linalg.norm(step, axis=1) <= _CONVERGENCE_PX
    ok &= np.linalg.norm(center - pixels, axis=1) <= options.max_shift
    return center, ok


def _covariance_unit(p: _Patches, j: _Junction, filters: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Covariance ``(N, 2, 2)`` of the estimate per unit noise variance, and where ``A`` is regular.

    ``dx0 = A^-1 sum_k U_k dg_k`` with ``U_k = W_k ((g_k^T r_k) I + g_k r_k^T)``; ``gx(k) =
    sum_o Kx(o) I(k + o)`` is a correlation, so ``sum_k U_k dgx(k) = sum_j (U * Kx)(j) n_j`` with
    ``*`` the convolution and ``n`` white, and ``cov = A^-1 (sum_j V_j V_j^T) A^-T`` with
    ``V = U * K``; ``filters`` are the kernels of :func:`noise_filters` (symmetric noise shaping
    commutes with the correlation).
    """
    grad = np.stack([p.gx, p.gy], 1)  # (N, 2, P, P)
    rvec = np.stack([j.rx, j.ry], 1)
    u = j.wts[:, None, None] * grad[:, :, None] * rvec[:, None, :]  # W g r^T: (N, 2, 2, P, P)
    u[:, 0, 0] += j.wgr
    u[:, 1, 1] += j.wgr
    smooth, deriv = filters
    v = _full_convolve(_full_convolve(u[:, :, 0], deriv, -1), smooth, -2)
    v += _full_convolve(_full_convolve(u[:, :, 1], smooth, -1), deriv, -2)
    m = np.einsum("napq,nbpq->nab", v, v)
    _, regular = _solve2(j.a, np.zeros((len(m), 2)))
    a_inv = np.linalg.inv(np.where(regular[:, None, None], j.a, np.eye(2)))
    cov = a_inv @ m @ np.swapaxes(a_inv, 1, 2)
    return 0.5 * (cov + np.swapaxes(cov, 1, 2)), regular


def _orientation(p: _Patches, j: _Junction) -> np.ndarray:
    """Direction ``(N,)`` of the main eigenvector of ``N``, signed by the window's mean gradient."""
    theta = 0.5 * np.arctan2(2.0 * j.n[:, 0, 1], j.n[:, 0, 0] - j.n[:, 1, 1])
    mean_gx, mean_gy = (j.wts * p.gx).sum(axis=(1, 2)), (j.wts * p.gy).sum(axis=(1, 2))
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
    arr = _as_gray(gray)
    level = _check_int("level", level, 0)
    if noise_sigma is not None:
        noise_sigma = _check_nonnegative("noise_sigma", noise_sigma)
    filters = noise_filters(options.sigma_d, noise_kernel)
    height, width = arr.shape
    if arr.min() == arr.max():
        log.info("foerstner: level %d (%d x %d px) is constant (value %g): no points", level, width, height, arr.flat[0])
        return Points.empty(level)
    sigma_n = max(estimate_noise(arr) if noise_sigma is None else noise_sigma, options.noise_floor)
    w_min = options.precision_factor * noise_w(sigma_n, options.sigma_d, noise_kernel)

    gx, gy = gradients(arr, options.sigma_d)
    w, q = _maps(gx, gy, options.sigma_i)
    rows, cols = _candidates(w, q, w_min, options)
    if len(rows) == 0:
        log.info(
            "foerstner: level %d (%d x %d px): no maximum passes q >= %.2f and w >= %.3g (noise %.3g)",
            level, width, height, options.q_min, w_min, sigma_n,
        )
        return Points.empty(level)
    xy, cov, orientation, keep = _accept(gx, gy, np.stack([cols, rows], -1), sigma_n, filters, options)
    log.debug(
        "foerstner: level %d (%d x %d px), noise %.3g, w_min %.3g: %d maxima, %d points",
        level, width, height, sigma_n, w_min, len(rows), len(keep),
    )
    if len(keep) == 0:
        log.info("foerstner: level %d (%d x %d px): no sub-pixel estimate passes its checks", level, width, height)
    return Points(xy, level, cov, orientation, w[rows[keep], cols[keep]], q[rows[keep], cols[keep]])


def _candidates(w: np.ndarray, q: np.ndarray, w_min: float, options: FoerstnerOptions) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the maxima passing the thresholds and the border, strongest first."""
    height, width = w.shape
    mask = _local_maxima(w, options.nms_radius) & (q >= options.q_min) & (w >= w_min) & (w > 0.0)
    border = options.effective_border
    mask[: min(border, height)] = False
    mask[max(height - border, 0) :] = False
    mask[:, : min(border, width)] = False
    mask[:, max(width - border, 0) :] = False
    rows, cols = np.nonzero(mask)
    order = np.argsort(-w[rows, cols], kind="stable")
    return rows[order], cols[order]


def _accept(gx: np.ndarray, gy: np.ndarray, pixels: np.ndarray, sigma_n: float, filters, options: FoerstnerOptions):
    """Sub-pixel estimates of the maxima ``pixels (N, 2)``, strongest first, until ``max_points`` pass.

    A point passes if its estimate converged within ``max_shift`` of its maximum, lies in the
    image, has a predicted standard deviation of at most ``max_std`` and is not within
    :data:`DUPLICATE_DISTANCE` of a stronger point.

    Returns
    -------
    xy : (M, 2), cov : (M, 2, 2), orientation : (M,), keep : (M,) indices into ``pixels``.
    """
    height, width = gx.shape
    reach = _patch_reach(options)
    pad_x, pad_y = np.pad(gx, reach), np.pad(gy, reach)
    xy, cov, orientation, keep = np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0), np.zeros(0, dtype=np.int64)
    for start in range(0, len(pixels), _CHUNK):
        chunk = pixels[start : start + _CHUNK]
        center, ok = _refine(pad_x, pad_y, chunk, options)
        ok &= (center[:, 0] >= -0.5) & (center[:, 0] <= width - 0.5) & (center[:, 1] >= -0.5) & (center[:, 1] <= height - 0.5)
        index = np.flatnonzero(ok)
        center = center[index]
        patches = _window_patches(pad_x, pad_y, center, options)
        j = _junction(patches, center, options.sigma_i)
        cov_unit, regular = _covariance_unit(patches, j, filters)
        part_cov = cov_unit * sigma_n**2
        ok = regular & (np.linalg.eigvalsh(part_cov)[:, 1] <= options.max_std**2)
        xy = np.concatenate([xy, center[ok]])
        cov = np.concatenate([cov, part_cov[ok]])
        orientation = np.concatenate([orientation, _orientation(patches, j)[ok]])
        keep = np.concatenate([keep, start + index[ok]])
        pairs = cKDTree(xy).query_pairs(DUPLICATE_DISTANCE, output_type="ndarray")
        unique = np.ones(len(xy), dtype=bool)
        unique[pairs[:, 1]] = False  # pairs (i, j) have i < j: j is the weaker
        xy, cov, orientation, keep = xy[unique], cov[unique], orientation[unique], keep[unique]
        if len(xy) >= options.max_points:
            break
    n = options.max_points
    return xy[:n], cov[:n], orientation[:n], keep[:n]


def detect_pyramid(pyramid: Pyramid, options: FoerstnerOptions | None = None, *, noise_sigma: float | None = None) -> list[Points]:
    """:func:`detect` on every level of a pyramid, with the noise of level 0 carried to each level.

    The noise is estimated on level 0 (:func:`estimate_noise`, white noise) unless given; on level
    ``l`` it is that noise passed through the pyramid's filters, i.e. white noise of the same
    standard deviation shaped by :func:`matching.pyramid.noise_kernel` ``(l, pyramid.sigma)``, so
    the precision threshold and the covariances of every level refer to the same image noise.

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
    if noise_sigma is None:
        noise_sigma = estimate_noise(pyramid[0])
    noise_sigma = _check_nonnegative("noise_sigma", noise_sigma)
    return [
        detect(image, options, noise_sigma=noise_sigma, noise_kernel=pyramid_noise_kernel(level, pyramid.sigma), level=level)
        for level, image in enumerate(pyramid.levels)
    ]
