"""Synthetic grey images with exact ground truth, for the tests of the matching chain.

A *texture* is a continuous grey-value function ``f(x)`` on the plane, ``x`` in pixels of the
first image (our convention: centre of the top-left pixel at (0, 0)). An image is ``f`` point-
sampled at pixel centres, so a pair made with a transform ``T`` (a 3 x 3 homography from
image-1 to image-2 pixels, affine when its last row is ``(0, 0, 1)``) is::

    image1(x) = f(x) + noise1,        image2(y) = f(T^-1(y)) + noise2,

i.e. ``image2(T(x)) = image1(x)`` up to the noise, at every point, with no interpolation:
:class:`ProceduralTexture` is evaluated analytically wherever it is sampled. Its value range
is [0, 1] (clipped), mostly within [0.1, 0.9].

:class:`ProceduralTexture` (no external files): a sum of smooth random fields at several scales
(uniform cubic B-splines with random coefficients, ``scale`` pixels between knots, each of
standard deviation ``amplitude`` on average) plus random convex polygons with blurred edges
(the product over the edges of ``Phi(d / edge_sigma)``, ``d`` the signed distance to the edge,
``Phi`` the normal CDF), painted over each other. The polygons give corners, the fields texture
everywhere.

:class:`RasterTexture`: a real image used as the scene, for tests that want natural texture:
the raster (e.g. a photograph, with ``factor`` raster pixels per image pixel) is blurred by a
Gaussian of ``0.5 factor`` raster pixels and sampled by Lanczos interpolation, so the relation
above holds up to that interpolation's small error (the blurred raster is smooth at its own
pixel size).

Sampling is by points, without a pixel-area integral: an image that sees the texture at a
smaller scale (a zoom-out) is less anti-aliased than image 1.

:func:`corner_image`: ideal blurred X-junctions or L-corners at known sub-pixel positions, for
the Förstner sub-pixel tests. Noise standard deviations are in grey levels of 255 (the images
are in [0, 1]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral
from typing import NamedTuple

import cv2
import numpy as np
from scipy.special import ndtr

from sfm.conventions import make_rng
from sfm.validation import as_matrix, as_points, positive

#: Knot spacings of the smooth fields of :func:`make_texture`, pixels.
DEFAULT_SCALES = (2.0, 4.0, 8.0, 16.0, 32.0)
#: Standard deviation of each smooth field of :func:`make_texture`, grey values in [0, 1].
DEFAULT_AMPLITUDE = 0.06
#: Blur of the polygon edges of :func:`make_texture` and of :func:`corner_image`, pixels.
DEFAULT_EDGE_SIGMA = 0.7
#: Mean grey value of a procedural texture.
_BASE = 0.5
#: Points per row of the maps given to ``cv2.remap`` by :meth:`RasterTexture.sample`.
_REMAP_ROW = 1024
#: ``integral of B3(x)^2 dx`` of the cubic B-spline: the mean of the sum of squared weights per axis.
_BSPLINE_SQUARE_INTEGRAL = 151.0 / 315.0


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < minimum:
        raise ValueError(f"{name}: must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_shape(name: str, shape) -> tuple[int, int]:
    try:
        h, w = shape
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected (H, W), got {shape!r}") from exc
    return _check_int(f"{name}[0] (height)", h, 1), _check_int(f"{name}[1] (width)", w, 1)


def _check_noise(value) -> float:
    v = float(value)
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"noise_sigma: must be a finite number >= 0 (grey levels of 255), got {value!r}")
    return v


def pixel_grid(shape: tuple[int, int]) -> np.ndarray:
    """(H * W, 2) pixel centres ``(x, y)`` of an image of ``shape = (H, W)``, row by row."""
    h, w = _check_shape("shape", shape)
    ys, xs = np.mgrid[0:h, 0:w]
    return np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)


def apply_transform(transform, xy) -> np.ndarray:
    """Map pixels by a 3 x 3 homography: ``(N, 2) -> (N, 2)``."""
    t = as_matrix("transform", transform, (3, 3))
    pts = as_points("xy", xy)
    h = pts @ t[:, :2].T + t[:, 2]
    return h[:, :2] / h[:, 2:3]


def similarity_transform(center, angle_deg: float, scale: float, shift=(0.0, 0.0)) -> np.ndarray:
    """``T(x) = scale R(angle) (x - center) + center + shift`` as a 3 x 3 matrix.

    Parameters
    ----------
    center : (2,) fixed point of the rotation and scaling, pixels
    angle_deg : rotation, degrees, from the x axis towards the y axis (clockwise on screen)
    scale : > 0
    shift : (2,) translation added after, pixels
    """
    c = as_matrix("center", center, (2,))
    s = as_matrix("shift", shift, (2,))
    scale = positive("scale", scale)
    a = math.radians(float(angle_deg))
    lin = scale * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    t = np.eye(3)
    t[:2, :2] = lin
    t[:2, 2] = c + s - lin @ c
    return t


def _bspline_weights(t: np.ndarray) -> np.ndarray:
    """(N, 4) uniform cubic B-spline weights of the knots ``floor(u) - 1 .. floor(u) + 2``, ``t = u - floor(u)``."""
    t2, t3 = t * t, t * t * t
    return np.stack([(1.0 - t) ** 3, 3.0 * t3 - 6.0 * t2 + 4.0, -3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0, t3], -1) / 6.0


@dataclass(frozen=True, eq=False)
class _Field:
    """A cubic B-spline field ``sum_k c_k B3(x / scale - k)``; knots outside ``coefficients`` are 0."""

    scale: float
    origin: tuple[int, int]  # knot index (kx, ky) of coefficients[0, 0]
    coefficients: np.ndarray  # (Ky, Kx)

    def sample(self, xy: np.ndarray) -> np.ndarray:
        u = xy / self.scale
        base = np.floor(u).astype(np.int64)
        wx = _bspline_weights(u[:, 0] - base[:, 0])
        wy = _bspline_weights(u[:, 1] - base[:, 1])
        # zero knots around the coefficients; far points read a window of zeros
        pad = 4
        padded = np.pad(self.coefficients, pad)
        first_x = np.clip(base[:, 0] - 1 - self.origin[0] + pad, 0, padded.shape[1] - 4)
        first_y = np.clip(base[:, 1] - 1 - self.origin[1] + pad, 0, padded.shape[0] - 4)
        flat = padded.ravel()
        value = np.zeros(len(xy))
        for a in range(4):
            start = (first_y + a) * padded.shape[1] + first_x
            row = wx[:, 0] * flat[start] + wx[:, 1] * flat[start + 1] + wx[:, 2] * flat[start + 2] + wx[:, 3] * flat[start + 3]
            value += wy[:, a] * row
        return value


@dataclass(frozen=True, eq=False)
class _Polygon:
    """A convex polygon with blurred edges: inward unit normals, offsets and a grey value."""

    normals: np.ndarray  # (E, 2) inward unit normals
    offsets: np.ndarray  # (E,) d_i(x) = normals_i . x - offsets_i, positive inside
    lo: np.ndarray  # (2,) bounding box, pixels
    hi: np.ndarray
    value: float

    def coverage(self, xy: np.ndarray, edge_sigma: float) -> np.ndarray:
        d = xy @ self.normals.T - self.offsets
        return np.prod(ndtr(d / edge_sigma), axis=1)


def _polygon(vertices: np.ndarray, value: float, margin: float) -> _Polygon:
    """A :class:`_Polygon` from convex vertices ``(E, 2)`` in order (either direction)."""
    centroid = vertices.mean(axis=0)
    edges = np.roll(vertices, -1, axis=0) - vertices
    normals = np.stack([-edges[:, 1], edges[:, 0]], -1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = np.einsum("ij,ij->i", normals, vertices)
    inward = normals @ centroid - offsets > 0.0
    normals = np.where(inward[:, None], normals, -normals)
    offsets = np.where(inward, offsets, -offsets)
    return _Polygon(normals, offsets, vertices.min(axis=0) - margin, vertices.max(axis=0) + margin, float(value))


@dataclass(frozen=True, eq=False)
class ProceduralTexture:
    """A random continuous texture (see the module docstring); build it with :func:`make_texture`.

    Attributes
    ----------
    fields : the smooth random fields
    polygons : the polygons, painted in order
    amplitude : standard deviation of each field, grey values
    edge_sigma : blur of the polygon edges, pixels
    """

    fields: tuple[_Field, ...]
    polygons: tuple[_Polygon, ...]
    amplitude: float
    edge_sigma: float

    def sample(self, xy) -> np.ndarray:
        """The texture at points ``xy : (N, 2)`` pixels: ``(N,)`` grey values in [0, 1]."""
        pts = as_points("xy", xy)
        norm = self.amplitude / _BSPLINE_SQUARE_INTEGRAL
        value = np.full(len(pts), _BASE)
        for f in self.fields:
            value += norm * f.sample(pts)
        by_x = np.argsort(pts[:, 0], kind="stable")
        sorted_x = pts[by_x, 0]
        for p in self.polygons:
            strip = by_x[np.searchsorted(sorted_x, p.lo[0], "left") : np.searchsorted(sorted_x, p.hi[0], "right")]
            strip_y = pts[strip, 1]
            inside = strip[(strip_y >= p.lo[1]) & (strip_y <= p.hi[1])]
            cover = p.coverage(pts[inside], self.edge_sigma)
            value[inside] += cover * (p.value - value[inside])
        return np.clip(value, 0.0, 1.0)


def make_texture(
    extent: tuple[float, float, float, float],
    rng: np.random.Generator | int | None = None,
    *,
    scales: tuple[float, ...] = DEFAULT_SCALES,
    amplitude: float = DEFAULT_AMPLITUDE,
    polygon_density: float = 1.0 / 1600.0,
    polygon_radius: tuple[float, float] = (6.0, 30.0),
    edge_sigma: float = DEFAULT_EDGE_SIGMA,
) -> ProceduralTexture:
    """A seeded :class:`ProceduralTexture` covering ``extent``.

    Parameters
    ----------
    extent : (x_min, y_min, x_max, y_max) region where the fields are random and polygons are
        placed, pixels; outside it the texture fades to the mean grey 0.5 within two knots
    rng : seed or generator
    scales : knot spacings of the smooth fields, pixels (each > 0)
    amplitude : standard deviation of each field, grey values, >= 0
    polygon_density : polygons per square pixel of the extent, >= 0
    polygon_radius : (min, max) circumradius of the polygons, pixels
    edge_sigma : blur of the polygon edges, pixels, > 0

    Returns
    -------
    ProceduralTexture; polygons are affine images of regular-ish inscribed polygons with 3 to 6
    vertices (so convex), grey values uniform in [0.1, 0.9].
    """
    rng = make_rng(rng)
    x0, y0, x1, y1 = (float(v) for v in extent)
    if not (all(map(math.isfinite, (x0, y0, x1, y1))) and x1 > x0 and y1 > y0):
        raise ValueError(f"extent: expected finite (x_min, y_min, x_max, y_max) with max > min, got {extent!r}")
    scales = tuple(positive("scales", s) for s in scales)
    amplitude = float(amplitude)
    if not (math.isfinite(amplitude) and amplitude >= 0.0):
        raise ValueError(f"amplitude: must be a finite number >= 0, got {amplitude!r}")
    density = float(polygon_density)
    if not (math.isfinite(density) and density >= 0.0):
        raise ValueError(f"polygon_density: must be a finite number >= 0, got {polygon_density!r}")
    r_lo, r_hi = (positive("polygon_radius", r) for r in polygon_radius)
    if r_hi < r_lo:
        raise ValueError(f"polygon_radius: expected (min, max) with min <= max, got {polygon_radius!r}")
    edge_sigma = positive("edge_sigma", edge_sigma)

    fields = []
    for s in scales:
        kx0, ky0 = math.floor(x0 / s), math.floor(y0 / s)
        kx1, ky1 = math.ceil(x1 / s), math.ceil(y1 / s)
        coefficients = rng.standard_normal((ky1 - ky0 + 1, kx1 - kx0 + 1))
        fields.append(_Field(s, (kx0, ky0), coefficients))

    n_polygons = int(rng.poisson(density * (x1 - x0) * (y1 - y0)))
    polygons = []
    for _ in range(n_polygons):
        n_vertices = int(rng.integers(3, 7))
        base = np.sort(rng.uniform(0.0, 2.0 * np.pi, n_vertices))
        # spread the angles so that no two vertices crowd together
        angles = 0.5 * base + 0.5 * (base[0] + 2.0 * np.pi * np.arange(n_vertices) / n_vertices)
        circle = np.stack([np.cos(angles), np.sin(angles)], -1)
        radius = rng.uniform(r_lo, r_hi)
        stretch = np.diag([1.0, rng.uniform(0.5, 1.0)])
        turn = rng.uniform(0.0, 2.0 * np.pi)
        rot = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
        center = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        vertices = center + radius * circle @ (rot @ stretch).T
        polygons.append(_polygon(vertices, rng.uniform(0.1, 0.9), 6.0 * edge_sigma))
    return ProceduralTexture(tuple(fields), tuple(polygons), amplitude, edge_sigma)


@dataclass(frozen=True, eq=False)
class RasterTexture:
    """A raster image as a texture (see the module docstring).

    Attributes
    ----------
    raster : (Hr, Wr) float32 blurred raster, grey values
    factor : raster pixels per texture pixel (> 0)
    """

    raster: np.ndarray
    factor: float

    @classmethod
    def from_image(cls, gray, factor: float) -> "RasterTexture":
        """From a grey image ``(Hr, Wr)``, ``factor`` of its pixels per texture pixel.

        The raster is blurred by a Gaussian of ``0.5 factor`` raster pixels (when that is at
        least 0.5) before it is sampled.
        """
        arr = np.asarray(gray, dtype=np.float64)
        if arr.ndim != 2 or not np.isfinite(arr).all():
            raise ValueError(f"gray: expected a finite 2-D array, got shape {arr.shape}")
        factor = positive("factor", factor)
        sigma = 0.5 * factor
        raster = arr.astype(np.float32)
        if sigma >= 0.5:
            size = 2 * int(math.ceil(3.0 * sigma)) + 1
            raster = cv2.GaussianBlur(raster, (size, size), sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT_101)
        return cls(raster, factor)

    def sample(self, xy) -> np.ndarray:
        """The texture at points ``xy : (N, 2)`` pixels (reflected beyond the raster): ``(N,)`` values."""
        pts = as_points("xy", xy)
        raster_xy = (pts + 0.5) * self.factor - 0.5
        # cv2.remap wants maps of fewer than 32767 rows and columns: lay the points out in rows
        n = len(pts)
        rows = max(1, -(-n // _REMAP_ROW))
        maps = np.zeros((rows * _REMAP_ROW, 2), dtype=np.float32)
        maps[:n] = raster_xy
        out = cv2.remap(self.raster, maps.reshape(rows, _REMAP_ROW, 2), None, cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REFLECT_101)
        return out.reshape(-1)[:n].astype(np.float64)


def render(texture: ProceduralTexture | RasterTexture, shape: tuple[int, int], transform=None) -> np.ndarray:
    """The image ``(H, W)`` seeing ``texture`` through ``transform``: ``image(y) = f(T^-1(y))``.

    Parameters
    ----------
    texture : a texture with ``sample(xy)``
    shape : (H, W) of the image
    transform : (3, 3) homography from texture (image-1) pixels to this image's pixels; ``None`` = identity
    """
    h, w = _check_shape("shape", shape)
    grid = pixel_grid((h, w))
    if transform is not None:
        grid = apply_transform(np.linalg.inv(as_matrix("transform", transform, (3, 3))), grid)
    return texture.sample(grid).reshape(h, w)


class ImagePair(NamedTuple):
    """Two views of one texture: ``image2(T(x)) = image1(x)`` up to the noise.

    Attributes
    ----------
    image1 : (H1, W1) grey values
    image2 : (H2, W2) grey values
    transform : (3, 3) homography ``T`` from image-1 pixels to image-2 pixels
    """

    image1: np.ndarray
    image2: np.ndarray
    transform: np.ndarray


def make_pair(
    texture: ProceduralTexture | RasterTexture,
    shape: tuple[int, int],
    transform,
    rng: np.random.Generator | int | None = None,
    *,
    shape2: tuple[int, int] | None = None,
    noise_sigma: float = 0.0,
) -> ImagePair:
    """Render image 1 and its view through ``transform``, each with independent Gaussian noise.

    Parameters
    ----------
    texture : the scene
    shape : (H, W) of image 1
    transform : (3, 3) homography from image-1 to image-2 pixels
    rng : seed or generator for the noise
    shape2 : (H, W) of image 2 (default ``shape``)
    noise_sigma : standard deviation of the noise, grey levels of 255 (images are in [0, 1])
    """
    t = as_matrix("transform", transform, (3, 3))
    if abs(np.linalg.det(t)) < 1e-12:
        raise ValueError("transform: is singular")
    rng = make_rng(rng)
    sigma = _check_noise(noise_sigma) / 255.0
    shape2 = shape if shape2 is None else shape2
    image1 = render(texture, shape)
    image2 = render(texture, shape2, t)
    if sigma > 0.0:
        image1 = image1 + rng.normal(0.0, sigma, image1.shape)
        image2 = image2 + rng.normal(0.0, sigma, image2.shape)
    return ImagePair(image1, image2, t)


class CornerImage(NamedTuple):
    """Ideal corners at known positions.

    Attributes
    ----------
    image : (H, W) grey values
    xy : (N, 2) true corner positions, pixels, cell by cell in row-major order; for ``"l"`` rows
        ``4k .. 4k + 3`` are the vertices of the parallelogram of cell ``k``, in order around it
    kind : ``"x"`` or ``"l"``
    """

    image: np.ndarray
    xy: np.ndarray
    kind: str


def corner_image(
    shape: tuple[int, int],
    rng: np.random.Generator | int | None = None,
    *,
    kind: str = "x",
    spacing: int = 24,
    edge_sigma: float = DEFAULT_EDGE_SIGMA,
    contrast: float = 0.5,
    opening_deg: tuple[float, float] = (60.0, 120.0),
    noise_sigma: float = 0.0,
) -> CornerImage:
    """Blurred corners on a jittered grid, one pattern per ``spacing x spacing`` cell.

    ``kind="x"``: an X-junction (two crossing straight edges, alternating quadrants; the
    pattern is point-symmetric about the junction) at a uniform random sub-pixel offset of
    up to ``spacing / 8`` from the cell centre, grey ``0.5 +- contrast / 2 * s1 * s2`` with
    ``s_i = 2 Phi(d_i / edge_sigma) - 1``, faded to 0.5 outside a disk of radius
    ``0.4 spacing - 1.5``. ``kind="l"``: a parallelogram (sides ``0.3..0.4 spacing``, angles in
    ``opening_deg``) of grey ``0.25 + contrast`` on 0.25 with blurred edges (product of
    ``Phi(d_i / edge_sigma)``); its four vertices are the corners (L-corners of the openings).
    Directions are uniform random.

    Parameters
    ----------
    shape : (H, W), pixels
    rng : seed or generator
    kind : ``"x"`` or ``"l"``
    spacing : cell size, pixels, >= 16
    edge_sigma : edge blur, pixels, > 0
    contrast : grey-value step across an edge, in (0, 0.75]
    opening_deg : (min, max) angle between the two edges of a corner, degrees in (0, 180)
    noise_sigma : Gaussian noise, grey levels of 255

    Returns
    -------
    CornerImage with the corners of all cells that fit in the image.
    """
    h, w = _check_shape("shape", shape)
    if kind not in ("x", "l"):
        raise ValueError(f"kind: must be 'x' or 'l', got {kind!r}")
    spacing = _check_int("spacing", spacing, 16)
    edge_sigma = positive("edge_sigma", edge_sigma)
    contrast = float(contrast)
    if not (0.0 < contrast <= 0.75):
        raise ValueError(f"contrast: must be in (0, 0.75], got {contrast!r}")
    a_lo, a_hi = (float(a) for a in opening_deg)
    if not (0.0 < a_lo <= a_hi < 180.0):
        raise ValueError(f"opening_deg: expected (min, max) with 0 < min <= max < 180, got {opening_deg!r}")
    sigma = _check_noise(noise_sigma) / 255.0
    rng = make_rng(rng)
    ny, nx = h // spacing, w // spacing
    if nx * ny == 0:
        raise ValueError(f"shape: {w} x {h} px holds no {spacing} x {spacing} cell")
    n = nx * ny
    cell_x, cell_y = np.meshgrid(np.arange(nx), np.arange(ny))
    centers = (np.stack([cell_x.ravel(), cell_y.ravel()], -1) + 0.5) * spacing - 0.5
    ys, xs = np.mgrid[0 : ny * spacing, 0 : nx * spacing]
    cell = (ys // spacing) * nx + xs // spacing
    pix = np.stack([xs, ys], -1).astype(np.float64)
    direction = rng.uniform(0.0, 2.0 * np.pi, n)
    opening = np.radians(rng.uniform(a_lo, a_hi, n))

    if kind == "x":
        xy = centers + rng.uniform(-spacing / 8.0, spacing / 8.0, (n, 2))
        n1 = np.stack([np.cos(direction), np.sin(direction)], -1)
        n2 = np.stack([np.cos(direction + opening), np.sin(direction + opening)], -1)
        rel = pix - xy[cell]
        s1 = 2.0 * ndtr(np.einsum("...i,...i", rel, n1[cell]) / edge_sigma) - 1.0
        s2 = 2.0 * ndtr(np.einsum("...i,...i", rel, n2[cell]) / edge_sigma) - 1.0
        fade = ndtr((0.4 * spacing - 1.5 - np.linalg.norm(rel, axis=-1)) / 0.5)
        patch = 0.5 + 0.5 * contrast * s1 * s2 * fade
    else:
        side = rng.uniform(0.3 * spacing, 0.4 * spacing, (n, 2))
        e1 = np.stack([np.cos(direction), np.sin(direction)], -1) * side[:, :1]
        e2 = np.stack([np.cos(direction + opening), np.sin(direction + opening)], -1) * side[:, 1:]
        middle = centers + rng.uniform(-spacing / 16.0, spacing / 16.0, (n, 2))
        vertices = middle[:, None] + np.stack([-e1 - e2, e1 - e2, e1 + e2, -e1 + e2], 1) / 2.0  # (n, 4, 2)
        polys = [_polygon(v, 1.0, 0.0) for v in vertices]
        normals = np.stack([p.normals for p in polys])  # (n, 4, 2)
        offsets = np.stack([p.offsets for p in polys])  # (n, 4)
        d = np.einsum("...i,...ki->...k", pix, normals[cell]) - offsets[cell]
        patch = 0.25 + contrast * np.prod(ndtr(d / edge_sigma), axis=-1)
        xy = vertices.reshape(-1, 2)

    image = np.full((h, w), 0.5 if kind == "x" else 0.25)
    image[: ny * spacing, : nx * spacing] = patch
    if sigma > 0.0:
        image = image + rng.normal(0.0, sigma, image.shape)
    return CornerImage(image, xy, kind)
