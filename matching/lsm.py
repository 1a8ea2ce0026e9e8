"""Affine least-squares matching (Gruen 1985), batched Gauss-Newton over all matches at once.

For each match a template of ``patch_size x patch_size`` pixels of image 1 is taken on the
*integer* pixel grid around the nearest pixel of ``x1`` (so the template is not resampled and its
noise stays white). Image 2 is modelled as::

    T(x) = gain * I2(x2 + A (x - x1)) + offset          x = the template's pixel centres

with 8 unknowns per match: ``x2`` (2, the image-2 position of ``x1``), the linear part ``A``
(4) and the radiometric ``gain``, ``offset`` (2). ``I2`` is evaluated by our own cubic B-spline
interpolation (prefiltered, so it passes through the pixels) together with the analytic gradient
of the interpolant: the objective is smooth (no 1/32-pixel quantization as in ``cv2.remap``), the
Jacobian exact, and the interpolation error on fine texture smaller than with cubic convolution.
All matches iterate together (in blocks of ``block_size`` matches, at most ``BLOCK_SAMPLES`` template
pixels); converged or failed matches leave the active set. The iteration has two phases: a coarse
one on every ``coarse_step``-th row and column of the template (a quarter of the pixels for step 2)
until the steps fall below ``coarse_tolerance``, then the whole template until they fall below
``tolerance``; the result is that of the whole template (the coarse phase only brings the start
closer, at a quarter of the cost per iteration, and drops most diverging candidates cheaply).

Noise model (``LsmOptions.noise_model``)
    Both images carry white noise of the same variance ``sigma_n^2`` (the same camera). The
    residual at the true parameters is ``n1 - gain * K n2``: ``n1`` the template's noise and ``K``
    the interpolation of image 2 (row ``K_k`` for template pixel ``k``, 16 B-spline taps after the
    prefilter). Interpolating between pixels *averages* noise: ``|K_k|^2 = 1`` on a pixel centre,
    0.57 at a half-pixel offset in x and y. Three consequences, all handled by ``"interpolation"``
    (the default):

    * the residual variance, hence ``s0^2``, is smaller than the noise that moves the estimate
      (the smooth gradient pattern that turns noise into a shift sees ``n2`` almost unaveraged), so
      the textbook covariance ``s0^2 [N^-1]_xx`` is optimistic. We estimate
      ``sigma_n^2 = sum(r^2) / (sum_k (1 + gain^2 |K_k|^2) (n - 8) / n)`` and, with the shift
      update ``dx2 = b^T r``, ``b = W J [N0^-1]_{:, x}``, use the sandwich
      ``cov = sigma_n^2 (b^T b + gain^2 (K^T b)^T (K^T b))``, ``K^T b`` accumulated on image 2's grid;
    * the expected cost ``sigma_n^2 sum_k w_k (1 + gain^2 |K_k(p)|^2)`` depends on the sub-pixel
      position, so plain least squares is *biased* towards half-pixel positions (about 0.5 sigma of
      the shift for a pure translation at 2 grey levels of noise). The estimate is the minimum of the
      corrected cost ``1/2 sum_k w_k r_k^2 - 1/2 sigma_n^2 gain^2 sum_k w_k |K_k(p)|^2`` whose
      expectation no longer depends on the noise (it also removes the noise's attenuation of
      ``gain``), reached by one Newton step from the converged plain least-squares solution;
    * the Jacobian comes from the noisy image 2 (errors in variables): ``N = J^T W J`` is inflated
      by the noise's own gradients, while those gradients times the template's noise add to the
      error (together about 10 % of the variance at 2 grey levels on our test texture). The sandwich
      uses ``N0 = N - sigma_n^2 E[Jn^T W Jn]`` (closed form from the prefilter's autocorrelation), or
      ``N`` itself where ``N0`` is not positive definite (noise comparable to the texture).

    ``"white"`` is the textbook estimator for comparison: plain least squares and
    ``cov = s0^2 [N^-1]_xx``, ``s0^2 = sum(w r^2) / (n - 8)``. In ``tests/test_lsm.py`` its mean
    ``e^T cov^-1 e`` is about 3.0 for sub-pixel translations and 2.2 under an affine distortion
    (instead of 2); with ``"interpolation"`` it is 2.05 and 1.98.

Accuracy
    ``sigma = sqrt(largest eigenvalue of cov)`` (pixels of the level matched): the standard
    deviation in the worst direction, the conservative choice for the ``max_sigma`` test.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from sfm.validation import as_points, in_range, positive, same_length

N_PARAMS = 8  # x2 (2), A (4, row-major), gain, offset
BLOCK_SAMPLES = 50_000  # template pixels iterated together at most (fastest at 40 000 - 60 000)


@dataclass(frozen=True)
class LsmOptions:
    """Options of :func:`least_squares_match` (lengths in pixels of the images matched).

    Attributes
    ----------
    patch_size : odd template side in pixels (>= 5); 15 gives 225 observations for 8 unknowns.
    gaussian_sigma : pixels; ``None`` weights all template pixels equally, otherwise pixel ``u``
        gets weight ``exp(-|u|^2 / (2 gaussian_sigma^2))`` (emphasises the centre, reduces the
        influence of the patch corners where an affine model of a curved surface fails first).
    max_iterations : Gauss-Newton iterations at most.
    tolerance : pixels; converged when the largest change of the mapped patch corners
        (``|dx2| + r |dA|_F``, r = patch radius) falls below it.
    ccc_min : the final correlation coefficient template / resampled patch must reach it.
    max_sigma : pixels; the accuracy ``sqrt(largest eigenvalue of cov)`` must not exceed it.
    max_shift : pixels; ``|x2 - x2_initial|`` beyond it is divergence (``None``: the patch radius).
    scale_range : (lo, hi); the singular values of ``A`` must stay inside, else divergence.
    noise_model : ``"interpolation"`` (bias-corrected, calibrated covariance; default) or
        ``"white"`` (textbook least squares and covariance, optimistic); see the module docstring.
    block_size : matches iterated together at most (a speed knob: blocks of a few hundred keep the
        arrays in the CPU cache; results do not depend on it). Blocks are also capped at
        ``BLOCK_SAMPLES`` template pixels (80 matches of 25 x 25 pixels).
    coarse_step : the coarse phase iterates on every ``coarse_step``-th template row and column
        through the centre (1: no coarse phase; also none when that leaves fewer than 7 x 7 pixels)
    coarse_tolerance : pixels; the coarse phase hands a match to the whole template when its step
        moves the patch corners by less than this (``max_iterations`` applies to each phase)
    max_relaxation : the whole template's Gauss-Newton steps are over-relaxed, by at most this
        factor (1: plain Gauss-Newton). The residuals of real images are not zero (noise, the affine
        model's misfit), so Gauss-Newton converges only linearly there, each step shorter than the
        last by a factor ``rho`` of 0.2 to 0.4 on the Strecha images; a step times ``1 / (1 - rho)``,
        ``rho`` the ratio of a match's last two steps, lands near the limit of the remaining ones.
        Where Gauss-Newton converges quadratically (``rho`` near 0) the steps stay plain.
        Convergence is judged on the plain step, so the fixed point is unchanged. On the 2254
        level-0 candidates of fountain 0000 | 0001 (31 x 31 pixels, with the coarse phase's 1.2):
        15 % less work (iterations weighted by their template pixels), 1574 successes instead of
        1576, and the distance to the converged minimum 0.03 of a match's standard deviation
        instead of 0.07 (median). On the small Middlebury images it gave fewer matches, so it is
        off by default and on for the level 0 of large images (``PairOptions.lsm_level0_large``).
    max_coarse_relaxation : the same for the coarse phase (far from the minimum large factors make
        some candidates diverge)
    """

    patch_size: int = 15
    gaussian_sigma: float | None = None
    max_iterations: int = 30
    tolerance: float = 1e-3
    ccc_min: float = 0.8
    max_sigma: float = 0.1
    max_shift: float | None = None
    scale_range: tuple[float, float] = (0.25, 4.0)
    noise_model: Literal["interpolation", "white"] = "interpolation"
    block_size: int = 200
    coarse_step: int = 2
    coarse_tolerance: float = 0.05
    max_relaxation: float = 1.0
    max_coarse_relaxation: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.patch_size, (int, np.integer)) or self.patch_size < 5 or self.patch_size % 2 == 0:
            raise ValueError(f"patch_size: must be an odd integer >= 5 (pixels), got {self.patch_size!r}")
        if self.gaussian_sigma is not None:
            positive("gaussian_sigma", self.gaussian_sigma)
        if not isinstance(self.max_iterations, (int, np.integer)) or self.max_iterations < 1:
            raise ValueError(f"max_iterations: must be an integer >= 1, got {self.max_iterations!r}")
        positive("tolerance", self.tolerance)
        in_range("ccc_min", self.ccc_min, -1.0, 1.0)
        positive("max_sigma", self.max_sigma)
        if self.max_shift is not None:
            positive("max_shift", self.max_shift)
        lo, hi = self.scale_range
        positive("scale_range[0]", lo)
        if not hi > lo:
            raise ValueError(f"scale_range: expected lo < hi, got {self.scale_range!r}")
        if not isinstance(self.block_size, (int, np.integer)) or self.block_size < 1:
            raise ValueError(f"block_size: must be an integer >= 1, got {self.block_size!r}")
        if not isinstance(self.coarse_step, (int, np.integer)) or self.coarse_step < 1:
            raise ValueError(f"coarse_step: must be an integer >= 1, got {self.coarse_step!r}")
        positive("coarse_tolerance", self.coarse_tolerance)
        in_range("max_relaxation", self.max_relaxation, 1.0, 3.0)
        in_range("max_coarse_relaxation", self.max_coarse_relaxation, 1.0, 3.0)
        if self.noise_model not in ("interpolation", "white"):
            raise ValueError(f"noise_model: must be 'interpolation' or 'white', got {self.noise_model!r}")

    @property
    def radius(self) -> int:
        """Half the patch side, pixels."""
        return self.patch_size // 2


@dataclass(frozen=True)
class LsmResult:
    """Per-match results of :func:`least_squares_match` (N matches).

    ``x2``, ``A``, ``gain``, ``offset`` are the last iterate (meaningless where ``converged`` is
    False); ``ccc`` is NaN where not converged, ``cov``, ``sigma``, ``noise`` also where
    ``ccc < ccc_min`` (such a match fails; its statistics are not computed).

    Attributes
    ----------
    x2 : (N, 2) pixels, image-2 position of the template centre ``x1``
    A : (N, 2, 2) linear part of the affine map image 1 -> image 2
    gain, offset : (N,) radiometric parameters (``T = gain * I2 + offset``, grey levels)
    ccc : (N,) correlation coefficient of template and resampled patch at the solution
    cov : (N, 2, 2) pixels^2, covariance of ``x2``
    sigma : (N,) pixels, ``sqrt(largest eigenvalue of cov)``
    noise : (N,) grey levels, estimated standard deviation of the image noise (per image)
    iterations : (N,) Gauss-Newton iterations used
    converged : (N,) the iteration converged without diverging or leaving an image
    success : (N,) ``converged & ccc >= ccc_min & sigma <= max_sigma``
    """

    x2: np.ndarray
    A: np.ndarray
    gain: np.ndarray
    offset: np.ndarray
    ccc: np.ndarray
    cov: np.ndarray
    sigma: np.ndarray
    noise: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    success: np.ndarray


# --------------------------------------------------------------------------- cubic B-spline interpolation

_Z = np.sqrt(3.0) - 2.0  # pole of the cubic B-spline prefilter
_PREFILTER_HALF = 12  # taps each side of the truncated prefilter, |z|^13 < 4e-8
#: (25,) impulse response ``h[m] = sqrt(3) z^|m|`` of the inverse of (1, 4, 1) / 6, truncated at |m| <= 12
PREFILTER = np.sqrt(3.0) * _Z ** np.abs(np.arange(-_PREFILTER_HALF, _PREFILTER_HALF + 1))
#: (4, 4) B-spline weights as polynomials: ``w_a(t) = sum_p _BSPLINE[a, p] t^p`` for the taps at -1, 0, 1, 2
_BSPLINE = np.array([[1.0, -3.0, 3.0, -1.0], [4.0, 0.0, -6.0, 3.0], [1.0, 3.0, 3.0, -3.0], [0.0, 0.0, 0.0, 1.0]]) / 6.0
_DBSPLINE = _BSPLINE[:, 1:] * np.arange(1, 4)  # d/dt of the weights, (4, 3)


def _noise_polynomial(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Ascending coefficients in t of ``u(t)^T R v(t)`` for tap polynomials ``left, right : (4, p)``;
    ``R[a, b] = sum_m h[m] h[m + a - b]`` is the autocorrelation of the prefilter, so this is the
    covariance factor of two linear functionals of spline-interpolated white noise."""
    lag = np.arange(4)
    rho = 3.0 * _Z**lag * (lag + (1 + _Z**2) / (1 - _Z**2))  # autocorrelation of h (closed form)
    R = rho[np.abs(lag[:, None] - lag[None, :])]
    Q = left.T @ R @ right  # Q[p, q] multiplies t^(p + q)
    return np.array([np.fliplr(Q).trace(offset=Q.shape[1] - 1 - s) for s in range(Q.shape[0] + Q.shape[1] - 1)])


_PREFILTER32 = PREFILTER.astype(np.float32)
_Q = _noise_polynomial(_BSPLINE, _BSPLINE)  # var of interpolated noise / sigma^2 along one axis
_DQ = _Q[1:] * np.arange(1, 7)  # its derivative w.r.t. t
_QD = _noise_polynomial(_DBSPLINE, _DBSPLINE)  # var of the interpolant's derivative / sigma^2


def _polyval(coef: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Horner evaluation of ascending coefficients ``coef`` at ``t``."""
    out = np.full_like(t, coef[-1])
    for c in coef[-2::-1]:
        out *= t
        out += c
    return out


def spline_coefficients(image: np.ndarray) -> np.ndarray:
    """Cubic B-spline coefficients ``c`` of an (H, W) image (mirror boundaries) such that
    ``sum_ij c_ij beta3(x - i) beta3(y - j)`` interpolates the pixel values."""
    return _prefilter(_as_image("image", image))


def _prefilter(image: np.ndarray) -> np.ndarray:
    """:func:`spline_coefficients` of a validated (H, W) float64 image."""
    return cv2.sepFilter2D(image, cv2.CV_64F, PREFILTER, PREFILTER, borderType=cv2.BORDER_REFLECT_101)


def _sample_coefficients(image: np.ndarray) -> np.ndarray:
    """The spline coefficients LSM samples: of a validated (H, W) float64 image, in single precision.

    Single precision doubles the speed of the prefilter and of the gathers; the errors are ~1e-6
    grey levels (of 1) against noise of ~1e-2 (positions, residuals and normal equations stay in
    double precision)."""
    img = image.astype(np.float32)
    return cv2.sepFilter2D(img, cv2.CV_32F, _PREFILTER32, _PREFILTER32, borderType=cv2.BORDER_REFLECT_101)


@dataclass(frozen=True, eq=False)
class SplineImage:
    """The cubic B-spline of an image, to interpolate it repeatedly without recomputing the
    coefficients (:func:`least_squares_match` recomputes them on every call otherwise).

    Build it with :meth:`from_image`. It holds the coefficients of the pixels at that time (a new,
    read-only array): later changes of the source image are not seen.

    Attributes
    ----------
    coefficients : (H, W) float32 spline coefficients of the image, as :func:`least_squares_match`
        samples them (:func:`spline_coefficients` in single precision; read-only)
    """

    coefficients: np.ndarray

    @classmethod
    def from_image(cls, image: np.ndarray) -> SplineImage:
        """The spline of an (H, W) grey image (validated as in :func:`least_squares_match`)."""
        coeffs = _sample_coefficients(_as_image("image", image))
        coeffs.flags.writeable = False
        return cls(coeffs)


@dataclass(frozen=True)
class _Taps:
    """Spline taps of M sample points: top-left tap (ix, iy) (M,), the fractions tx, ty (M,), the
    x/y weights and their derivatives (4, M) (tap-major: long inner loops)."""

    ix: np.ndarray
    iy: np.ndarray
    tx: np.ndarray
    ty: np.ndarray
    wx: np.ndarray
    wy: np.ndarray
    dwx: np.ndarray | None
    dwy: np.ndarray | None

    def rows(self, keep: np.ndarray, n: int, derivatives: bool = True) -> _Taps:
        """The taps of the matches ``keep`` (boolean over K matches of ``n`` samples each); without
        ``derivatives`` the weights' derivatives are left out (None: the statistics need none)."""
        sel = (np.flatnonzero(keep)[:, None] * n + np.arange(n)).ravel()
        fields = ("ix", "iy", "tx", "ty", "wx", "wy") + (("dwx", "dwy") if derivatives else ())
        taken = [np.take(getattr(self, f), sel, axis=-1) for f in fields]
        return _Taps(*taken) if derivatives else _Taps(*taken, None, None)


def _bspline_weights(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cubic B-spline weights of the taps at -1, 0, 1, 2 for fractions ``t : (M,)`` and d/dt: (4, M) each."""
    t2, s = t * t, 1.0 - t
    w, dw = np.empty((4, len(t)), t.dtype), np.empty((4, len(t)), t.dtype)
    np.multiply(s, s, out=dw[0])
    np.multiply(dw[0], s, out=w[0])
    w[0] *= 1.0 / 6.0
    dw[0] *= -0.5
    np.multiply(t2, t, out=w[3])
    w[3] *= 1.0 / 6.0
    np.multiply(t2, 0.5, out=dw[3])
    np.multiply(w[3], 3.0, out=w[1])  # (3 t^3 - 6 t^2 + 4) / 6 = t^3 / 2 - t^2 + 2 / 3
    w[1] -= t2
    w[1] += 2.0 / 3.0
    np.multiply(dw[3], 3.0, out=dw[1])  # 1.5 t^2 - 2 t
    dw[1] -= t
    dw[1] -= t
    np.add(w[0], w[1], out=w[2])  # the weights sum to one, their derivatives to zero
    w[2] += w[3]
    np.subtract(1.0, w[2], out=w[2])
    np.add(dw[0], dw[1], out=dw[2])
    dw[2] += dw[3]
    np.negative(dw[2], out=dw[2])
    return w, dw


def _taps(x: np.ndarray, y: np.ndarray, shape: tuple[int, int], dtype=np.float64) -> tuple[_Taps, np.ndarray]:
    """Taps of points ``(x, y) : (M,)`` in an image of ``shape`` (H, W) and the (M,) mask of points whose
    4x4 neighbourhood lies inside (``1 <= x < W - 2``); outside points are clamped (their values are junk).
    The weights are in ``dtype`` (that of the coefficients they multiply), the fractions in float64."""
    h, w = shape
    fx, fy = np.floor(x), np.floor(y)
    inside = (fx >= 1) & (fx <= w - 3) & (fy >= 1) & (fy <= h - 3)
    if inside.all():  # the common case: no clamping, and the fractions lie in [0, 1) already
        tx, ty = x - fx, y - fy
    else:
        fx, fy = np.clip(fx, 1, w - 3), np.clip(fy, 1, h - 3)
        tx, ty = np.clip(x - fx, 0.0, 1.0), np.clip(y - fy, 0.0, 1.0)
    wx, dwx = _bspline_weights(tx.astype(dtype, copy=False))  # in the dtype of the coefficients
    wy, dwy = _bspline_weights(ty.astype(dtype, copy=False))
    return _Taps(fx.astype(np.int32) - 1, fy.astype(np.int32) - 1, tx, ty, wx, wy, dwx, dwy), inside


def _gather(coeffs: np.ndarray, taps: _Taps) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spline values, d/dx and d/dy of the interpolant (M,) each at the taps."""
    w = coeffs.shape[1]
    offs = (np.arange(4)[:, None] * w + np.arange(4)[None, :]).ravel()
    base = taps.iy.astype(np.intp) * w + taps.ix
    vals = np.take(coeffs.ravel(), offs[:, None] + base[None, :]).reshape(4, 4, -1)  # [row, col, m]
    along_x = np.einsum("abm,bm->am", vals, taps.wx)
    along_dx = np.einsum("abm,bm->am", vals, taps.dwx)
    return (np.einsum("am,am->m", along_x, taps.wy), np.einsum("am,am->m", along_dx, taps.wy),
            np.einsum("am,am->m", along_x, taps.dwy))


def sample_spline(image: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cubic B-spline interpolation (prefiltered, so it passes through the pixel values) with the
    analytic gradient of the interpolant.

    Parameters
    ----------
    image : (H, W) float grey image
    xy : (M, 2) pixels (centre of the top-left pixel at (0, 0))

    Returns
    -------
    values : (M,) grey levels (NaN outside)
    gradient : (M, 2) grey levels per pixel, (d/dx, d/dy) (NaN outside)
    inside : (M,) the 4x4 neighbourhood of the point lies inside the image (``1 <= x < W - 2``)
    """
    coeffs = spline_coefficients(image)
    pts = as_points("xy", xy)
    taps, inside = _taps(pts[:, 0], pts[:, 1], coeffs.shape)
    value, gx, gy = _gather(coeffs, taps)
    grad = np.stack([gx, gy], axis=-1)
    value[~inside] = np.nan
    grad[~inside] = np.nan
    return value, grad, inside


def interpolated_noise_factor(t: np.ndarray) -> np.ndarray:
    """Variance factor ``|K|^2`` of white noise interpolated by the cubic spline at fractional
    offsets ``t : (..., 2)`` (pixels, in [0, 1)) from the pixel centre: 1 at 0, 0.57 at (0.5, 0.5)."""
    t = np.asarray(t, dtype=np.float64)
    return _polyval(_Q, t[..., 0]) * _polyval(_Q, t[..., 1])


# --------------------------------------------------------------------------- least-squares matching


def _as_image(name: str, image) -> np.ndarray:
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or min(img.shape) < 4:
        raise ValueError(f"{name}: expected a grey image of shape (H, W) with H, W >= 4, got {img.shape}")
    if not np.isfinite(img).all():
        raise ValueError(f"{name}: has NaN or infinite values")
    return img


def _as_affines(A, n: int) -> np.ndarray:
    if A is None:
        return np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
    arr = np.asarray(A, dtype=np.float64)
    if arr.shape != (n, 2, 2):
        raise ValueError(f"A: expected shape ({n}, 2, 2), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError("A: has NaN or infinite values")
    return arr.copy()


def _template(image1: np.ndarray, x1: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Templates on the integer grid around ``round(x1)``: values (N, n), offsets ``grid - x1``
    (N, 2, n), template inside image 1 (N,)."""
    h, w = image1.shape
    c = np.rint(x1).astype(np.intp)
    inside = (c[:, 0] >= radius) & (c[:, 0] < w - radius) & (c[:, 1] >= radius) & (c[:, 1] < h - radius)
    c = np.where(inside[:, None], c, radius)
    size = 2 * radius + 1
    u = np.arange(-radius, radius + 1, dtype=np.float64)
    gx, gy = np.meshgrid(u, u)  # row-major patch: index = (v + r) * s + (u + r)
    windows = np.lib.stride_tricks.sliding_window_view(image1, (size, size))  # [top, left, v, u], a view
    values = windows[c[:, 1] - radius, c[:, 0] - radius].reshape(len(c), size * size)
    return values, np.stack([gx.ravel(), gy.ravel()])[None] + (c - x1)[:, :, None], inside


def _coarse_samples(options: LsmOptions) -> np.ndarray | None:
    """Indices of the coarse phase's template pixels (every ``coarse_step``-th row and column through
    the centre), or None without a coarse phase (``coarse_step`` 1, or fewer than 7 x 7 pixels)."""
    r, step = options.radius, options.coarse_step
    u = np.arange(-r, r + 1)
    keep = u % step == 0
    if step == 1 or keep.sum() < 7:
        return None
    return np.flatnonzero(np.outer(keep, keep).ravel())


def _weights(options: LsmOptions) -> np.ndarray:
    """(n,) template weights (ones, or the Gaussian window)."""
    r = options.radius
    if options.gaussian_sigma is None:
        return np.ones((2 * r + 1) ** 2)
    g = np.exp(-0.5 * (np.arange(-r, r + 1) / options.gaussian_sigma) ** 2)
    return np.outer(g, g).ravel()


def _pearson(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise correlation coefficients of (K, n) arrays (0 where a row is constant)."""
    a = a - a.mean(axis=1, keepdims=True)
    b = b - b.mean(axis=1, keepdims=True)
    den = np.sqrt((a * a).sum(1) * (b * b).sum(1))
    return np.where(den > 0, (a * b).sum(1) / np.where(den > 0, den, 1.0), 0.0)


def _jacobian(grad: np.ndarray, values: np.ndarray, d: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """(K, 8, n) derivatives (transposed Jacobian) of the model ``gain * I2(x2 + A d) + offset`` w.r.t.
    (x2, A row-major, gain, offset); ``grad, d : (K, 2, n)``, ``values : (K, n)``."""
    g = grad * gain[:, None, None]
    Jt = np.empty((len(values), N_PARAMS, values.shape[1]))
    Jt[:, 0:2] = g
    Jt[:, 2:4] = g[:, 0:1] * d  # dm/dA_0j = gain g_x d_j
    Jt[:, 4:6] = g[:, 1:2] * d
    Jt[:, 6] = values
    Jt[:, 7] = 1.0
    return Jt


@dataclass(frozen=True)
class _NoisePolynomials:
    """The one-axis noise factors of K x n spline samples, (K, n) each: ``q = w^T R w`` (the variance
    factor of interpolated white noise along x and y) and its derivative ``dq`` w.r.t. the fraction.
    Computed once per converged block and shared by :func:`_noise_factors` and
    :func:`_gradient_noise_normal`."""

    qx: np.ndarray
    qy: np.ndarray
    dqx: np.ndarray
    dqy: np.ndarray

    @classmethod
    def of(cls, taps: _Taps, shape: tuple[int, int]) -> _NoisePolynomials:
        return cls(_polyval(_Q, taps.tx).reshape(shape), _polyval(_Q, taps.ty).reshape(shape),
                   _polyval(_DQ, taps.tx).reshape(shape), _polyval(_DQ, taps.ty).reshape(shape))


def _noise_factors(taps: _Taps, shape: tuple[int, int],
                   polys: _NoisePolynomials | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``|K_k|^2 : (K, n)`` (variance factor of interpolated white noise) and its derivative w.r.t.
    the sample position, (K, 2, n); ``shape = (K, n)``; ``polys``: the taps' factors if known."""
    p = _NoisePolynomials.of(taps, shape) if polys is None else polys
    return p.qx * p.qy, np.stack([p.dqx * p.qy, p.qx * p.dqy], axis=1)


def _noise_variance(r: np.ndarray, k2: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """(K,) ``sigma_n^2`` per match from residuals ``r : (K, n)`` under the equal-noise model."""
    n = r.shape[1]
    return (r * r).sum(1) / ((1.0 + (gain * gain)[:, None] * k2).sum(1) * (n - N_PARAMS) / n)


def _gradient_noise_normal(taps: _Taps, d: np.ndarray, gain: np.ndarray, wts: np.ndarray,
                           polys: _NoisePolynomials | None = None) -> np.ndarray:
    """(K, 8, 8) ``E[Jn^T W Jn] / sigma_n^2``: what the interpolated noise of image 2 adds to the
    normal matrix through the Jacobian (noisy gradients and values), ``d : (K, 2, n)``; ``polys``:
    the taps' noise factors if known.

    Per sample, ``(dn/dx, dn/dy, n)`` has covariance ``sigma_n^2 S`` with ``S`` built from the
    one-axis factors ``q = w^T R w``, ``s = w'^T R w = q'/2`` and ``qd = w'^T R w'``."""
    k, _, n = d.shape
    shape = (k, n)
    p = _NoisePolynomials.of(taps, shape) if polys is None else polys
    qx, qy = p.qx, p.qy
    sx, sy = 0.5 * p.dqx, 0.5 * p.dqy
    rx, ry = _polyval(_QD, taps.tx).reshape(shape), _polyval(_QD, taps.ty).reshape(shape)
    V = np.concatenate([np.ones((k, 1, n)), d], axis=1) * gain[:, None, None]  # (K, 3, n): gain (1, d_x, d_y)
    # the noise's gradient enters the columns (x2_x, A_00, A_01) as V^T dn/dx and (x2_y, A_10, A_11) as
    # V^T dn/dy (see _jacobian); the noise itself the gain column
    cols = (np.array([0, 2, 3]), np.array([1, 4, 5]))
    S = ((rx * qy, sx * sy, sx * qy), (sx * sy, qx * ry, qx * sy), (sx * qy, qx * sy, qx * qy))
    out = np.zeros((k, N_PARAMS, N_PARAMS))
    for a in range(2):
        for b in range(a, 2):
            block = (V * (S[a][b] * wts)[:, None, :]) @ V.transpose(0, 2, 1)
            out[:, cols[a][:, None], cols[b][None, :]] = block
            out[:, cols[b][:, None], cols[a][None, :]] = block.transpose(0, 2, 1)
        cross = (V * (S[a][2] * wts)[:, None, :]).sum(axis=2)  # (K, 3)
        out[:, cols[a], 6] = cross
        out[:, 6, cols[a]] = cross
    out[:, 6, 6] = (S[2][2] * wts).sum(axis=1)
    return out


def _noise_gradient(k2: np.ndarray, dk2: np.ndarray, d: np.ndarray, gain: np.ndarray, wts: np.ndarray) -> np.ndarray:
    """(K, 8) gradient of ``S = gain^2 sum_k w_k |K_k|^2`` w.r.t. (x2, A, gain, offset); ``dk2, d : (K, 2, n)``."""
    wg = dk2 * wts  # (K, 2, n)
    g2 = (gain * gain)[:, None]
    dA = (wg @ d.transpose(0, 2, 1)).reshape(-1, 4)  # dS/dA_ij = sum_k w_k d|K_k|^2/dpos_i d_j
    dgain = 2.0 * gain * (k2 @ wts)
    return np.concatenate([g2 * wg.sum(2), g2 * dA, dgain[:, None], np.zeros((len(gain), 1))], axis=1)


#: autocorrelation ``r[l] = sum_m h[m] h[m + l]`` of the truncated prefilter, lags -24..24
_PREFILTER_AUTOCORRELATION = np.correlate(PREFILTER, PREFILTER, mode="full")


def _interpolation_gram(taps: _Taps, b: np.ndarray) -> np.ndarray:
    """``(K^T b)^T (K^T b)`` for each match: (K, c, c), ``K = B P^-1`` the spline interpolation
    (B-spline taps ``B`` after the prefilter ``P^-1``, symmetric) applied to ``b : (K, c, n)``.

    ``B^T b`` lives on a local window of image 2 (side ``L``); ``P^-T P^-1`` is the separable
    Toeplitz matrix of the prefilter's autocorrelation, of which only its ``L x L`` block acts on
    the window, so the Gram matrix is ``sum(g_a * (T g_b T))`` with ``g = B^T b`` and ``T`` that block:
    two ``L^3`` products per column."""
    k, c, n = b.shape
    ix, iy = taps.ix.reshape(k, n), taps.iy.reshape(k, n)
    ox, oy = ix.min(axis=1, keepdims=True), iy.min(axis=1, keepdims=True)
    side = int(max((ix - ox).max(), (iy - oy).max())) + 4
    base = (np.arange(k)[:, None] * side * side + (iy - oy) * side + (ix - ox)).reshape(-1)  # (K*n,)
    keys = ((np.arange(4)[:, None] * side + np.arange(4)[None, :]).reshape(16, 1) + base[None, :]).ravel()
    w = (taps.wy[:, None, :] * taps.wx[None, :, :]).reshape(16, k * n).astype(np.float64)  # [row * 4 + col, m]
    half = len(_PREFILTER_AUTOCORRELATION) // 2
    lag = np.arange(side)
    lags = np.abs(lag[:, None] - lag[None, :])
    T = np.where(lags <= half, _PREFILTER_AUTOCORRELATION[half + np.minimum(lags, half)], 0.0)
    g = np.empty((k, c, side, side))
    for col in range(c):
        contrib = (w * b[:, col].reshape(1, -1)).ravel()
        g[:, col] = np.bincount(keys, weights=contrib, minlength=k * side * side).reshape(k, side, side)  # B^T b
    tg = (T @ g @ T).reshape(k, c, -1)
    return g.reshape(k, c, -1) @ tg.transpose(0, 2, 1)


def _covariance(Jt: np.ndarray, N: np.ndarray, d: np.ndarray, wts: np.ndarray, r: np.ndarray, taps: _Taps,
                gain: np.ndarray, mode: str, polys: _NoisePolynomials | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2, 2) covariance of x2 and (K,) noise standard deviation (grey levels), see the module
    docstring; ``polys``: the taps' noise factors if known."""
    n = r.shape[1]
    if mode == "white":
        s02 = (r * r) @ wts / (n - N_PARAMS)
        return s02[:, None, None] * np.linalg.inv(N)[:, :2, :2], np.sqrt(s02)
    polys = _NoisePolynomials.of(taps, r.shape) if polys is None else polys
    k2, _ = _noise_factors(taps, r.shape, polys)
    var = _noise_variance(r, k2, gain)
    # N of the noise-free Jacobian: N minus the noise's expected share (errors in variables); where
    # that is not positive definite (noise comparable to the texture, a poor fit) N itself
    N0 = N - var[:, None, None] * _gradient_noise_normal(taps, d, gain, wts, polys)
    Ninv = np.linalg.inv(np.where(_well_conditioned(N0)[:, None, None], N0, N))
    b = (Ninv[:, :2, :] @ Jt) * wts  # (K, 2, n): dx2 = b r
    cov = b @ b.transpose(0, 2, 1) + (gain * gain)[:, None, None] * _interpolation_gram(taps, b)
    return var[:, None, None] * cov, np.sqrt(var)


def _positive_definite(N: np.ndarray) -> np.ndarray:
    """(K,) the symmetric (K, 8, 8) matrices are numerically positive definite: a batched Cholesky
    factorization succeeds (the common case, one LAPACK call), else :func:`_well_conditioned` decides
    per matrix. Enough for a step; the covariance asks for :func:`_well_conditioned` itself."""
    try:
        np.linalg.cholesky(N)
    except np.linalg.LinAlgError:
        return _well_conditioned(N)
    return np.ones(len(N), dtype=bool)


def _well_conditioned(N: np.ndarray, limit: float = 1e-12) -> np.ndarray:
    """(K,) the symmetric (K, 8, 8) matrices have ``lambda_min / lambda_max > limit`` after Jacobi
    scaling (so they are positive definite)."""
    diag = np.einsum("kii->ki", N)
    s = 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0))
    ev = np.linalg.eigvalsh(N * s[:, :, None] * s[:, None, :])
    return (diag > 0).all(axis=1) & (ev[:, 0] > limit * ev[:, -1])


def _singular_values_2x2(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Largest and smallest singular values and the determinant of (K, 2, 2) matrices, in closed
    form: ``s_max,min^2 = (|A|_F^2 +- sqrt(|A|_F^4 - 4 det^2)) / 2`` (NaN where ``A`` is not finite)."""
    a, b, c, d = A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1]
    det = a * d - b * c
    # s_max + s_min = |(a + d, c - b)|, s_max - s_min = |(a - d, c + b)| (exact, no cancellation)
    plus, minus = np.hypot(a + d, c - b), np.hypot(a - d, c + b)
    return 0.5 * (plus + minus), 0.5 * np.abs(plus - minus), det


def _largest_eigenvalue(cov: np.ndarray) -> np.ndarray:
    """(K,) largest eigenvalue of symmetric (K, 2, 2) matrices."""
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    return 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b)


@dataclass
class _State:
    """Mutable per-match state of the iteration (N matches)."""

    x2: np.ndarray
    A: np.ndarray
    gain: np.ndarray
    offset: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    ccc: np.ndarray
    cov: np.ndarray
    noise: np.ndarray
    last_moved: np.ndarray  # (N,) corner motion of the previous plain step of the phase (NaN: none)

    def move(self, idx: np.ndarray, step: np.ndarray) -> None:
        """Add the (K, 8) parameter increments ``step`` (x2, A row-major, gain, offset) to matches ``idx``."""
        self.x2[idx] += step[:, :2]
        self.A[idx] += step[:, 2:6].reshape(-1, 2, 2)
        self.gain[idx] += step[:, 6]
        self.offset[idx] += step[:, 7]


def _initial_state(x2: np.ndarray, A: np.ndarray) -> _State:
    """State of N matches before the iteration (gain 1, offset 0, nothing converged)."""
    n = len(x2)
    return _State(x2=x2.copy(), A=A, gain=np.ones(n), offset=np.zeros(n), iterations=np.zeros(n, dtype=np.intp),
                  converged=np.zeros(n, dtype=bool), ccc=np.full(n, np.nan), cov=np.full((n, 2, 2), np.nan),
                  noise=np.full(n, np.nan), last_moved=np.full(n, np.nan))


def _start_radiometry(state: _State, idx: np.ndarray, coeffs2: np.ndarray, template: np.ndarray,
                      d_all: np.ndarray) -> tuple[np.ndarray, tuple]:
    """Gain and offset of the matches ``idx`` from the moments of template and initial patch; returns
    the indices whose initial patch lies inside image 2 and their :func:`_sample` (the first iterate's)."""
    taps, values, grad, inside = _sample(coeffs2, state.x2[idx], state.A[idx], d_all[idx])
    s_t, s_v = template[idx].std(axis=1), values.std(axis=1)
    state.gain[idx] = np.where(s_v > 0, s_t / np.where(s_v > 0, s_v, 1.0), 1.0)
    state.offset[idx] = template[idx].mean(axis=1) - state.gain[idx] * values.mean(axis=1)
    if not inside.all():
        taps, values, grad = taps.rows(inside, values.shape[1]), values[inside], grad[inside]
    return idx[inside], (taps, values, grad, inside[inside])


def _sample(coeffs2: np.ndarray, x2: np.ndarray, A: np.ndarray, d: np.ndarray):
    """Spline samples of image 2 (coefficients ``coeffs2``) at ``x2 + A d`` (``d : (K, 2, n)``): taps,
    values (K, n), gradients (K, 2, n), inside (K,)."""
    k, _, n = d.shape
    pos = x2[:, :, None] + A @ d
    taps, inside = _taps(pos[:, 0].ravel(), pos[:, 1].ravel(), coeffs2.shape, coeffs2.dtype)
    values, gx, gy = _gather(coeffs2, taps)
    grad = np.stack([gx.reshape(k, n), gy.reshape(k, n)], axis=1)
    return taps, values.reshape(k, n), grad, inside.reshape(k, n).all(axis=1)


def _iterate(state: _State, active: np.ndarray, coeffs2: np.ndarray, template: np.ndarray,
             d_all: np.ndarray, x2_start: np.ndarray, wts: np.ndarray, opt: LsmOptions, sample: tuple | None,
             final: bool, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """One Gauss-Newton step of the matches ``active`` (indices into the N matches).

    ``template, d_all`` hold the template pixels iterated on ((N, n), (N, 2, n)), ``wts`` their
    weights (n,); ``sample``: :func:`_sample` at the current iterate when already known. A match
    whose step moves the patch corners by less than ``tolerance`` is done; on the ``final`` phase
    its statistics are computed from this evaluation into ``state`` and, under
    ``noise_model="interpolation"``, one Newton step with the same normal matrix carries it from
    the minimum of the plain cost to that of the bias-corrected cost (module docstring): the
    correction is a fraction of the shift's standard deviation, so one step is enough, and the
    iteration itself runs on the plain cost, whose Gauss-Newton steps converge without the
    correction's periodic term. Returns the indices still active and those done.
    """
    d, gain = d_all[active], state.gain[active]
    if sample is None:
        sample = _sample(coeffs2, state.x2[active], state.A[active], d)
    taps, values, grad, inside = sample
    r = template[active] - (gain[:, None] * values + state.offset[active, None])
    Jt = _jacobian(grad, values, d, gain)
    JtW = Jt if opt.gaussian_sigma is None else Jt * wts  # unit weights: skip the product
    N = JtW @ Jt.transpose(0, 2, 1)
    rhs = (JtW @ r[..., None])[..., 0]
    cond_ok = _positive_definite(N)
    step = np.linalg.solve(np.where(cond_ok[:, None, None], N, np.eye(N_PARAMS)), rhs[..., None])[..., 0]
    moved = np.linalg.norm(step[:, :2], axis=1) + opt.radius * np.linalg.norm(step[:, 2:6], axis=1)
    # over-relaxation from the observed rate of convergence rho (the ratio of the last two plain
    # steps): steps times 1 / (1 - rho) (see LsmOptions.max_relaxation)
    rho = np.nan_to_num(moved / state.last_moved[active], nan=0.0, posinf=0.0)
    omega = np.minimum(1.0 / (1.0 - np.clip(rho, 0.0, 0.9)), opt.max_relaxation if final else opt.max_coarse_relaxation)
    state.last_moved[active] = moved
    state.move(active, step * omega[:, None])
    state.iterations[active] += 1

    lo, hi = opt.scale_range
    max_shift = float(opt.radius) if opt.max_shift is None else opt.max_shift
    s_max, s_min, det = _singular_values_2x2(state.A[active])
    bad = (~inside | ~cond_ok | ~np.isfinite(step).all(axis=1) | (state.gain[active] <= 0)
           | (np.linalg.norm(state.x2[active] - x2_start[active], axis=1) > max_shift)
           | ~(det > 0) | ~(s_max <= hi) | ~(s_min >= lo))
    done = ~bad & (moved < tolerance)
    if final and done.any():  # the step was below the tolerance: the statistics of this evaluation are final
        idx = active[done]
        state.converged[idx] = True
        state.ccc[idx] = _pearson(template[idx], values[done])
        fit = done.copy()  # the others fail on the CCC: their statistics are not needed
        fit[done] = state.ccc[idx] >= opt.ccc_min
        if fit.any():
            idx = active[fit]
            Jt, N, taps, rs, gs, ds = Jt[fit], N[fit], taps.rows(fit, len(wts), derivatives=False), r[fit], gain[fit], d[fit]
            polys = None
            if opt.noise_model == "interpolation":  # one Newton step from the plain to the noise-corrected cost
                polys = _NoisePolynomials.of(taps, rs.shape)
                k2, dk2 = _noise_factors(taps, rs.shape, polys)
                g = 0.5 * _noise_variance(rs, k2, gs)[:, None] * _noise_gradient(k2, dk2, ds, gs, wts)
                ok = _well_conditioned(N)
                corr = np.linalg.solve(np.where(ok[:, None, None], N, np.eye(N_PARAMS)), g[..., None])[..., 0]
                state.move(idx, np.where(ok[:, None], corr, 0.0))
            state.cov[idx], state.noise[idx] = _covariance(Jt, N, ds, wts, rs, taps, gs, opt.noise_model, polys)
    return active[~bad & ~done], active[done]


def least_squares_match(image1: np.ndarray, image2: np.ndarray | SplineImage, x1: np.ndarray, x2: np.ndarray,
                        A: np.ndarray | None = None, options: LsmOptions | None = None) -> LsmResult:
    """Affine least-squares matching of all pairs ``(x1[k], x2[k])`` at once.

    Parameters
    ----------
    image1, image2 : (H, W) float64 grey images in [0, 1] (the same pyramid level); ``image2`` may be
        a :class:`SplineImage` (``SplineImage.from_image(image2)``, built once and passed to every
        call that matches into that image: the spline coefficients are then not recomputed)
    x1 : (N, 2) pixels, template centres in image 1 (fixed)
    x2 : (N, 2) pixels, approximate positions of ``x1`` in image 2
    A : (N, 2, 2) approximate linear parts of the affine image 1 -> image 2 (identity when omitted;
        from rotation-normalized correlation use :func:`matching.correlation.initial_affine`)
    options : :class:`LsmOptions`

    Returns
    -------
    :class:`LsmResult`. ``x2``, ``A``, ``gain``, ``offset`` are the last iterate (meaningless where
    ``converged`` is False); ``ccc`` is NaN where not converged, ``cov``, ``sigma``, ``noise`` also
    where ``ccc < ccc_min``.
    """
    opt = options or LsmOptions()
    if not isinstance(opt, LsmOptions):
        raise ValueError(f"options: expected LsmOptions, got {type(opt).__name__}")
    img1 = _as_image("image1", image1)
    if isinstance(image2, SplineImage):
        coeffs2 = image2.coefficients
    else:
        coeffs2 = _sample_coefficients(_as_image("image2", image2))
    p1, p2 = as_points("x1", x1), as_points("x2", x2)
    same_length(("x1", "x2"), p1, p2)
    wts = _weights(opt)
    template, d_all, ok_template = _template(img1, p1, opt.radius)
    state = _initial_state(p2, _as_affines(A, len(p1)))
    sub = _coarse_samples(opt)
    phases = [] if sub is None else [((template[:, sub], d_all[:, :, sub], wts[sub]), False, opt.coarse_tolerance)]
    phases.append(((template, d_all, wts), True, opt.tolerance))
    todo = np.flatnonzero(ok_template)
    for (tpl, dd, w), final, tol in phases:  # the coarse phase (if any) hands its converged matches on
        block = max(1, min(opt.block_size, BLOCK_SAMPLES // len(w)))
        state.last_moved[:] = np.nan  # the rate of convergence is observed anew in each phase
        ready = []
        for start in range(0, len(todo), block):  # blocks keep the arrays in cache
            idx = todo[start:start + block]
            if final and sub is not None:  # from the coarse phase's iterate
                active, sample = idx, None
            else:
                active, sample = _start_radiometry(state, idx, coeffs2, tpl, dd)
            for it in range(opt.max_iterations):
                if active.size == 0:
                    break
                active, done = _iterate(state, active, coeffs2, tpl, dd, p2, w, opt, sample if it == 0 else None,
                                        final, tol)
                ready.append(done)
        todo = np.concatenate(ready) if ready else todo[:0]

    sigma = np.sqrt(np.maximum(_largest_eigenvalue(np.where(state.converged[:, None, None], state.cov, 0.0)), 0.0))
    sigma[~state.converged] = np.nan
    success = (state.converged & (np.nan_to_num(state.ccc, nan=-2.0) >= opt.ccc_min)
               & (np.nan_to_num(sigma, nan=np.inf) <= opt.max_sigma))
    return LsmResult(x2=state.x2, A=state.A, gain=state.gain, offset=state.offset, ccc=state.ccc, cov=state.cov,
                     sigma=sigma, noise=state.noise, iterations=state.iterations, converged=state.converged,
                     success=success)
