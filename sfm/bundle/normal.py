"""Linearization and normal equations of the bundle adjustment, reduced to the cameras.

Unknowns and increments
    Pose ``v``: ``(dw, dt)`` with ``R <- exp(dw) R`` (axis-angle, radians, on the manifold)
    and ``t <- t + dt``; point ``p``: ``X <- X + dX``; camera ``k``: its refined intrinsic
    parameters (COLMAP's order), ``params <- params + dparams``. The *camera side* vector
    holds the 6 pose increments of every image followed by the refined intrinsics of every
    camera; fixed pose parameters stay in it and are dropped when solving.

Residuals
    ``r = A (pixel(R X + t) - observed)``, ``A`` the lower-triangular whitening of the
    observation (``A^T A = Sigma^-1``, identity without covariance), scaled by
    ``sqrt(rho'(|r|^2))`` of the robust loss (iteratively reweighted, as Ceres).

Jacobians, analytic and vectorized over observations
    With ``D = d pixel / d x_cam`` (2x3, from the camera model's ``d pixel / d xn`` and the
    perspective division) and ``a = R X``: ``d r / d dw = A (a x D_i)`` row by row,
    ``d r / d dt = A D``, ``d r / d X = A D R``, ``d r / d params`` from
    :meth:`Camera.img_from_normalized_jacobian`.

Schur complement over the points
    With ``U`` (cameras), ``V_p`` (3x3 per point) and ``W`` (camera-point) blocks of
    ``J^T J``, damped on their diagonals by ``lambda * clip(diag, 1e-6, 1e32)`` as Ceres'
    Levenberg-Marquardt does, the camera increments solve
    ``S dc = b`` with ``S = U - sum_p W_p V_p^-1 W_p^T`` and ``b = -g_c + sum_p W_p V_p^-1 g_p``;
    then ``dX_p = -V_p^-1 (g_p + W_p^T dc)``. All ``V_p`` are factored at once in closed form
    (3x3 Cholesky ``V = L L^T`` and ``M = L^-1``, elementwise over the points), ``B = W M^T``,
    and ``sum_p W_p V_p^-1 W_p^T = B B^T`` is accumulated by chunks of points whose cameras
    overlap (points sorted by their first and last image): each chunk scatters its ``B``
    blocks into a small dense matrix whose product with its transpose is one BLAS call
    (the matrices of consecutive chunks are filled by one scatter, a :class:`Batch`).

Memory layout
    Per-observation arrays keep the observation axis last (``r : (2, N)``,
    ``Jc : (2, m, N)``, ``Jp : (2, 3, N)``) and per-point arrays the point axis last
    (``V : (6, P)``): NumPy's elementwise loops then run over long contiguous rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg

from sfm.estimators.losses import evaluate_loss
from sfm.geometry.camera import Camera
from sfm.geometry.rigid import so3_exp

#: Ceres' clamp of the Levenberg-Marquardt diagonal.
MIN_DIAGONAL = 1e-6
MAX_DIAGONAL = 1e32
#: Target number of observations per chunk of the Schur complement.
_CHUNK_OBSERVATIONS = 2048
#: Entries of the dense chunk matrices filled at once (a batch of chunks), 16 MB.
_BATCH_ENTRIES = 1 << 21
#: Depth below which a point counts as behind (or on the principal plane of) its camera.
_MIN_DEPTH = 1e-12
#: Eigenvalue of a residual cofactor matrix below which that direction is not tested (too little redundancy).
_MIN_REDUNDANCY = 0.05


@dataclass
class State:
    """Values of the unknowns.

    Attributes
    ----------
    R : (V, 3, 3) rotations, ``t`` : (V, 3) translations of ``cam_from_world``
    X : (P, 3) points
    cameras : K intrinsic models
    """

    R: np.ndarray
    t: np.ndarray
    X: np.ndarray
    cameras: tuple[Camera, ...]


@dataclass
class Chunk:
    """A group of points of the Schur complement, whose observations are ``[start, stop)`` of ``Layout.chunk_perm``.

    Attributes
    ----------
    rows : (r,) camera-side indices touched by the chunk
    flat : (m, 3, n_obs) positions of the entries of ``B[:, :, start:stop]`` in the buffer of
        its :class:`Batch`, where the chunk's dense (r, 3 * n_points) matrix starts at ``offset``
        (a view of ``Batch.flat``)
    offset : see ``flat``
    n_points : points in the chunk
    points : (n_points,) their indices, in the order of the matrix columns
    """

    start: int
    stop: int
    rows: np.ndarray
    flat: np.ndarray
    offset: int
    n_points: int
    points: np.ndarray

    @property
    def size(self) -> int:
        """Entries of the chunk's dense matrix."""
        return len(self.rows) * 3 * self.n_points


@dataclass
class Batch:
    """Consecutive chunks whose dense matrices are filled by one scatter into one buffer.

    Attributes
    ----------
    start, stop : their observations are ``[start, stop)`` of ``Layout.chunk_perm``
    chunks : their indices in ``Layout.chunks``
    flat : (m * 3 * (stop - start),) positions in the buffer of the entries of ``B[:, :, start:stop]`` (C order)
    size : entries of the buffer (at most about :data:`_BATCH_ENTRIES`, or one chunk)
    """

    start: int
    stop: int
    chunks: range
    flat: np.ndarray
    size: int


@dataclass
class Layout:
    """The fixed structure of a solve; observations sorted by image.

    Attributes
    ----------
    obs_ids : (N,) index of each observation in the problem
    img, pt : (N,) image and point of each observation
    pixels : (2, N) observed pixels
    whiten : (3, N) entries ``(a, b, c)`` of ``A = [[a, 0], [b, c]]``, or None
    image_starts : (V + 1,) the observations of image ``v`` are ``[image_starts[v], image_starts[v + 1])``
    group_obs : per camera, indices of the observations of its images (None: all)
    free_intrinsics : per camera, indices of its refined parameters
    image_cols : per image, camera-side indices of its pose then its camera's refined params
    cam_free : (n_cam,) camera-side parameters that are solved for
    point_mask : (P, 3) 1.0 for the point coordinates solved for, 0.0 for fixed ones
    chunk_perm : (N_free,) observations of the points with a free coordinate, chunk by chunk
    chunks : the chunks of those points
    batches : the chunks in batches, in order
    m : columns of an observation's camera Jacobian (6 + most refined intrinsics of a camera)
    """

    n_images: int
    n_points: int
    obs_ids: np.ndarray
    img: np.ndarray
    pt: np.ndarray
    pixels: np.ndarray
    whiten: np.ndarray | None
    image_starts: np.ndarray
    group_obs: list[np.ndarray | None]
    free_intrinsics: list[np.ndarray]
    image_cols: list[np.ndarray]
    cam_free: np.ndarray
    point_mask: np.ndarray
    chunk_perm: np.ndarray
    chunks: list[Chunk]
    batches: list[Batch]
    m: int

    @property
    def n_cam(self) -> int:
        return len(self.cam_free)

    @property
    def n_unknowns(self) -> int:
        return int(self.cam_free.sum() + self.point_mask.sum())

    def image_slices(self):
        """``(v, slice)`` of the observations of every image."""
        s = self.image_starts
        return ((v, slice(int(s[v]), int(s[v + 1]))) for v in range(self.n_images))


def whitening(covariances: np.ndarray) -> np.ndarray:
    """``(a, b, c)`` per 2x2 covariance ``(N, 2, 2)``: ``A = [[a, 0], [b, c]] = L^-1``, ``Sigma = L L^T``; (N, 3)."""
    l00 = np.sqrt(covariances[:, 0, 0])
    l10 = covariances[:, 1, 0] / l00
    l11 = np.sqrt(covariances[:, 1, 1] - l10 * l10)
    return np.stack([1.0 / l00, -l10 / (l00 * l11), 1.0 / l11], axis=1)


def build_layout(
    n_images: int,
    n_points: int,
    obs_ids: np.ndarray,
    img: np.ndarray,
    pt: np.ndarray,
    pixels: np.ndarray,
    whiten: np.ndarray | None,
    image_camera: np.ndarray,
    free_intrinsics: list[np.ndarray],
    pose_fixed: np.ndarray,
    point_mask: np.ndarray,
) -> Layout:
    """The structure of a solve over the observations ``obs_ids``.

    Parameters
    ----------
    n_images, n_points : sizes of the problem
    obs_ids, img, pt : (N,) active observations, their images and points
    pixels : (N, 2) their pixels; whiten : (N, 3) or None, see :func:`whitening`
    image_camera : (V,) camera of each image
    free_intrinsics : per camera, the refined parameter indices
    pose_fixed : (V, 6) bool, pose increments held fixed
    point_mask : (P, 3) 1.0 where a point coordinate is solved for
    """
    n_free = np.array([len(f) for f in free_intrinsics], dtype=np.int64)
    intr_offset = 6 * n_images + np.concatenate([[0], np.cumsum(n_free)[:-1]]).astype(np.int64)
    n_cam = 6 * n_images + int(n_free.sum())
    m = 6 + int(n_free.max(initial=0))
    cam_free = np.ones(n_cam, dtype=bool)
    cam_free[: 6 * n_images] = ~pose_fixed.reshape(-1)

    # points with a free coordinate ranked by (first image, last image), fixed points last
    first = np.full(n_points, n_images, dtype=np.int64)
    last = np.full(n_points, -1, dtype=np.int64)
    np.minimum.at(first, pt, img)
    np.maximum.at(last, pt, img)
    free_point = point_mask.any(axis=1)
    rank_order = np.lexsort((last, first, ~free_point))
    rank = np.empty(n_points, dtype=np.int64)
    rank[rank_order] = np.arange(n_points)
    order = np.lexsort((rank[pt], img))
    obs_ids, img, pt, pixels = obs_ids[order], img[order], pt[order], pixels[order]
    whiten = None if whiten is None else np.ascontiguousarray(whiten[order].T)
    image_starts = np.searchsorted(img, np.arange(n_images + 1))

    image_cols = [
        np.concatenate([6 * v + np.arange(6), intr_offset[image_camera[v]] + np.arange(n_free[image_camera[v]])])
        for v in range(n_images)
    ]
    # camera-side column of each column of an observation's camera Jacobian; padding -> first pose column
    obs_cols = np.empty((len(img), m), dtype=np.int64)
    obs_cols[:, :6] = 6 * img[:, None] + np.arange(6)
    obs_cols[:, 6:] = 6 * img[:, None]
    cam_of_obs = image_camera[img]
    for k, nf in enumerate(n_free):
        if nf:
            sel = cam_of_obs == k
            obs_cols[sel, 6 : 6 + nf] = intr_offset[k] + np.arange(nf)
    n_cameras = len(free_intrinsics)
    group_obs: list[np.ndarray | None] = (
        [None] if n_cameras == 1 else [np.flatnonzero(cam_of_obs == k) for k in range(n_cameras)]
    )
    obs_rank = rank[pt]
    chunk_perm = np.argsort(obs_rank, kind="stable")
    chunk_perm = chunk_perm[: int(np.searchsorted(obs_rank[chunk_perm], int(free_point.sum())))]
    chunks, batches = _build_chunks(obs_rank[chunk_perm], obs_cols[chunk_perm], rank_order, m)
    return Layout(
        n_images, n_points, obs_ids, img, pt, np.ascontiguousarray(pixels.T), whiten, image_starts, group_obs,
        [np.asarray(f, dtype=np.int64) for f in free_intrinsics], image_cols, cam_free,
        point_mask.astype(np.float64), chunk_perm, chunks, batches, m,
    )


def _build_chunks(point_rank: np.ndarray, obs_cols: np.ndarray, rank_order: np.ndarray,
                  m: int) -> tuple[list[Chunk], list[Batch]]:
    """Chunks of consecutive point ranks with about :data:`_CHUNK_OBSERVATIONS` observations, in batches.

    ``point_rank`` : (N_free,) sorted ranks of the points of the observations in chunk order;
    ``obs_cols`` : (N_free, m) their camera-side columns; ``rank_order`` : point of each rank.
    """
    pieces = []  # (start, stop, rows, local (m, n_obs), ranks, n_points)
    start = 0
    n = len(point_rank)
    while start < n:
        stop = min(start + _CHUNK_OBSERVATIONS, n)
        stop = int(np.searchsorted(point_rank, point_rank[stop - 1], side="right"))  # end at a point boundary
        ranks = point_rank[start:stop] - point_rank[start]
        rows, inverse = np.unique(obs_cols[start:stop], return_inverse=True)
        pieces.append((start, stop, rows, inverse.reshape(obs_cols[start:stop].shape).T, ranks, int(ranks[-1]) + 1))
        start = stop
    chunks: list[Chunk] = []
    batches: list[Batch] = []
    k = 0
    while k < len(pieces):
        first, size = k, 0
        while k < len(pieces) and (k == first or size + len(pieces[k][2]) * 3 * pieces[k][5] <= _BATCH_ENTRIES):
            size += len(pieces[k][2]) * 3 * pieces[k][5]
            k += 1
        b_start, b_stop = pieces[first][0], pieces[k - 1][1]
        flat = np.empty((m, 3, b_stop - b_start), dtype=np.int64)
        offset = 0
        for c_start, c_stop, rows, local, ranks, n_pts in pieces[first:k]:
            view = flat[:, :, c_start - b_start : c_stop - b_start]
            view[...] = offset + local[:, None, :] * (3 * n_pts) + 3 * ranks[None, None, :] + np.arange(3)[None, :, None]
            points = rank_order[point_rank[c_start] : point_rank[c_start] + n_pts]
            chunks.append(Chunk(c_start, c_stop, rows, view, offset, n_pts, points))
            offset += len(rows) * 3 * n_pts
        batches.append(Batch(b_start, b_stop, range(first, k), flat.reshape(-1), size))
    return chunks, batches


# ---------------------------------------------------------------------- evaluation


def _camera_points(layout: Layout, state: State) -> tuple[np.ndarray, np.ndarray]:
    """``a = R X`` and ``x_cam = a + t`` of every observation, (3, N) each."""
    X = np.take(np.ascontiguousarray(state.X.T), layout.pt, axis=1)
    a = np.empty_like(X)
    xc = np.empty_like(X)
    for v, s in layout.image_slices():
        a[:, s] = state.R[v] @ X[:, s]
        xc[:, s] = a[:, s] + state.t[v][:, None]
    return a, xc


def _whiten(layout: Layout, x: np.ndarray) -> np.ndarray:
    """``A x`` for ``x : (2, ..., N)`` (first axis: the two pixel coordinates)."""
    if layout.whiten is None:
        return x
    a, b, c = layout.whiten
    return np.stack([a * x[0], b * x[0] + c * x[1]])


def _project(cam: Camera, xn: np.ndarray) -> np.ndarray:
    """Pixels ``(2, n)`` of normalized points ``xn : (2, n)``."""
    if not cam.has_distortion:
        return xn * cam.focal[:, None] + cam.principal_point[:, None]
    return cam.img_from_normalized(xn.T).T


def residuals(layout: Layout, state: State, loss: str, scale: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Cost ``0.5 * sum rho(|A r|^2)`` and the residuals of every observation.

    Returns
    -------
    cost : float, inf when a point is behind its camera or a value is not finite
    e2 : (N,) squared whitened residual norms
    r : (2, N) projected minus observed pixels
    """
    _, xc = _camera_points(layout, state)
    z = xc[2]
    with np.errstate(invalid="ignore"):  # z > _MIN_DEPTH * max(|x|, |y|, |z|), NaN not in front
        in_front = np.all(z > _MIN_DEPTH * np.maximum(np.abs(xc[0]), np.abs(xc[1])))
    if not in_front:
        return np.inf, np.full(len(z), np.inf), np.full((2, len(z)), np.nan)
    xn = xc[:2] / z
    pix = np.empty_like(xn)
    for cam, sel in zip(state.cameras, layout.group_obs):
        s = slice(None) if sel is None else sel
        pix[:, s] = _project(cam, xn[:, s])
    r = pix - layout.pixels
    rw = _whiten(layout, r)
    e2 = rw[0] ** 2 + rw[1] ** 2
    rho, _ = evaluate_loss(loss, scale, e2)
    cost = 0.5 * float(np.sum(rho))
    return (cost if np.isfinite(cost) else np.inf), e2, r


@dataclass
class Linearization:
    """Residuals and Jacobians at a state (weighted by the whitening and ``sqrt(rho')``).

    Attributes
    ----------
    cost : 0.5 * sum rho
    r : (2, N) weighted residuals
    Jc : (2, m, N) derivative by the camera side: pose ``(dw, dt)`` then refined intrinsics
    Jp : (2, 3, N) derivative by the point (zero for fixed coordinates)
    """

    cost: float
    r: np.ndarray
    Jc: np.ndarray
    Jp: np.ndarray


def _pixel_jacobian(cam: Camera, xn: np.ndarray, free: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Pixels ``(2, n)``, ``d pixel / d xn (2, 2, n)`` and ``d pixel / d params[free] (2, k, n)`` (None if no free)."""
    if not cam.has_distortion and not len(free):
        f = cam.focal
        d_xn = np.zeros((2, 2, xn.shape[1]))
        d_xn[0, 0], d_xn[1, 1] = f[0], f[1]
        return xn * f[:, None] + cam.principal_point[:, None], d_xn, None
    pix, d_xn, d_par = cam.img_from_normalized_jacobian(xn.T)
    d_free = np.transpose(d_par[:, :, free], (1, 2, 0)) if len(free) else None
    return pix.T, np.transpose(d_xn, (1, 2, 0)), d_free


def linearize(layout: Layout, state: State, loss: str, scale: float) -> Linearization:
    """Residuals and analytic Jacobians of all observations (see the module docstring)."""
    a, xc = _camera_points(layout, state)
    inv_z = 1.0 / xc[2]
    xn = xc[:2] * inv_z
    n = len(inv_z)
    pix = np.empty((2, n))
    d_xn = np.empty((2, 2, n))
    Jc = np.empty((2, layout.m, n))
    Jc[:, 6:] = 0.0
    for cam, sel, free in zip(state.cameras, layout.group_obs, layout.free_intrinsics):
        s = slice(None) if sel is None else sel
        p, dx, dp = _pixel_jacobian(cam, xn[:, s], free)
        pix[:, s], d_xn[:, :, s] = p, dx
        if dp is not None:
            Jc[:, 6 : 6 + len(free), s] = dp
    # D = d pixel / d x_cam = d_xn @ [[1/z, 0, -u/z], [0, 1/z, -v/z]]
    D = np.empty((2, 3, n))
    D[:, 0] = d_xn[:, 0] * inv_z
    D[:, 1] = d_xn[:, 1] * inv_z
    D[:, 2] = -(D[:, 0] * xn[0] + D[:, 1] * xn[1])
    r = _whiten(layout, pix - layout.pixels)
    D = _whiten(layout, D)
    if layout.m > 6:
        Jc[:, 6:] = _whiten(layout, Jc[:, 6:])
    e2 = r[0] ** 2 + r[1] ** 2
    rho, weight = evaluate_loss(loss, scale, e2)
    if loss != "trivial":
        sw = np.sqrt(weight)
        r = r * sw
        D = D * sw
        Jc[:, 6:] *= sw
    # d/d dw of row k: a x D_k (in place: these arrays are large)
    tmp = np.empty((2, n))
    for i, (j, k) in enumerate(((1, 2), (2, 0), (0, 1))):
        np.multiply(D[:, k], a[j], out=Jc[:, i])
        np.multiply(D[:, j], a[k], out=tmp)
        Jc[:, i] -= tmp
    Jc[:, 3:6] = D
    Jp = np.empty((2, 3, n))
    for v, s in layout.image_slices():
        Rt = state.R[v].T
        Jp[0, :, s] = Rt @ D[0, :, s]
        Jp[1, :, s] = Rt @ D[1, :, s]
    if not np.all(layout.point_mask):
        Jp *= np.take(layout.point_mask.T, layout.pt, axis=1)
    return Linearization(0.5 * float(np.sum(rho)), r, Jc, Jp)


def redundancy_residuals(layout: Layout, state: State, kept: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared whitened residuals normalized by their redundancy, and their degrees of freedom.

    For observation ``o`` of point ``p``, with the whitened point Jacobian ``Jp_o`` and the
    normal matrix ``V_p`` of the point's *kept* observations (``kept : (N,)`` bool, layout
    order), the cofactor matrix of the residual is approximately ``Q_o = I - Jp_o V_p^-1 Jp_o^T``
    for a kept observation and ``I + Jp_o V_p^-1 Jp_o^T`` for a removed one (a prediction);
    the share of the cameras, each observed many times, is neglected. Returns
    ``q_o = r_o^T Q_o^+ r_o``, which for an inlier with unit-weight standard deviation
    ``sigma`` follows ``sigma^2`` times a chi-square with ``dof_o`` degrees of freedom (the
    rank of ``Q_o``: 2, or 1 for instance along the epipolar direction of a two-view
    point), and ``dof_o``.
    """
    lin = linearize(layout, state, "trivial", 1.0)
    w = kept.astype(np.float64)
    determined = np.bincount(layout.pt, w, minlength=layout.n_points) >= 2  # the others are held fixed
    Jp, r = lin.Jp * determined[layout.pt], lin.r
    V = np.stack([np.bincount(layout.pt, w * (Jp[0, i] * Jp[0, j] + Jp[1, i] * Jp[1, j]), minlength=layout.n_points) for i, j in _SYM])
    M = _point_factors(V, layout.point_mask.T * determined, 0.0)
    M[:, ~np.isfinite(M).all(axis=0)] = 0.0  # a degenerate point (e.g. run off to infinity): no leverage
    K = lower_times(np.take(M, layout.pt, axis=1), np.transpose(Jp, (1, 0, 2)))  # (3, 2, N): L^-1 Jp^T, H = K^T K
    sign = np.where(kept, 1.0, -1.0)
    h00 = sign * np.sum(K[:, 0] * K[:, 0], axis=0)
    h01 = sign * np.sum(K[:, 0] * K[:, 1], axis=0)
    h11 = sign * np.sum(K[:, 1] * K[:, 1], axis=0)
    a, b, c = 1.0 - h00, -h01, 1.0 - h11
    half_trace = 0.5 * (a + c)
    gap = np.sqrt(0.25 * (a - c) ** 2 + b * b)
    lam_max, lam_min = half_trace + gap, half_trace - gap
    det = a * c - b * b
    full = lam_min > _MIN_REDUNDANCY
    single = ~full & (lam_max > _MIN_REDUNDANCY)
    with np.errstate(divide="ignore", invalid="ignore"):
        q_full = (c * r[0] ** 2 - 2.0 * b * r[0] * r[1] + a * r[1] ** 2) / det
        q_single = (a * r[0] ** 2 + 2.0 * b * r[0] * r[1] + c * r[1] ** 2) / lam_max**2  # r^T Q r / lam^2 = r^T Q^+ r
    q = np.where(full, q_full, np.where(single, q_single, 0.0))
    dof = np.where(full, 2, np.where(single, 1, 0))
    return q, dof


# ---------------------------------------------------------------------- normal equations

#: Index pairs of the 6 unique entries of a symmetric 3x3 matrix, in the order 00 01 02 11 12 22.
_SYM = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


@dataclass
class Normal:
    """The blocks of ``J^T J`` and ``J^T r`` (undamped), with the Jacobians they come from.

    The camera-point blocks ``W_o = Jc_o^T Jp_o`` are never formed: products with them go
    through ``Jc`` and ``Jp``.

    Attributes
    ----------
    lin : the linearization
    U_blocks : per image, its ``(m_v, m_v)`` block on ``image_cols[v]``
    U_diag : (n_cam,) diagonal of ``U``
    g_c : (n_cam,) camera-side gradient ``J_c^T r``
    V : (6, P) unique entries of the point blocks (00 01 02 11 12 22)
    g_p : (3, P) point gradients
    Jc_perm : (2, m, N_free) ``Jc`` of the observations in chunk order (``chunk_perm``)
    Jp_perm : (2, 3, N_free) ``Jp`` in chunk order
    U_dense : (n_cam, n_cam) ``U`` as a dense matrix, made by the first dense
        :func:`reduced_system` of these equations and kept for the next (it does not depend on the damping)
    """

    lin: Linearization
    U_blocks: list[np.ndarray]
    U_diag: np.ndarray
    g_c: np.ndarray
    V: np.ndarray
    g_p: np.ndarray
    Jc_perm: np.ndarray
    Jp_perm: np.ndarray
    U_dense: np.ndarray | None = None


def _camera_times(layout: Layout, Jc: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``sum_o Jc_o^T y_o`` on the camera side for per-observation vectors ``y : (2, N)``."""
    out = np.zeros(layout.n_cam)
    for v, s in layout.image_slices():
        cols = layout.image_cols[v]
        k = len(cols)
        out[cols] += Jc[0, :k, s] @ y[0, s] + Jc[1, :k, s] @ y[1, s]
    return out


def normal_equations(layout: Layout, lin: Linearization) -> Normal:
    """The blocks of the normal equations of a linearization."""
    Jc, Jp, r = lin.Jc, lin.Jp, lin.r
    U_diag = np.zeros(layout.n_cam)
    U_blocks = []
    for v, s in layout.image_slices():
        cols = layout.image_cols[v]
        k = len(cols)
        block = Jc[0, :k, s] @ Jc[0, :k, s].T + Jc[1, :k, s] @ Jc[1, :k, s].T
        U_blocks.append(block)
        U_diag[cols] += np.diag(block)
    P = layout.n_points
    pt = layout.pt
    V = np.stack([np.bincount(pt, Jp[0, i] * Jp[0, j] + Jp[1, i] * Jp[1, j], minlength=P) for i, j in _SYM])
    g_p = np.stack([np.bincount(pt, Jp[0, j] * r[0] + Jp[1, j] * r[1], minlength=P) for j in range(3)])
    perm = layout.chunk_perm
    return Normal(lin, U_blocks, U_diag, _camera_times(layout, Jc, r), V, g_p,
                  np.take(Jc, perm, axis=2), np.take(Jp, perm, axis=2))


def gradient_max(layout: Layout, normal: Normal) -> float:
    """Largest absolute entry of the gradient over the free unknowns."""
    gc = np.abs(normal.g_c[layout.cam_free])
    gp = np.abs(normal.g_p * layout.point_mask.T)
    return float(max(gc.max(initial=0.0), gp.max(initial=0.0)))


def _damped_points(layout: Layout, normal: Normal, lam: float) -> np.ndarray | None:
    """(6, P) entries of ``M = L^-1`` (00 10 11 20 21 22) of the damped point blocks, None if one is not positive definite."""
    M = _point_factors(normal.V, layout.point_mask.T, lam)
    return M if np.isfinite(M).all() else None


def _point_factors(V: np.ndarray, mask: np.ndarray, lam: float) -> np.ndarray:
    """``M = L^-1`` of ``V + lam * clip(diag V)`` (``V : (6, P)`` unique entries); NaN columns where not positive definite.

    Fixed coordinates (``mask : (3, P)`` zero) get a unit diagonal (their entries of ``Jp`` and ``g_p`` are zero).
    """
    V = V.copy()
    diag = V[[0, 3, 5]]
    V[[0, 3, 5]] = np.where(mask > 0, diag + lam * np.clip(diag, MIN_DIAGONAL, MAX_DIAGONAL), 1.0)
    a00, a01, a02, a11, a12, a22 = V
    with np.errstate(invalid="ignore", divide="ignore"):
        l00 = np.sqrt(a00)
        l10 = a01 / l00
        l20 = a02 / l00
        l11 = np.sqrt(a11 - l10 * l10)
        l21 = (a12 - l20 * l10) / l11
        l22 = np.sqrt(a22 - l20 * l20 - l21 * l21)
        m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
        m10 = -l10 * m00 * m11
        m21 = -l21 * m11 * m22
        m20 = -(l20 * m00 + l21 * m10) * m22
    return np.stack([m00, m10, m11, m20, m21, m22])


def lower_times(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``M x`` for ``x : (3, ...)``, ``M : (6, ...)`` lower triangular as returned by :func:`_damped_points`."""
    return np.stack([M[0] * x[0], M[1] * x[0] + M[2] * x[1], M[3] * x[0] + M[4] * x[1] + M[5] * x[2]])


def lower_t_times(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``M^T x`` for ``x : (3, ...)``."""
    return np.stack([M[0] * x[0] + M[1] * x[1] + M[3] * x[2], M[2] * x[1] + M[4] * x[2], M[5] * x[2]])


def chunk_factors(layout: Layout, normal: Normal, M: np.ndarray) -> np.ndarray:
    """``K_o = Jp_o M_p^T`` of the observations in chunk order, ``(2, 3, N_free)``: ``B_o = W_o M_p^T = Jc_o^T K_o``."""
    Mo = np.take(M, layout.pt[layout.chunk_perm], axis=1)
    Jp = normal.Jp_perm
    return np.stack(
        [Jp[:, 0] * Mo[0], Jp[:, 0] * Mo[1] + Jp[:, 1] * Mo[2], Jp[:, 0] * Mo[3] + Jp[:, 1] * Mo[4] + Jp[:, 2] * Mo[5]], axis=1
    )


def _chunk_values(Jc: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``B_o = Jc_o^T K_o`` of observations ``Jc : (2, m, n)``, ``K : (2, 3, n)``, as (m, 3, n)."""
    out = np.empty((Jc.shape[1], 3, Jc.shape[2]))
    tmp = np.empty(Jc.shape[1:])
    for j in range(3):
        np.multiply(Jc[0], K[0, j], out=out[:, j])
        np.multiply(Jc[1], K[1, j], out=tmp)
        out[:, j] += tmp
    return out


def chunk_matrix(chunk: Chunk, Jc_perm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The dense (r, 3 * n_points) matrix of the blocks ``Jc_o^T K_o`` of a chunk's observations."""
    s = slice(chunk.start, chunk.stop)
    values = _chunk_values(Jc_perm[:, :, s], K[:, :, s]).reshape(-1)
    return np.bincount((chunk.flat - chunk.offset).reshape(-1), weights=values, minlength=chunk.size).reshape(len(chunk.rows), -1)


def chunk_matrices(layout: Layout, Jc_perm: np.ndarray, K: np.ndarray):
    """``(chunk, matrix)`` of every chunk, as :func:`chunk_matrix`, filled batch by batch."""
    for batch in layout.batches:
        s = slice(batch.start, batch.stop)
        values = _chunk_values(Jc_perm[:, :, s], K[:, :, s]).reshape(-1)
        buffer = np.bincount(batch.flat, weights=values, minlength=batch.size)
        for k in batch.chunks:
            chunk = layout.chunks[k]
            yield chunk, buffer[chunk.offset : chunk.offset + chunk.size].reshape(len(chunk.rows), -1)


@dataclass
class Reduced:
    """The damped reduced camera system ``S dc = b`` and what back-substitution needs.

    Attributes
    ----------
    S : (n_cam, n_cam) dense array or scipy.sparse CSR matrix (all camera-side parameters)
    b : (n_cam,) right-hand side
    M : (6, P) inverse Cholesky factors of the damped point blocks
    damping_c : (n_cam,) and damping_p : (3, P) the added diagonals ``lambda * D^2``
    """

    S: np.ndarray | scipy.sparse.csr_matrix
    b: np.ndarray
    M: np.ndarray
    damping_c: np.ndarray
    damping_p: np.ndarray


def reduced_system(layout: Layout, normal: Normal, lam: float, sparse: bool) -> Reduced | None:
    """The Schur complement of the damped normal equations; None if a point block is not positive definite."""
    M = _damped_points(layout, normal, lam)
    if M is None:
        return None
    damping_c = lam * np.clip(normal.U_diag, MIN_DIAGONAL, MAX_DIAGONAL)
    damping_p = lam * np.clip(normal.V[[0, 3, 5]], MIN_DIAGONAL, MAX_DIAGONAL) * layout.point_mask.T
    # b = -g_c + sum_o W_o V_p^-1 g_p = -g_c + sum_o Jc_o^T (Jp_o V_p^-1 g_p)
    y = np.take(lower_t_times(M, lower_times(M, normal.g_p)), layout.pt, axis=1)
    Jp = normal.lin.Jp
    w = Jp[:, 0] * y[0] + Jp[:, 1] * y[1] + Jp[:, 2] * y[2]
    b = _camera_times(layout, normal.lin.Jc, w) - normal.g_c
    K = chunk_factors(layout, normal, M)
    n_cam = layout.n_cam
    if not sparse:
        if normal.U_dense is None:
            U = np.zeros((n_cam, n_cam))
            for cols, block in zip(layout.image_cols, normal.U_blocks):
                U[np.ix_(cols, cols)] += block
            normal.U_dense = U
        S = normal.U_dense.copy()
        S[np.diag_indices(n_cam)] += damping_c
        for chunk, Bc in chunk_matrices(layout, normal.Jc_perm, K):
            S[np.ix_(chunk.rows, chunk.rows)] -= Bc @ Bc.T
        return Reduced(S, b, M, damping_c, damping_p)
    rows, cols, vals = [], [], []
    for c, block in zip(layout.image_cols, normal.U_blocks):
        rows.append(np.repeat(c, len(c)))
        cols.append(np.tile(c, len(c)))
        vals.append(block.reshape(-1))
    rows.append(np.arange(n_cam))
    cols.append(np.arange(n_cam))
    vals.append(damping_c)
    for chunk, Bc in chunk_matrices(layout, normal.Jc_perm, K):
        r = len(chunk.rows)
        rows.append(np.repeat(chunk.rows, r))
        cols.append(np.tile(chunk.rows, r))
        vals.append(-(Bc @ Bc.T).reshape(-1))
    S = scipy.sparse.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_cam, n_cam)
    ).tocsr()
    return Reduced(S, b, M, damping_c, damping_p)


def solve_cameras(layout: Layout, red: Reduced, method: str, cg_rtol: float) -> np.ndarray | None:
    """Solve the free part of ``S dc = b``; ``method`` "dense" (Cholesky), "sparse" (sparse LU) or "cg".

    Returns
    -------
    (n_cam,) increments, zero for fixed parameters; None if the system is not positive definite
    or the solve failed
    """
    free = layout.cam_free
    dc = np.zeros(layout.n_cam)
    if not free.any():
        return dc
    b = red.b[free]
    if method == "dense":
        S = red.S[np.ix_(free, free)]
        try:
            factor = scipy.linalg.cho_factor(S, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            return None
        x = scipy.linalg.cho_solve(factor, b, check_finite=False)
    else:
        idx = np.flatnonzero(free)
        S = red.S[idx][:, idx].tocsc()
        if method == "sparse":
            try:
                x = scipy.sparse.linalg.splu(S, permc_spec="MMD_AT_PLUS_A").solve(b)
            except RuntimeError:
                return None
        else:
            x, info = scipy.sparse.linalg.cg(S, b, rtol=cg_rtol, maxiter=10 * len(b), M=_block_jacobi(layout, S, idx))
            if info != 0:
                return None
    if not np.isfinite(x).all():
        return None
    dc[free] = x
    return dc


def _block_jacobi(layout: Layout, S: scipy.sparse.csc_matrix, idx: np.ndarray) -> scipy.sparse.linalg.LinearOperator:
    """Preconditioner: the inverse of the diagonal blocks of ``S`` (one per image pose, one per camera)."""
    position = np.full(layout.n_cam, -1)
    position[idx] = np.arange(len(idx))
    groups = [position[6 * v : 6 * v + 6] for v in range(layout.n_images)]
    intr = np.arange(6 * layout.n_images, layout.n_cam)
    if len(intr):
        groups.append(position[intr])
    Sd = S.tocsr()
    rows, cols, vals = [], [], []
    for g in groups:
        g = g[g >= 0]
        if len(g) == 0:
            continue
        block = Sd[g][:, g].toarray()
        inv = np.linalg.pinv(block, hermitian=True)
        rows.append(np.repeat(g, len(g)))
        cols.append(np.tile(g, len(g)))
        vals.append(inv.reshape(-1))
    P = scipy.sparse.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=S.shape).tocsr()
    return scipy.sparse.linalg.aslinearoperator(P)


def back_substitute(layout: Layout, normal: Normal, red: Reduced, dc: np.ndarray) -> np.ndarray:
    """Point increments ``dX_p = -V_p^-1 (g_p + sum_o W_o^T dc_o)``, (P, 3), with ``W_o^T dc_o = Jp_o^T (Jc_o dc_o)``."""
    Jc, Jp = normal.lin.Jc, normal.lin.Jp
    y = np.empty((2, Jc.shape[2]))
    for v, s in layout.image_slices():
        cols = layout.image_cols[v]
        k = len(cols)
        y[0, s] = dc[cols] @ Jc[0, :k, s]
        y[1, s] = dc[cols] @ Jc[1, :k, s]
    rhs = normal.g_p + np.stack(
        [np.bincount(layout.pt, Jp[0, j] * y[0] + Jp[1, j] * y[1], minlength=layout.n_points) for j in range(3)]
    )
    return (-lower_t_times(red.M, lower_times(red.M, rhs))).T * layout.point_mask


def model_decrease(normal: Normal, red: Reduced, dc: np.ndarray, dX: np.ndarray, cam_free: np.ndarray) -> float:
    """Decrease of the Gauss-Newton model ``0.5 (dx^T lambda D^2 dx - g^T dx)`` of a damped step."""
    dcf = np.where(cam_free, dc, 0.0)
    g_dot = float(normal.g_c @ dcf + np.sum(normal.g_p * dX.T))
    damp = float(np.sum(red.damping_c * dcf * dcf) + np.sum(red.damping_p * dX.T * dX.T))
    return 0.5 * (damp - g_dot)


def apply_step(layout: Layout, state: State, dc: np.ndarray, dX: np.ndarray) -> State:
    """The state moved by the increments (rotations on the manifold)."""
    V = layout.n_images
    pose = dc[: 6 * V].reshape(V, 6)
    R = so3_exp(pose[:, :3]) @ state.R
    t = state.t + pose[:, 3:]
    cameras = list(state.cameras)
    offset = 6 * V
    for k, free in enumerate(layout.free_intrinsics):
        if len(free):
            cam = cameras[k]
            params = np.array(cam.params)
            params[free] += dc[offset : offset + len(free)]
            offset += len(free)
            try:
                cameras[k] = Camera(cam.model, cam.width, cam.height, params, cam.camera_id)
            except ValueError:
                return _invalid(state)
    return State(R, t, state.X + dX, tuple(cameras))


def _invalid(state: State) -> State:
    """A state whose cost is infinite (a camera update left the valid range, e.g. focal <= 0)."""
    return State(state.R, state.t, np.full_like(state.X, np.nan), state.cameras)
