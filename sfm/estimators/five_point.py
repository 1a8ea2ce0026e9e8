"""The calibrated five-point relative-pose solver, batched over many minimal samples.

Stewénius, Engels, Nistér, "Recent developments on direct relative orientation",
ISPRS J. Photogrammetry & Remote Sensing 60 (2006), building on Nistér, "An efficient
solution to the five-point relative pose problem", PAMI 26(6) 2004.

The essential matrix of five correspondences lies in the 4-dimensional null space of
their epipolar constraints, ``E = x X + y Y + z Z + W``. The cubic constraints
``det E = 0`` and ``2 E E^T E - tr(E E^T) E = 0`` give ten equations in the 20
monomials of degree <= 3 in (x, y, z). Eliminating the ten cubic monomials leaves
the quotient ring spanned by ``{x^2, xy, xz, y^2, yz, z^2, x, y, z, 1}``; the matrix of
multiplication by ``x`` in that basis (the action matrix) has the solutions as its
eigenvalues and the monomial vectors at the solutions as its eigenvectors. Every real
eigenvector is a solution; each is polished by Newton steps on its pose (R, t).

All steps work on stacks of problems at once: one batched SVD, one batched solve,
one batched eigendecomposition.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import product

import numpy as np

from sfm.geometry.rigid import skew, so3_exp
from sfm.validation import as_points, same_length

# --- monomials of degree <= 3 in (x, y, z) -------------------------------------------------

#: exponents of the 4 monomials of a linear polynomial: x, y, z, 1
_DEG1 = ((1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0))
#: the ten cubic monomials, eliminated first
_CUBIC = ((3, 0, 0), (2, 1, 0), (2, 0, 1), (1, 2, 0), (1, 1, 1), (1, 0, 2), (0, 3, 0), (0, 2, 1), (0, 1, 2), (0, 0, 3))
#: the basis of the quotient ring
_BASIS = ((2, 0, 0), (1, 1, 0), (1, 0, 1), (0, 2, 0), (0, 1, 1), (0, 0, 2), (1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0))
_DEG2 = tuple(m for m in _BASIS)  # all monomials of degree <= 2 (same set as the basis)
_DEG3 = _CUBIC + _BASIS  # all 20 monomials of degree <= 3, cubic ones first
_IDX_X, _IDX_Y, _IDX_Z, _IDX_1 = 6, 7, 8, 9  # positions of x, y, z, 1 in _BASIS


@lru_cache(maxsize=None)
def _product_table(a: tuple, b: tuple, c: tuple) -> np.ndarray:
    """0/1 tensor ``T[i, j, k] = 1`` iff monomial ``a[i] * b[j] == c[k]``."""
    index = {m: k for k, m in enumerate(c)}
    T = np.zeros((len(a), len(b), len(c)))
    for (i, ma), (j, mb) in product(enumerate(a), enumerate(b)):
        T[i, j, index[tuple(p + q for p, q in zip(ma, mb))]] = 1.0
    return T


def _action_rows() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """How ``x * b`` for each basis monomial ``b`` is expressed.

    Returns rows whose product is cubic (with the index of that cubic monomial) and rows
    whose product is again a basis monomial (with the index of that basis monomial).
    """
    cubic_index = {m: k for k, m in enumerate(_CUBIC)}
    basis_index = {m: k for k, m in enumerate(_BASIS)}
    rows_c, cols_c, rows_b, cols_b = [], [], [], []
    for i, m in enumerate(_BASIS):
        xm = (m[0] + 1, m[1], m[2])
        if xm in cubic_index:
            rows_c.append(i)
            cols_c.append(cubic_index[xm])
        else:
            rows_b.append(i)
            cols_b.append(basis_index[xm])
    return np.array(rows_c), np.array(cols_c), np.array(rows_b), np.array(cols_b)


_ACT_ROWS_C, _ACT_COLS_C, _ACT_ROWS_B, _ACT_COLS_B = _action_rows()

# A fixed, generic rotation of the null-space basis: keeps the de-homogenization w = 1
# from meeting a structured degeneracy of the SVD's basis (deterministic, data-independent).
_MIX = np.linalg.qr(np.array([[0.84, -0.31, 0.27, 0.35], [0.17, 0.92, -0.22, 0.29],
                              [-0.41, 0.13, 0.88, 0.19], [0.26, -0.18, -0.33, 0.89]]))[0]


def _times(p: np.ndarray, q: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Products of polynomials ``p : (..., a)`` and ``q : (..., b)`` -> ``(..., c)`` by a product table."""
    outer = p[..., :, None] * q[..., None, :]
    outer = outer.reshape(outer.shape[:-2] + (-1,))
    return outer @ table.reshape(-1, table.shape[-1])


def _cubic_constraints(N: np.ndarray) -> np.ndarray:
    """The ten cubic constraints of E for stacks of null-space bases.

    Parameters
    ----------
    N : (B, 4, 9) null-space vectors X, Y, Z, W of each problem (row-major 3x3)

    Returns
    -------
    (B, 10, 20) coefficients over the monomials ``_DEG3``.
    """
    E = np.moveaxis(N.reshape(-1, 4, 3, 3), 1, -1)  # E as 3x3 linear polynomials: (B, 3, 3, 4)
    T11 = _product_table(_DEG1, _DEG1, _DEG2)
    T21 = _product_table(_DEG2, _DEG1, _DEG3)
    # E E^T: sum over k of E[i, k] * E[j, k]
    EEt = _times(E[:, :, None, :, :], E[:, None, :, :, :], T11).sum(axis=3)  # (B,3,3,10)
    # E E^T E: sum over k of EEt[i, k] * E[k, j]
    EEtE = _times(EEt[:, :, None, :, :], np.swapaxes(E, 1, 2)[:, None, :, :, :], T21).sum(axis=3)  # (B,3,3,20)
    trace = EEt[:, 0, 0] + EEt[:, 1, 1] + EEt[:, 2, 2]  # (B,10)
    trE = _times(trace[:, None, None, :], E, T21)
    trace_eq = (2.0 * EEtE - trE).reshape(-1, 9, 20)
    # det E by cofactors along the first row
    minors = _times(E[:, 1, [1, 2, 0]], E[:, 2, [2, 0, 1]], T11) - _times(E[:, 1, [2, 0, 1]], E[:, 2, [1, 2, 0]], T11)
    det = _times(minors, E[:, 0], T21).sum(axis=1)  # (B,20)
    return np.concatenate([det[:, None, :], trace_eq], axis=1)


def _polish_poses(E: np.ndarray, h1: np.ndarray, h2: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Gauss-Newton on the epipolar residuals ``h2^T [t]_x R h1`` over the pose of each ``E``.

    Parameters
    ----------
    E : (M, 3, 3) essential matrices from the action matrix
    h1, h2 : (M, n, 3) homogeneous normalized points of the problem of each matrix
    iterations : at most this many steps; a matrix leaves the loop once its step is at
        rounding level or does not lower its residual

    Returns
    -------
    (M, 3, 3) polished essential matrices, unit norm. Staying on the essential manifold
    (R, t with |t| = 1) keeps this well posed where the cubic constraints are
    ill-conditioned, as for nearly pure rotations.
    """
    U, _, Vt = np.linalg.svd(E)
    U = U * np.sign(np.linalg.det(U))[:, None, None]
    Vt = Vt * np.sign(np.linalg.det(Vt))[:, None, None]
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R = U @ W @ Vt
    t = U[:, :, 2]
    gen = skew(np.eye(3))  # (3, 3, 3)

    def residual(R: np.ndarray, t: np.ndarray, h1: np.ndarray, h2: np.ndarray) -> np.ndarray:
        return np.einsum("mni,mij,mnj->mn", h2, skew(t) @ R, h1)

    r = residual(R, t, h1, h2)
    active = np.arange(len(E))
    for _ in range(iterations):
        Ra, ta, ra, g1, g2 = R[active], t[active], r[active], h1[active], h2[active]
        # tangent basis of the unit sphere at t
        b1 = np.cross(ta, np.eye(3)[np.argmin(np.abs(ta), axis=1)])
        b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
        b2 = np.cross(ta, b1)
        G = np.concatenate([skew(ta)[:, None] @ gen[None] @ Ra[:, None],  # rotation: [t]x [e_k]x R
                            skew(np.stack([b1, b2], 1)) @ Ra[:, None]], axis=1)  # translation: [b_j]x R
        J = np.einsum("mni,mkij,mnj->mnk", g2, G, g1)  # (m, n, 5)
        JtJ = np.swapaxes(J, 1, 2) @ J
        Jtr = np.einsum("mnk,mn->mk", J, ra)
        with np.errstate(all="ignore"):
            try:
                step = -np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
            except np.linalg.LinAlgError:  # an exactly singular system in the batch: damp all slightly
                damp = 1e-12 * np.trace(JtJ, axis1=1, axis2=2) + 1e-200
                step = -np.linalg.solve(JtJ + damp[:, None, None] * np.eye(5), Jtr[..., None])[..., 0]
        finite = np.isfinite(step).all(axis=1)
        step = np.where(finite[:, None], step, 0.0)
        R_new = so3_exp(step[:, :3]) @ Ra
        t_new = ta + b1 * step[:, 3:4] + b2 * step[:, 4:5]
        t_new /= np.linalg.norm(t_new, axis=1, keepdims=True)
        r_new = residual(R_new, t_new, g1, g2)
        better = finite & ((r_new**2).sum(1) < (ra**2).sum(1))
        upd = active[better]
        R[upd], t[upd], r[upd] = R_new[better], t_new[better], r_new[better]
        active = active[better & (np.abs(step).max(axis=1) > 1e-13)]
        if len(active) == 0:
            break
    E = skew(t) @ R
    return E / np.linalg.norm(E, axis=(1, 2), keepdims=True)


def _solve_or_nan(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        return np.full(b.shape, np.nan)


def five_point(x1: np.ndarray, x2: np.ndarray, *, polish: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """All real essential matrices of (stacks of) five calibrated correspondences.

    Parameters
    ----------
    x1, x2 : (B, 5, 2) or (5, 2) normalized image coordinates in image 1 and 2
        (more than five points per problem are allowed; the constraint matrix is then
        reduced to its four-dimensional least-squares null space).
    polish : refine each root by Newton on its pose (see :func:`_polish_poses`).

    Returns
    -------
    E : (M, 3, 3) essential matrices, unit Frobenius norm, with ``x2^T E x1 = 0``
    problem : (M,) index of the problem each matrix solves (all zeros for a single problem)
    """
    x1 = np.asarray(x1, dtype=np.float64)
    x2 = np.asarray(x2, dtype=np.float64)
    if x1.ndim == 2:
        as_points("x1", x1, 2, 5)
        as_points("x2", x2, 2, 5)
        same_length(("x1", "x2"), x1, x2)
        x1, x2 = x1[None], x2[None]
    if x1.ndim != 3 or x1.shape[-1] != 2 or x1.shape[1] < 5:
        raise ValueError(f"x1: expected shape (B, n>=5, 2), got {x1.shape}")
    if x2.shape != x1.shape:
        raise ValueError(f"x2: expected the shape of x1 {x1.shape}, got {x2.shape}")
    if not (np.isfinite(x1).all() and np.isfinite(x2).all()):
        raise ValueError("x1, x2: have NaN or infinite values")
    B = x1.shape[0]
    h1 = np.concatenate([x1, np.ones(x1.shape[:2] + (1,))], axis=2)
    h2 = np.concatenate([x2, np.ones(x2.shape[:2] + (1,))], axis=2)
    # epipolar constraints x2^T E x1 = 0 as rows over vec(E) (row-major)
    Q = (h2[:, :, :, None] * h1[:, :, None, :]).reshape(B, -1, 9)
    if Q.shape[1] == 5:  # minimal: the null space is the orthogonal complement of the 5 rows
        basis = np.swapaxes(np.linalg.qr(np.swapaxes(Q, 1, 2), mode="complete")[0][:, :, 5:], 1, 2)
    else:  # least squares: the four smallest right singular vectors
        basis = np.linalg.svd(Q)[2][:, 5:9, :]
    N = _MIX @ basis  # (B, 4, 9): X, Y, Z, W
    C = _cubic_constraints(N)
    A, Bm = C[:, :, :10], C[:, :, 10:]
    with np.errstate(all="ignore"):
        try:
            G = np.linalg.solve(A, Bm)
        except np.linalg.LinAlgError:  # some problem is exactly singular: solve one by one
            G = np.stack([_solve_or_nan(a, b) for a, b in zip(A, Bm)])
    good = np.isfinite(G).all(axis=(1, 2)) & (np.abs(G).max(axis=(1, 2)) < 1e12)
    M = np.zeros((B, 10, 10))
    M[:, _ACT_ROWS_C, :] = -G[:, _ACT_COLS_C, :]
    M[:, _ACT_ROWS_B, _ACT_COLS_B] = 1.0
    M[~good] = 0.0
    vals, vecs = np.linalg.eig(M)  # vecs[b, :, s] is the monomial vector of solution s
    v1 = vecs[:, _IDX_1, :]
    scale = np.abs(vals) + 1.0
    real = (np.abs(vals.imag) <= 1e-8 * scale) & (np.abs(v1) > 1e-12) & good[:, None]
    b_idx, s_idx = np.nonzero(real)
    v = vecs[b_idx, :, s_idx]
    xyz = (v[:, [_IDX_X, _IDX_Y, _IDX_Z]] / v[:, [_IDX_1]]).real
    coeff = np.concatenate([xyz, np.ones((len(xyz), 1))], axis=1)  # (M,4)
    E = np.einsum("mk,mkj->mj", coeff, N[b_idx]).reshape(-1, 3, 3)
    norm = np.linalg.norm(E, axis=(1, 2))
    keep = np.isfinite(norm) & (norm > 0)
    E, b_idx = E[keep] / norm[keep, None, None], b_idx[keep]
    if polish and len(E):
        E = _polish_poses(E, h1[b_idx], h2[b_idx])
    return E, b_idx
