"""Tests of matching.correlation: rotation-normalized patches, CCC, mutual best matching."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from matching.correlation import (
    Matches,
    extract_patches,
    initial_affine,
    match_all,
    match_guided,
    match_positions,
    normalize_patches,
)
from matching.lsm import least_squares_match
from texture_warps import noise_texture, render

NOISE = 2.0 / 255.0
ROTATION = np.radians(40.0)


# --------------------------------------------------------------------------- test images


def texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Supersampled texture: smoothed noise at 1, 2 and 4 output pixels."""
    return noise_texture(rng, shape, ((1.0, 1.0), (2.0, 1.4), (4.0, 2.0)))


def rotation(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


@pytest.fixture(scope="module")
def rotated_pair():
    """Image 2 = image 1 rotated by 40 degrees about the centre and shifted, both with noise."""
    rng = np.random.default_rng(1)
    shape = (200, 200)
    hi = texture(rng, shape)
    M = rotation(ROTATION)
    t = np.array([100.0, 100.0]) - M @ [100.0, 100.0] + [0.4, -0.3]
    im1 = render(hi, np.eye(2), np.zeros(2), shape) + rng.normal(0, NOISE, shape)
    im2 = render(hi, M, t, shape) + rng.normal(0, NOISE, shape)
    x1 = rng.uniform(50, 150, (150, 2))
    theta1 = rng.uniform(-np.pi, np.pi, len(x1))
    return im1, im2, M, t, x1, theta1


def descriptors(image, xy, theta):
    return normalize_patches(*extract_patches(image, xy, theta))


# --------------------------------------------------------------------------- patches


def test_axis_aligned_patches_are_image_slices_and_validity_is_exact():
    rng = np.random.default_rng(0)
    img = rng.random((40, 50))
    xy = np.array([[10.0, 12.0], [7.0, 7.0], [42.0, 32.0], [6.0, 20.0], [43.0, 20.0], [20.0, 33.0]])
    patches, valid = extract_patches(img, xy, size=15)
    assert valid.tolist() == [True, True, True, False, False, False]
    for k in range(3):
        x, y = xy[k].astype(int)
        np.testing.assert_allclose(patches[k], img[y - 7:y + 8, x - 7:x + 8], atol=1e-12)
    # frame turned by 90 degrees: sample (u, v) is at x + (-v, u), so turned[v, u] = patch[u, -v]
    turned, _ = extract_patches(img, xy[:1], np.array([np.pi / 2]), size=15)
    np.testing.assert_allclose(turned[0], patches[0].T[::-1, :], atol=1e-5)
    # scale 2 takes every other pixel
    wide, ok = extract_patches(img, np.array([[25.0, 20.0]]), size=9, scale=2.0)
    assert ok[0]
    np.testing.assert_allclose(wide[0], img[12:29:2, 17:34:2], atol=1e-12)


def test_normalized_patches_are_zero_mean_unit_norm():
    rng = np.random.default_rng(2)
    p = rng.random((5, 7, 7))
    p[3] = 0.4  # constant: no correlation possible
    d, ok = normalize_patches(p, np.array([True, True, False, True, True]))
    assert ok.tolist() == [True, True, False, False, True]
    np.testing.assert_allclose(d[ok].mean(axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(d[ok], axis=1), 1.0)
    assert not d[~ok].any()
    a, b = p[0].ravel(), p[1].ravel()
    assert d[0] @ d[1] == pytest.approx(np.corrcoef(a, b)[0, 1])


def test_rotated_patches_correlate_when_the_orientation_is_supplied(rotated_pair):
    im1, im2, M, t, x1, theta1 = rotated_pair
    x2 = x1 @ M.T + t
    d1, ok1 = descriptors(im1, x1, theta1)
    d2, ok2 = descriptors(im2, x2, theta1 + ROTATION)
    assert ok1.all() and ok2.all()
    ccc = np.einsum("nk,nk->n", d1, d2)
    assert ccc.min() > 0.9 and ccc.max() <= 1.0
    # the same points without orientation normalization do not correlate
    e1, _ = descriptors(im1, x1, None)
    e2, _ = descriptors(im2, x2, None)
    assert np.median(np.einsum("nk,nk->n", e1, e2)) < 0.5


def test_all_against_all_finds_the_rotated_correspondences(rotated_pair):
    im1, im2, M, t, x1, theta1 = rotated_pair
    x2 = x1 @ M.T + t
    perm = np.random.default_rng(3).permutation(len(x1))
    theta2 = theta1 + ROTATION + np.pi * (np.arange(len(x1)) % 2)  # half of them a half turn off (modulo pi)
    d1, ok1 = descriptors(im1, x1, theta1)
    d2, ok2 = descriptors(im2, x2[perm], theta2[perm])
    m = match_all(d1, d2, ok1, ok2)
    assert len(m.i1) >= 0.97 * len(x1)
    assert (perm[m.i2] == m.i1).all()
    assert (m.flipped == (m.i1 % 2 == 1)).all()
    assert (m.ccc > 0.9).all()
    without = match_all(d1, d2, ok1, ok2, half_turn=False)  # the half-turned ones are lost
    right = perm[without.i2] == without.i1
    assert (without.i1[right] % 2 == 0).all() and right.sum() >= 0.45 * len(x1)
    # the patch frames give the affine start for LSM, which then recovers the sub-pixel position
    A0 = initial_affine(theta1[m.i1], theta2[perm][m.i2], m.flipped)
    np.testing.assert_allclose(A0, np.broadcast_to(M, A0.shape), atol=1e-12)
    res = least_squares_match(im1, im2, x1[m.i1], np.rint(x2[perm][m.i2]), A0)
    assert res.success.mean() > 0.95
    assert np.abs(res.x2 - x2[m.i1])[res.success].max() < 0.1


# --------------------------------------------------------------------------- selection


def synthetic_descriptors(rng: np.random.Generator, n1: int = 60, n2: int = 70, common: int = 45, length: int = 49):
    """Descriptors of two sets, ``common`` of them noisy copies (permuted), the rest unrelated."""
    d1 = rng.standard_normal((n1, length))
    d2 = rng.standard_normal((n2, length))
    perm = rng.permutation(n2)[:common]
    d2[perm] = d1[:common] + rng.uniform(0.2, 1.5, (common, 1)) * rng.standard_normal((common, length))
    flat = lambda d: normalize_patches(d.reshape(len(d), 7, 7))[0]  # noqa: E731
    return flat(d1), flat(d2), perm


def reference_matches(C: np.ndarray, min_ccc: float, ratio: float | None) -> set[tuple[int, int]]:
    """Mutual best matches of a dense score matrix (-inf = not a candidate), by loops."""
    out = set()
    for i in range(C.shape[0]):
        if not np.isfinite(C[i]).any():
            continue
        j = int(np.argmax(C[i]))
        if int(np.argmax(C[:, j])) != i or C[i, j] < min_ccc:
            continue
        if ratio is not None:
            row, col = np.sort(C[i])[::-1], np.sort(C[:, j])[::-1]
            second_r = row[1] if len(row) > 1 else -np.inf
            second_c = col[1] if len(col) > 1 else -np.inf
            if not (np.sqrt(2 * (1 - C[i, j])) < ratio * np.sqrt(2 * (1 - second_r))
                    and np.sqrt(2 * (1 - C[i, j])) < ratio * np.sqrt(2 * (1 - second_c))):
                continue
        out.add((i, j))
    return out


def score_matrix(d1, d2, half_turn: bool, ok1=None, ok2=None, mask=None) -> np.ndarray:
    C = d1 @ d2.T
    if half_turn:
        C = np.maximum(C, d1 @ d2[:, ::-1].T)
    for m, axis in ((ok1, 0), (ok2, 1)):
        if m is not None:
            if axis == 0:
                C[~m] = -np.inf
            else:
                C[:, ~m] = -np.inf
    if mask is not None:
        C[~mask] = -np.inf
    return C


def as_set(m: Matches) -> set[tuple[int, int]]:
    return set(zip(m.i1.tolist(), m.i2.tolist()))


@pytest.mark.parametrize("seed", range(6))
def test_match_all_equals_brute_force(seed):
    rng = np.random.default_rng(10 + seed)
    d1, d2, _ = synthetic_descriptors(rng)
    ok1, ok2 = rng.random(len(d1)) > 0.1, rng.random(len(d2)) > 0.1
    for half_turn in (False, True):
        for ratio in (None, 0.9):
            C = score_matrix(d1, d2, half_turn, ok1, ok2)
            expected = reference_matches(C, 0.5, ratio)
            m = match_all(d1, d2, ok1, ok2, half_turn=half_turn, ratio=ratio)
            assert as_set(m) == expected
            np.testing.assert_allclose(m.ccc, C[m.i1, m.i2])
            # tiny blocks of the correlation matrix give the same answer
            small = match_all(d1, d2, ok1, ok2, half_turn=half_turn, ratio=ratio, max_bytes=3000)
            assert as_set(small) == expected
    assert len(expected) > 10
    assert len(np.unique(m.i1)) == len(m.i1) and len(np.unique(m.i2)) == len(m.i2)


def test_a_point_matched_twice_keeps_only_the_mutual_best():
    rng = np.random.default_rng(20)
    length = 81
    target = rng.standard_normal(length)
    d2 = np.stack([target] + [rng.standard_normal(length) for _ in range(5)])
    d1 = np.stack([target + 0.2 * rng.standard_normal(length),   # best partner of target
                   target + 0.6 * rng.standard_normal(length),   # also prefers target
                   rng.standard_normal(length)])
    d1, _ = normalize_patches(d1.reshape(3, 9, 9))
    d2, _ = normalize_patches(d2.reshape(6, 9, 9))
    C = d1 @ d2.T
    assert np.argmax(C[0]) == 0 and np.argmax(C[1]) == 0 and C[1, 0] >= 0.5  # one-way matching takes both
    m = match_all(d1, d2, half_turn=False)
    assert as_set(m) == {(0, 0)}
    g = match_guided(d1, d2, np.zeros((6, 2)), predicted=np.zeros((3, 2)), radius=1.0, half_turn=False)
    assert as_set(g) == {(0, 0)}


def test_guided_search_only_considers_candidates_within_the_radius():
    rng = np.random.default_rng(30)
    d1, d2, perm = synthetic_descriptors(rng)
    xy2 = rng.uniform(0, 200, (len(d2), 2))
    predicted = rng.uniform(0, 200, (len(d1), 2))
    predicted[:45] = xy2[perm] + rng.normal(0, 3, (45, 2))  # the true partners are near the prediction
    far = xy2[perm[0]] + [60.0, 0.0]
    predicted[0] = far  # the true partner of point 0 is now outside its search radius
    radius = 25.0
    mask = np.linalg.norm(predicted[:, None] - xy2[None], axis=2) <= radius
    for ratio in (None, 0.9):
        m = match_guided(d1, d2, xy2, predicted=predicted, radius=radius, ratio=ratio)
        assert as_set(m) == reference_matches(score_matrix(d1, d2, True, mask=mask), 0.5, ratio)
        assert (np.linalg.norm(xy2[m.i2] - predicted[m.i1], axis=1) <= radius).all()
    assert (0, perm[0]) not in as_set(m)
    assert (0, perm[0]) in as_set(match_all(d1, d2))
    assert len(m.i1) >= 30


def test_guided_search_along_epipolar_lines():
    rng = np.random.default_rng(40)
    d1, d2, perm = synthetic_descriptors(rng)
    xy2 = rng.uniform(0, 200, (len(d2), 2))
    normal = rng.standard_normal((len(d1), 2))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    through = rng.uniform(0, 200, (len(d1), 2))
    through[:45] = xy2[perm] + rng.normal(0, 1, (45, 2))
    lines = np.concatenate([normal, -np.einsum("nk,nk->n", normal, through)[:, None]], axis=1) * 3.0  # not unit
    band = 4.0
    dist = np.abs(normal @ xy2.T - np.einsum("nk,nk->n", normal, through)[:, None])
    m = match_guided(d1, d2, xy2, lines=lines, band=band)
    assert as_set(m) == reference_matches(score_matrix(d1, d2, True, mask=dist <= band), 0.5, None)
    assert len(m.i1) >= 30
    predicted, radius = through, 30.0
    both = (dist <= band) & (np.linalg.norm(predicted[:, None] - xy2[None], axis=2) <= radius)
    m = match_guided(d1, d2, xy2, predicted=predicted, radius=radius, lines=lines, band=band, max_bytes=5000)
    assert as_set(m) == reference_matches(score_matrix(d1, d2, True, mask=both), 0.5, None)


def test_empty_inputs_and_argument_checks():
    d = normalize_patches(np.random.default_rng(50).random((4, 5, 5)))[0]
    assert len(match_all(d, d[:0]).i1) == 0
    assert len(match_guided(d[:0], d, np.zeros((4, 2)), predicted=np.zeros((0, 2)), radius=2.0).i1) == 0
    with pytest.raises(ValueError, match="size"):
        extract_patches(np.zeros((20, 20)), np.zeros((1, 2)), size=4)
    with pytest.raises(ValueError, match="orientation"):
        extract_patches(np.zeros((20, 20)), np.zeros((2, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="lengths"):
        match_all(d, d[:, :10])
    with pytest.raises(ValueError, match="ratio"):
        match_all(d, d, ratio=1.5)
    with pytest.raises(ValueError, match="guide"):
        match_guided(d, d, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="radius"):
        match_guided(d, d, np.zeros((4, 2)), predicted=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="lines"):
        match_guided(d, d, np.zeros((4, 2)), lines=np.zeros((4, 3)), band=1.0)


# --------------------------------------------------------------------------- axis-aligned frames


def test_axis_aligned_frames_match_where_the_orientations_are_unreliable():
    """Image 2 = image 1 turned by 3 degrees; the points' orientations are noise (as for nearly round
    structure tensors): the rotation-normalized patches fail, the axis-aligned variant matches."""
    rng = np.random.default_rng(60)
    shape = (200, 200)
    hi = texture(rng, shape)
    M = rotation(np.radians(3.0))
    t = np.array([100.0, 100.0]) - M @ [100.0, 100.0] + [1.3, -0.6]
    im1 = render(hi, np.eye(2), np.zeros(2), shape) + rng.normal(0, NOISE, shape)
    im2 = render(hi, M, t, shape) + rng.normal(0, NOISE, shape)
    x1 = rng.uniform(30, 170, (120, 2))
    x2 = x1 @ M.T + t
    theta1, theta2 = rng.uniform(-np.pi, np.pi, (2, len(x1)))
    d1, ok1 = descriptors(im1, x1, theta1)
    d2, ok2 = descriptors(im2, x2, theta2)
    a1, _ = descriptors(im1, x1, None)
    a2, _ = descriptors(im2, x2, None)
    oriented = match_all(d1, d2, ok1, ok2)
    assert np.mean(oriented.i1 == oriented.i2) * len(oriented.i1) < 0.3 * len(x1)
    both = match_all(d1, d2, ok1, ok2, axis1=a1, axis2=a2)
    right = both.i1 == both.i2
    assert right.sum() >= 0.9 * len(x1) and both.axis[right].mean() > 0.9
    assert not (both.axis & both.flipped).any()
    # the same through the guided matcher, and the axis frame's LSM start is the identity
    guided = match_guided(d1, d2, x2, predicted=x2 + 2.0, radius=15.0, valid1=ok1, valid2=ok2, axis1=a1, axis2=a2)
    assert (guided.i1 == guided.i2).sum() >= 0.9 * len(x1)
    A0 = initial_affine(theta1[both.i1], theta2[both.i2], both.flipped, axis=both.axis)
    np.testing.assert_allclose(A0[both.axis], np.broadcast_to(np.eye(2), A0[both.axis].shape))
    res = least_squares_match(im1, im2, x1[both.i1[right]], np.rint(x2[both.i2[right]]), A0[right])
    assert res.success.mean() > 0.95 and np.abs(res.x2 - x2[both.i1[right]])[res.success].max() < 0.1
    with pytest.raises(ValueError, match="axis1, axis2"):
        match_all(d1, d2, axis1=a1)


def test_guided_search_with_a_radius_per_point():
    rng = np.random.default_rng(31)
    d1, d2, perm = synthetic_descriptors(rng)
    xy2 = rng.uniform(0, 200, (len(d2), 2))
    predicted = rng.uniform(0, 200, (len(d1), 2))
    predicted[:45] = xy2[perm] + rng.normal(0, 3, (45, 2))
    radius = rng.uniform(5.0, 40.0, len(d1))
    mask = np.linalg.norm(predicted[:, None] - xy2[None], axis=2) <= radius[:, None]
    m = match_guided(d1, d2, xy2, predicted=predicted, radius=radius)
    assert as_set(m) == reference_matches(score_matrix(d1, d2, True, mask=mask), 0.5, None)
    assert (np.linalg.norm(xy2[m.i2] - predicted[m.i1], axis=1) <= radius[m.i1]).all() and len(m.i1) >= 30
    with pytest.raises(ValueError, match="radius"):
        match_guided(d1, d2, xy2, predicted=predicted, radius=radius[:5])


# --------------------------------------------------------------------------- search at positions


@pytest.fixture(scope="module")
def foreshortened_pair():
    """Image 2 = image 1 compressed to 0.6 along a direction at 20 degrees and sheared (as a slanted
    plane under a wide baseline), shifted by a sub-pixel amount."""
    rng = np.random.default_rng(70)
    shape = (220, 220)
    hi = texture(rng, shape)
    R = rotation(np.radians(20.0))
    M = R @ np.diag([0.6, 1.0]) @ R.T @ np.array([[1.0, 0.15], [0.0, 1.0]])
    t = np.array([110.0, 110.0]) - M @ [110.0, 110.0] + [0.3, 0.45]
    im1 = render(hi, np.eye(2), np.zeros(2), shape) + rng.normal(0, NOISE, shape)
    im2 = render(hi, M, t, shape) + rng.normal(0, NOISE, shape)
    x1 = rng.uniform(60, 160, (100, 2))
    return im1, im2, M, t, x1


def test_search_at_positions_finds_the_foreshortened_partner(foreshortened_pair):
    im1, im2, M, t, x1 = foreshortened_pair
    x2 = x1 @ M.T + t
    size = 15
    d1, ok1 = descriptors(im1, x1, None)
    # candidates: every pixel of a 41-pixel segment through the true position (on a line of direction
    # (cos 30, sin 30)), none of them exactly on it
    direction = np.array([np.cos(np.radians(30.0)), np.sin(np.radians(30.0))])
    steps = np.arange(-20, 21) + 0.3
    owner = np.repeat(np.arange(len(x1)), len(steps))
    positions = (x2[:, None, :] + steps[None, :, None] * direction).reshape(-1, 2)
    A = np.broadcast_to(M, (len(x1), 2, 2))
    found = match_positions(d1, im2, owner, positions, A, size=size, valid1=ok1)
    assert found.found.all() and np.median(found.ccc) > 0.9
    err = np.linalg.norm(found.xy2 - x2, axis=1)
    np.testing.assert_allclose(err, 0.3, atol=1e-9)  # the candidate next to the truth, every time
    # it is the brute-force best: the patch of image 2 sampled through A, correlated with the template
    k = 7
    own = owner == k
    patches = np.stack([cv2.remap(im2.astype(np.float32), *(q[:, None] + A[k] @ offsets(size)).astype(np.float32),
                                  cv2.INTER_LINEAR).ravel() for q in positions[own]])
    dd, _ = normalize_patches(patches.reshape(-1, size, size))
    assert found.ccc[k] == pytest.approx((dd @ d1[k]).max(), abs=1e-5)
    # without the affine map the foreshortened patches correlate worse and are often missed
    plain = match_positions(d1, im2, owner, positions, size=size, valid1=ok1)
    assert np.median(plain.ccc) < np.median(found.ccc) - 0.1
    assert (np.linalg.norm(plain.xy2 - x2, axis=1) < 1.0).mean() < (err < 1.0).mean()
    # LSM from the found position and A converges to the truth
    res = least_squares_match(im1, im2, x1, found.xy2, A)
    lsm_err = np.linalg.norm(res.x2 - x2, axis=1)[res.success]
    assert res.success.mean() > 0.95 and np.median(lsm_err) < 0.02 and lsm_err.max() < 0.1


def offsets(size: int) -> np.ndarray:
    """(2, size*size) patch offsets (u, v) in the row-major order of :func:`extract_patches`."""
    r = size // 2
    uu, vv = np.meshgrid(np.arange(-r, r + 1.0), np.arange(-r, r + 1.0))
    return np.stack([uu.ravel(), vv.ravel()])


def test_search_at_positions_edge_cases():
    rng = np.random.default_rng(80)
    img = texture(rng, (60, 60))
    d1, ok1 = descriptors(img, np.array([[30.0, 30.0], [20.0, 25.0]]), None)
    # a position whose patch leaves the image is not used; a point without usable positions is not found
    r = match_positions(d1, img, np.array([0, 0, 1]), np.array([[30.0, 30.0], [2.0, 30.0], [58.0, 2.0]]), size=15)
    assert r.found.tolist() == [True, False] and r.ccc[0] == pytest.approx(1.0, abs=1e-5) and r.ccc[1] == -np.inf
    np.testing.assert_allclose(r.xy2[0], [30.0, 30.0])
    # a larger affine map needs more room: the same position is outside with A = 2 I
    far = match_positions(d1, img, np.array([0]), np.array([[12.0, 30.0]]), np.broadcast_to(2 * np.eye(2), (2, 2, 2)),
                          size=15)
    assert not far.found.any()
    empty = match_positions(d1, img, np.zeros(0, int), np.zeros((0, 2)), size=15)
    assert not empty.found.any()
    with pytest.raises(ValueError, match="owner"):
        match_positions(d1, img, np.array([2]), np.zeros((1, 2)), size=15)
    with pytest.raises(ValueError, match="desc1"):
        match_positions(d1, img, np.array([0]), np.zeros((1, 2)), size=11)
    with pytest.raises(ValueError, match="affine"):
        match_positions(d1, img, np.array([0]), np.zeros((1, 2)), np.eye(2), size=15)
