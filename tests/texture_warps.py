"""Test images with exact geometry for the matching tests: supersampled noise textures and their
affine warps (shared by test_correlation, test_lsm and test_tracking)."""

from __future__ import annotations

import cv2
import numpy as np
import scipy.ndimage as ndi

#: The textures are drawn on a grid SUPER times finer than the output pixels.
SUPER = 4


def noise_texture(rng: np.random.Generator, shape: tuple[int, int], components, normalize_components: bool = False
                  ) -> np.ndarray:
    """Supersampled (SUPER*H, SUPER*W) texture with grey about 0.5 +- 0.13.

    ``components`` are ``(sigma, amplitude)`` pairs: Gaussian-smoothed white noise, sigma in output
    pixels; with ``normalize_components`` each is scaled to unit standard deviation first.
    """
    hs, ws = shape[0] * SUPER, shape[1] * SUPER
    out = np.zeros((hs, ws))
    for s, a in components:
        n = cv2.GaussianBlur(rng.standard_normal((hs, ws)), (0, 0), s * SUPER)
        out += a * (n / n.std() if normalize_components else n)
    return 0.5 + 0.13 * (out - out.mean()) / out.std()


def render(hi: np.ndarray, M: np.ndarray, t: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) image showing the texture ``hi`` mapped by ``x2 = M x1 + t`` (spline warp, box-averaged pixels)."""
    Mi = np.linalg.inv(M)
    T = SUPER * np.asarray(t) + 1.5 - 1.5 * M @ np.ones(2)  # the same map on the supersampled grid
    swap = np.array([[0, 1], [1, 0]])  # scipy works in (row, col)
    warped = ndi.affine_transform(hi, swap @ Mi @ swap, offset=swap @ (-Mi @ T),
                                  output_shape=(shape[0] * SUPER, shape[1] * SUPER), order=3, mode="mirror")
    return cv2.resize(warped, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
