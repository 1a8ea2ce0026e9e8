"""Camera models with COLMAP's names and parameter order.

Pixel coordinates follow :mod:`sfm.conventions` (top-left pixel centre at (0, 0));
the principal point stored in :attr:`Camera.params` is in *our* convention, and is
shifted by :data:`~sfm.conventions.COLMAP_PIXEL_OFFSET` only when reading or writing
COLMAP data (``cameras.txt``, pycolmap objects).

Projection of a point ``(X, Y, Z)`` of the camera frame (as COLMAP's ``CamToImg``)::

    u, v = X / Z, Y / Z                          # normalized image coordinates
    r2 = u*u + v*v
    radial = k1*r2 + k2*r2*r2                    # SIMPLE_RADIAL: k*r2
    du = u*radial + 2*p1*u*v + p2*(r2 + 2*u*u)   # p1 = p2 = 0 except OPENCV
    dv = v*radial + 2*p2*u*v + p1*(r2 + 2*v*v)
    x, y = fx*(u + du) + cx, fy*(v + dv) + cy    # fx = fy = f for the SIMPLE_/RADIAL models

Every model is one case of this formula: its distortion parameters are the OPENCV
coefficients ``(k1, k2, p1, p2)`` it has, the others are zero.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from numbers import Integral
from pathlib import Path

import numpy as np

from sfm.conventions import COLMAP_PIXEL_OFFSET
from sfm.io_utils import write_text_atomic
from sfm.validation import as_matrix, as_points, positive

#: model name -> parameter names, in COLMAP's order.
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}

#: distortion parameter name -> index in the OPENCV coefficients (k1, k2, p1, p2).
_COEFF_INDEX: dict[str, int] = {"k": 0, "k1": 0, "k2": 1, "p1": 2, "p2": 3}
_FOCAL_NAMES = ("f", "fx", "fy")

#: Newton iterations of :meth:`Camera.cam_from_img` and their relative step tolerance.
_UNDISTORT_MAX_ITER = 100
_UNDISTORT_RTOL = 1e-12
#: rows of the undistorted image processed at once by :meth:`Camera.undistortion_maps`.
_MAP_BLOCK_ROWS = 256


def _indices(model: str, names: tuple[str, ...]) -> tuple[int, ...]:
    return tuple(i for i, n in enumerate(CAMERA_MODELS[model]) if n in names)


def _as_int(name: str, value, minimum: int) -> int:
    """``value`` as a Python int ``>= minimum`` (bools and non-integral numbers are refused)."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ValueError(f"camera: {name} must be an integer, got {value!r}")
    if int(value) < minimum:
        raise ValueError(f"camera: {name} must be >= {minimum}, got {value!r}")
    return int(value)


def _distort(xn: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Apply the distortion to normalized points.

    Parameters
    ----------
    xn : (N, 2) undistorted normalized image coordinates
    c : (4,) OPENCV coefficients k1, k2, p1, p2

    Returns
    -------
    (N, 2) distorted normalized coordinates ``xn + (du, dv)``.
    """
    k1, k2, p1, p2 = c
    u, v = xn[:, 0], xn[:, 1]
    u2, v2, uv = u * u, v * v, u * v
    r2 = u2 + v2
    radial = k1 * r2 + k2 * r2 * r2
    du = u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2)
    dv = v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2)
    return np.stack([u + du, v + dv], -1)


def _distort_point_jacobian(xn: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(N, 2, 2) derivative of :func:`_distort` with respect to ``xn : (N, 2)``."""
    k1, k2, p1, p2 = c
    u, v = xn[:, 0], xn[:, 1]
    r2 = u * u + v * v
    radial = k1 * r2 + k2 * r2 * r2
    dradial = k1 + 2.0 * k2 * r2  # d radial / d r2
    off = 2.0 * u * v * dradial + 2.0 * p1 * u + 2.0 * p2 * v
    j_uu = 1.0 + radial + 2.0 * u * u * dradial + 2.0 * p1 * v + 6.0 * p2 * u
    j_vv = 1.0 + radial + 2.0 * v * v * dradial + 2.0 * p2 * u + 6.0 * p1 * v
    return np.stack([np.stack([j_uu, off], -1), np.stack([off, j_vv], -1)], -2)


def _distort_coeff_jacobian(xn: np.ndarray) -> np.ndarray:
    """(N, 2, 4) derivative of :func:`_distort` with respect to (k1, k2, p1, p2) (it is linear in them)."""
    u, v = xn[:, 0], xn[:, 1]
    u2, v2, uv = u * u, v * v, u * v
    r2 = u2 + v2
    r4 = r2 * r2
    row_u = np.stack([u * r2, u * r4, 2.0 * uv, r2 + 2.0 * u2], -1)
    row_v = np.stack([v * r2, v * r4, r2 + 2.0 * v2, 2.0 * uv], -1)
    return np.stack([row_u, row_v], -2)


def _undistort(xd: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Invert :func:`_distort` by batched Newton iterations with the analytic Jacobian.

    Parameters
    ----------
    xd : (N, 2) distorted normalized coordinates
    c : (4,) OPENCV coefficients k1, k2, p1, p2

    Returns
    -------
    (N, 2) undistorted normalized coordinates; NaN rows where Newton did not converge
    to a relative step of ``_UNDISTORT_RTOL`` within ``_UNDISTORT_MAX_ITER`` iterations
    (distortion too strong to be inverted there).
    """
    u = xd.copy()
    converged = np.zeros(len(xd), dtype=bool)
    active = np.arange(len(xd))
    with np.errstate(all="ignore"):
        for _ in range(_UNDISTORT_MAX_ITER):
            if active.size == 0:
                break
            ua = u[active]
            r = _distort(ua, c) - xd[active]
            J = _distort_point_jacobian(ua, c)
            det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
            step = np.stack(
                [J[:, 1, 1] * r[:, 0] - J[:, 0, 1] * r[:, 1], J[:, 0, 0] * r[:, 1] - J[:, 1, 0] * r[:, 0]], -1
            ) / det[:, None]
            ua = ua - step
            u[active] = ua
            done = np.hypot(step[:, 0], step[:, 1]) <= _UNDISTORT_RTOL * np.hypot(ua[:, 0], ua[:, 1])
            alive = np.isfinite(ua).all(axis=1)
            converged[active[done & alive]] = True
            active = active[~done & alive]
    u[~converged] = np.nan
    return u


@dataclass(frozen=True, eq=False)
class Camera:
    """An intrinsic camera model.

    Attributes
    ----------
    model : one of :data:`CAMERA_MODELS`
    width, height : image size in pixels
    params : (P,) parameters in COLMAP's order; principal point in our pixel convention
        (read-only array)
    camera_id : identifier as in ``cameras.txt`` (>= 0)
    """

    model: str
    width: int
    height: int
    params: np.ndarray = field(repr=True)
    camera_id: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.model, str) or self.model not in CAMERA_MODELS:
            raise ValueError(f"camera: unknown model {self.model!r}; known models: {', '.join(CAMERA_MODELS)}")
        object.__setattr__(self, "width", _as_int("width", self.width, 1))
        object.__setattr__(self, "height", _as_int("height", self.height, 1))
        object.__setattr__(self, "camera_id", _as_int("camera_id", self.camera_id, 0))
        try:
            params = np.array(self.params, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"camera: params must be numbers, got {self.params!r}") from exc
        names = CAMERA_MODELS[self.model]
        if params.size != len(names):
            raise ValueError(
                f"camera: model {self.model} has {len(names)} params ({', '.join(names)}), got {params.size}"
            )
        focal = params[list(_indices(self.model, _FOCAL_NAMES))]
        if not (np.isfinite(focal).all() and (focal > 0).all()):
            raise ValueError(f"camera: focal length must be > 0, got {focal.tolist()}")
        if not np.isfinite(params).all():
            bad = [n for n, p in zip(names, params) if not np.isfinite(p)]
            raise ValueError(f"camera: params must be finite, got {params.tolist()} (bad: {', '.join(bad)})")
        params.flags.writeable = False
        object.__setattr__(self, "params", params)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            (self.model, self.width, self.height, self.camera_id)
            == (other.model, other.width, other.height, other.camera_id)
            and np.array_equal(self.params, other.params)
        )

    def __hash__(self) -> int:
        return hash((self.model, self.width, self.height, self.camera_id, self.params.tobytes()))

    # ------------------------------------------------------------------ constructors

    @staticmethod
    def pinhole(fx: float, fy: float, cx: float, cy: float, width: int, height: int, camera_id: int = 1) -> "Camera":
        """A PINHOLE camera; ``cx, cy`` in our pixel convention."""
        return Camera("PINHOLE", width, height, np.array([fx, fy, cx, cy], dtype=np.float64), camera_id)

    @staticmethod
    def from_K(K: np.ndarray, width: int, height: int, camera_id: int = 1) -> "Camera":
        """The PINHOLE camera of a calibration matrix.

        Parameters
        ----------
        K : (3, 3) upper-triangular calibration matrix in our pixel convention, without
            skew; it is divided by ``K[2, 2]`` first.
        width, height : image size in pixels
        camera_id : identifier
        """
        K = as_matrix("K", K, (3, 3))
        if K[2, 2] == 0:
            raise ValueError("K: K[2, 2] must be non-zero")
        K = K / K[2, 2]
        scale = max(abs(K[0, 0]), abs(K[1, 1]), 1.0)
        if np.abs(K[[1, 2, 2], [0, 0, 1]]).max() > 1e-12 * scale:
            raise ValueError(f"K: must be upper triangular with last row (0, 0, 1), got {K.tolist()}")
        if abs(K[0, 1]) > 1e-12 * scale:
            raise ValueError(f"K: skew K[0, 1] must be 0, got {K[0, 1]!r}")
        return Camera.pinhole(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height, camera_id)

    @staticmethod
    def from_pycolmap(cam) -> "Camera":
        """A camera from a ``pycolmap.Camera`` (principal point shifted to our convention).

        An invalid pycolmap camera id (unset) becomes 1.
        """
        import pycolmap

        model = cam.model.name
        if model not in CAMERA_MODELS:
            raise ValueError(f"cam: unsupported model {model!r}; known models: {', '.join(CAMERA_MODELS)}")
        params = np.array(cam.params, dtype=np.float64)
        params[list(_indices(model, ("cx", "cy")))] -= COLMAP_PIXEL_OFFSET
        camera_id = 1 if cam.camera_id == pycolmap.INVALID_CAMERA_ID else int(cam.camera_id)
        return Camera(model, int(cam.width), int(cam.height), params, camera_id)

    def to_pycolmap(self):
        """This camera as a ``pycolmap.Camera`` (principal point shifted to COLMAP's convention)."""
        import pycolmap

        return pycolmap.Camera(
            model=self.model,
            width=self.width,
            height=self.height,
            params=self._colmap_params(),
            camera_id=self.camera_id,
        )

    # ------------------------------------------------------------------ properties

    @property
    def param_names(self) -> tuple[str, ...]:
        """Names of :attr:`params`, in COLMAP's order."""
        return CAMERA_MODELS[self.model]

    @property
    def focal(self) -> np.ndarray:
        """(2,) focal lengths ``fx, fy`` in pixels (equal for one-focal models)."""
        f = self.params[list(_indices(self.model, _FOCAL_NAMES))]
        return np.resize(f, 2)

    @property
    def principal_point(self) -> np.ndarray:
        """(2,) principal point ``cx, cy`` in our pixel convention."""
        return self.params[list(_indices(self.model, ("cx", "cy")))]

    @property
    def K(self) -> np.ndarray:
        """(3, 3) calibration matrix (no distortion), in our pixel convention."""
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        """Whether the model has distortion parameters and at least one is non-zero."""
        return bool(np.any(self._coeffs() != 0))

    # ------------------------------------------------------------------ projection

    def img_from_normalized(self, xn: np.ndarray) -> np.ndarray:
        """Project normalized points to pixels, applying the distortion.

        Parameters
        ----------
        xn : (N, 2) undistorted normalized image coordinates

        Returns
        -------
        (N, 2) pixels
        """
        return self._img_from_normalized(as_points("xn", xn))

    def img_from_cam(self, x_cam: np.ndarray) -> np.ndarray:
        """Project points of the camera frame to pixels.

        Parameters
        ----------
        x_cam : (N, 3) points in the camera frame

        Returns
        -------
        (N, 2) pixels; NaN rows for points with ``z <= 0`` (behind the camera), as
        pycolmap's ``img_from_cam`` with its cheirality check.
        """
        x_cam = as_points("x_cam", x_cam, dim=3)
        front = x_cam[:, 2] > 0
        out = np.full((len(x_cam), 2), np.nan)
        with np.errstate(over="ignore"):
            out[front] = self._img_from_normalized(x_cam[front, :2] / x_cam[front, 2:3])
        return out

    def img_from_normalized_jacobian(self, xn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Projection of normalized points and its analytic derivatives.

        Parameters
        ----------
        xn : (N, 2) undistorted normalized image coordinates

        Returns
        -------
        pixels : (N, 2) as :meth:`img_from_normalized`
        d_xn : (N, 2, 2) ``d pixel_i / d xn_j``
        d_params : (N, 2, P) ``d pixel_i / d params_k`` (P = ``len(params)``, COLMAP's order)
        """
        xn = as_points("xn", xn)
        c = self._coeffs()
        xd = _distort(xn, c)
        focal = self.focal
        pixels = xd * focal + self.principal_point
        d_xn = focal[None, :, None] * _distort_point_jacobian(xn, c)
        d_params = np.zeros((len(xn), 2, len(self.params)))
        names = self.param_names
        for k, name in enumerate(names):
            if name == "f":
                d_params[:, :, k] = xd
            elif name == "fx":
                d_params[:, 0, k] = xd[:, 0]
            elif name == "fy":
                d_params[:, 1, k] = xd[:, 1]
            elif name == "cx":
                d_params[:, 0, k] = 1.0
            elif name == "cy":
                d_params[:, 1, k] = 1.0
        extra = [k for k, n in enumerate(names) if n in _COEFF_INDEX]
        if extra:
            coeff = [_COEFF_INDEX[names[k]] for k in extra]
            d_params[:, :, extra] = focal[None, :, None] * _distort_coeff_jacobian(xn)[:, :, coeff]
        return pixels, d_xn, d_params

    # ------------------------------------------------------------------ back-projection

    def cam_from_img(self, xy: np.ndarray) -> np.ndarray:
        """Back-project pixels to undistorted normalized image coordinates.

        The distortion is inverted by batched Newton iterations with the analytic 2x2
        Jacobian, to a relative step of 1e-12.

        Parameters
        ----------
        xy : (N, 2) pixels

        Returns
        -------
        (N, 2) normalized image coordinates; NaN rows where the distortion could not be
        inverted (far outside the region where it is one-to-one).
        """
        xy = as_points("xy", xy)
        xd = (xy - self.principal_point) / self.focal
        return _undistort(xd, self._coeffs()) if self.has_distortion else xd

    def rays(self, xy: np.ndarray) -> np.ndarray:
        """Unit bearing vectors of pixels.

        Parameters
        ----------
        xy : (N, 2) pixels

        Returns
        -------
        (N, 3) unit vectors in the camera frame (``z > 0``); NaN rows as :meth:`cam_from_img`.
        """
        xn = self.cam_from_img(xy)
        r = np.concatenate([xn, np.ones((len(xn), 1))], axis=1)
        return r / np.linalg.norm(r, axis=1, keepdims=True)

    # ------------------------------------------------------------------ undistortion

    def undistorted(self) -> "Camera":
        """The PINHOLE camera with the same ``fx, fy, cx, cy``, size and id, without distortion."""
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        return Camera.pinhole(fx, fy, cx, cy, self.width, self.height, self.camera_id)

    def undistort_points(self, xy: np.ndarray) -> np.ndarray:
        """Pixels of this camera -> pixels of :meth:`undistorted`.

        Parameters
        ----------
        xy : (N, 2) pixels in the (distorted) image

        Returns
        -------
        (N, 2) pixels in the undistorted image; NaN rows as :meth:`cam_from_img`.
        """
        xn = self.cam_from_img(xy)
        return xn * self.focal + self.principal_point

    def undistortion_maps(self, target: "Camera | None" = None) -> tuple[np.ndarray, np.ndarray]:
        """Maps for ``cv2.remap(image, map_x, map_y, ...)`` giving the undistorted image.

        Pixel ``(x, y)`` of the undistorted image (camera ``target``, a camera without
        distortion, by default :meth:`undistorted`) takes its value at
        ``(map_x[y, x], map_y[y, x])`` of this camera's image. Both use our pixel convention,
        which is also OpenCV's (pixel centres at integers).

        Returns
        -------
        map_x, map_y : (H_target, W_target) float32 source pixel coordinates
        """
        target = self.undistorted() if target is None else target
        if target.has_distortion:
            raise ValueError(f"target: must be a camera without distortion, got {target.model} {target.params}")
        map_x = np.empty((target.height, target.width), dtype=np.float32)
        map_y = np.empty((target.height, target.width), dtype=np.float32)
        focal, pp = target.focal, target.principal_point
        xs = (np.arange(target.width, dtype=np.float64) - pp[0]) / focal[0]
        for row0 in range(0, target.height, _MAP_BLOCK_ROWS):
            rows = np.arange(row0, min(row0 + _MAP_BLOCK_ROWS, target.height), dtype=np.float64)
            ys = (rows - pp[1]) / focal[1]
            xn = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None]), -1).reshape(-1, 2)
            src = self._img_from_normalized(xn).reshape(len(rows), target.width, 2)
            map_x[row0 : row0 + len(rows)] = src[..., 0]
            map_y[row0 : row0 + len(rows)] = src[..., 1]
        return map_x, map_y

    # ------------------------------------------------------------------ resizing

    def scaled(self, factor: float) -> "Camera":
        """The camera of this image resized by ``factor``.

        Focal lengths are multiplied by ``factor`` and the principal point follows the
        pixel convention, ``c' = (c + 0.5) * factor - 0.5``; distortion parameters act on
        normalized coordinates and stay. The image size is rounded,
        ``round(width * factor)`` (at least 1 pixel).
        """
        factor = positive("factor", factor)
        params = np.array(self.params)
        params[list(_indices(self.model, _FOCAL_NAMES))] *= factor
        pp = list(_indices(self.model, ("cx", "cy")))
        params[pp] = (params[pp] + 0.5) * factor - 0.5
        width = max(1, round(self.width * factor))
        height = max(1, round(self.height * factor))
        return Camera(self.model, width, height, params, self.camera_id)

    # ------------------------------------------------------------------ helpers

    def _img_from_normalized(self, xn: np.ndarray) -> np.ndarray:
        """:meth:`img_from_normalized` without argument checks: ``xn : (N, 2)`` -> ``(N, 2)`` pixels."""
        xd = _distort(xn, self._coeffs()) if self.has_distortion else xn
        return xd * self.focal + self.principal_point

    def _coeffs(self) -> np.ndarray:
        """(4,) OPENCV distortion coefficients k1, k2, p1, p2 of this model (zeros where absent)."""
        c = np.zeros(4)
        for name, value in zip(self.param_names, self.params):
            if name in _COEFF_INDEX:
                c[_COEFF_INDEX[name]] = value
        return c

    def _colmap_params(self) -> np.ndarray:
        """(P,) params with the principal point in COLMAP's pixel convention."""
        params = np.array(self.params)
        params[list(_indices(self.model, ("cx", "cy")))] += COLMAP_PIXEL_OFFSET
        return params


# ---------------------------------------------------------------------- cameras.txt

_CAMERAS_HEADER = "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"


#: Largest camera id in ``cameras.txt``: COLMAP's ids are 32-bit, and 2**32 - 1 means "invalid".
CAMERA_ID_MAX = 2**32 - 2
#: Largest image width and height in ``cameras.txt``.
CAMERA_SIZE_MAX = 2**31 - 1
_INT_TEXT = re.compile(r"[+-]?[0-9]+")
_FLOAT_TEXT = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_NONFINITE_TEXT = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_UTF8_BOM = b"\xef\xbb\xbf"


def _shown(text: str) -> str:
    """``repr`` of a field for a message, shortened."""
    return repr(text) if len(text) <= 40 else repr(text[:40]) + "..."


def _parse_int(what: str, text: str, lo: int, hi: int) -> int:
    if not _INT_TEXT.fullmatch(text):
        raise ValueError(f"{what} is not an integer: {_shown(text)}")
    value = int(text) if len(text) <= 30 else None
    if value is None or not lo <= value <= hi:
        raise ValueError(f"{what} {text if len(text) <= 30 else _shown(text)} is out of range ({lo} to {hi})")
    return value


def _parse_float(name: str, text: str) -> float:
    if _NONFINITE_TEXT.fullmatch(text):
        raise ValueError(f"params must be finite: {name} is {_shown(text)}")
    if not _FLOAT_TEXT.fullmatch(text):
        raise ValueError(f"param {name} is not a number: {_shown(text)}")
    value = float(text)
    if not np.isfinite(value):
        raise ValueError(f"params must be finite: {name} is {_shown(text)}, beyond the float64 range")
    return value


def _parse_camera_line(line: str) -> Camera:
    """One data line ``ID MODEL W H params...`` of ``cameras.txt`` (COLMAP pixels) -> Camera.

    Integers are ASCII digits with an optional sign; parameters ASCII decimal numbers (``500``,
    ``-0.5``, ``2.7e3``), finite; ids from 0 to :data:`CAMERA_ID_MAX`, sizes from 1 to
    :data:`CAMERA_SIZE_MAX`; anything else raises ``ValueError`` saying which field is wrong.
    """
    tokens = line.split()
    if len(tokens) < 4:
        raise ValueError(f"expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {len(tokens)} field(s)")
    id_text, model, w_text, h_text, *param_texts = tokens
    if model not in CAMERA_MODELS:
        raise ValueError(f"unknown model {_shown(model)}; known models: {', '.join(CAMERA_MODELS)}")
    names = CAMERA_MODELS[model]
    if len(param_texts) != len(names):
        raise ValueError(f"model {model} needs {len(names)} params ({', '.join(names)}), got {len(param_texts)}")
    camera_id = _parse_int("CAMERA_ID", id_text, 0, CAMERA_ID_MAX)
    width = _parse_int("WIDTH", w_text, 1, CAMERA_SIZE_MAX)
    height = _parse_int("HEIGHT", h_text, 1, CAMERA_SIZE_MAX)
    params = np.array([_parse_float(name, text) for name, text in zip(names, param_texts)])
    params[list(_indices(model, ("cx", "cy")))] -= COLMAP_PIXEL_OFFSET
    return Camera(model, width, height, params, camera_id)


def read_cameras_txt(path: str | os.PathLike) -> dict[int, Camera]:
    """Read COLMAP's ``cameras.txt``.

    Parameters
    ----------
    path : UTF-8 text (a byte-order mark at the start is skipped; lines end in LF, CRLF or CR)
        with one camera per line ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``; blank lines and
        lines starting with ``#`` are skipped

    Returns
    -------
    camera_id -> Camera, principal points shifted by -0.5 to our pixel convention.

    Raises
    ------
    OSError
        if the file cannot be read.
    ValueError
        naming the file and line (``path:line: problem``) on bytes that are not UTF-8, an unknown
        model, a wrong number of parameters, a field that is not a number (or not finite, or out
        of range), an invalid camera (focal length not positive) or a repeated id; naming the
        file if there is no camera.
    """
    with open(path, "rb") as fh:
        data = fh.read()
    if data.startswith(_UTF8_BOM):
        data = data[len(_UTF8_BOM) :]
    cameras: dict[int, Camera] = {}
    for lineno, raw in enumerate(data.splitlines(), start=1):
        try:
            line = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ValueError(
                f"{path}:{lineno}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at column {exc.start + 1})"
            ) from None
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        try:
            cam = _parse_camera_line(text)
        except ValueError as exc:
            raise ValueError(f"{path}:{lineno}: {exc}") from None
        if cam.camera_id in cameras:
            raise ValueError(f"{path}:{lineno}: camera id {cam.camera_id} appears twice")
        cameras[cam.camera_id] = cam
    if not cameras:
        raise ValueError(f"{path}: no cameras in the file")
    return cameras


def _format_camera_line(cam: Camera) -> str:
    values = " ".join(repr(float(p)) for p in cam._colmap_params())
    return f"{cam.camera_id} {cam.model} {cam.width} {cam.height} {values}\n"


def write_cameras_txt(path: str | os.PathLike, cameras: dict[int, Camera]) -> None:
    """Write COLMAP's ``cameras.txt`` atomically (temporary file in the same folder, then ``os.replace``).

    Parameters
    ----------
    path : destination file
    cameras : camera_id -> Camera (key equal to ``camera.camera_id``), written sorted by id
        with principal points shifted by +0.5 to COLMAP's convention and full precision.
    """
    if not cameras:
        raise ValueError("cameras: at least one camera is needed")
    for key, cam in cameras.items():
        if not isinstance(cam, Camera):
            raise ValueError(f"cameras: value for key {key!r} is not a Camera, got {type(cam).__name__}")
        if key != cam.camera_id:
            raise ValueError(f"cameras: key {key!r} differs from camera_id {cam.camera_id}")
    text = _CAMERAS_HEADER + f"# Number of cameras: {len(cameras)}\n"
    text += "".join(_format_camera_line(cameras[k]) for k in sorted(cameras))
    write_text_atomic(path, text)
