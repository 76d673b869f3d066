"""The stereo DEM's height-error model, shared by the server (which adds it to the orbital DEM)
and the navigation (which draws it again to learn how far that error moves a Lidar-to-DEM fix).

The error is a stationary Gaussian field: white noise smoothed by a Gaussian kernel of
``rho = kernel_cells`` cells, so its covariance is ``sigma^2 exp(-r^2 / (4 rho^2))`` and the
prior-map reply advertises ``dem_error_correlation_m = 2 rho spacing``.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import convolve1d


def correlated_error(rng: np.random.Generator, shape: tuple[int, int], sigma: float,
                     kernel_cells: float) -> np.ndarray:
    """Stationary Gaussian field of standard deviation sigma, covariance sigma^2 exp(-r^2 / (4 rho^2)).

    White noise convolved (separably) with a Gaussian kernel of rho = kernel_cells,
    divided by the kernel's L2 norm. Drawn on a grid padded by the kernel radius
    and cropped, so the cyclic convolution never wraps into the result.
    """
    if not (math.isfinite(kernel_cells) and kernel_cells > 0):
        raise ValueError(f"correlated_error: kernel_cells must be finite and > 0, got {kernel_cells!r}")
    r = int(math.ceil(4.0 * kernel_cells))
    x = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / kernel_cells) ** 2)
    g /= math.sqrt(float(np.sum(g * g)))          # 1-D unit L2 norm: the 2-D outer product has it too
    white = rng.standard_normal((shape[0] + 2 * r, shape[1] + 2 * r))
    f = convolve1d(convolve1d(white, g, axis=0, mode="wrap"), g, axis=1, mode="wrap")
    return sigma * f[r:r + shape[0], r:r + shape[1]]
