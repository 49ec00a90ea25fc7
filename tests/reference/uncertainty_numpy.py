"""The cv2-filtered spatial meat the compiled kernel replaced (flowmotion.core.uncertainty at
commit a2a04df), the reference of tests/test_kernels.py."""

import numpy as np


def spatial_meat(scores: np.ndarray, pixels: np.ndarray, correlation_px: float, cell_px: float = 8.0) -> np.ndarray:
    """The kernel-weighted outer products ``sum_ij K(|p_i - p_j|) s_i s_j^T``.

    Parameters
    ----------
    scores : ndarray (N, k)
        Per-sample score vectors ``s_i``.
    pixels : ndarray (N, 2)
        The samples' image positions (pixels).
    correlation_px : float
        Kernel standard deviation ``h`` (pixels); 0 gives ``sum_i s_i s_i^T``.
    cell_px : float
        Grid cell of the sum (pixels).

    Returns
    -------
    ndarray (k, k)
        Symmetric; positive semi-definite up to the grid's rounding (the Gaussian kernel is
        positive definite).

    Examples
    --------
    >>> s = np.array([[1.0], [1.0]]); p = np.array([[0.0, 0.0], [1000.0, 0.0]])
    >>> float(spatial_meat(s, p, 10.0)[0, 0])  # far apart: independent
    2.0
    >>> float(spatial_meat(s, np.zeros((2, 2)), 10.0)[0, 0])  # together: one sample, counted twice
    4.0
    """
    scores = np.asarray(scores, dtype=float)
    pixels = np.asarray(pixels, dtype=float)
    if scores.ndim != 2 or pixels.shape != (len(scores), 2):
        raise ValueError(f"scores (N, k) and pixels (N, 2) expected, got {scores.shape} and {pixels.shape}")
    if correlation_px <= 0 or len(scores) == 0:
        return scores.T @ scores
    import cv2

    cells = np.floor((pixels - pixels.min(axis=0)) / cell_px).astype(np.int64)
    nx, ny = cells.max(axis=0) + 1
    flat = cells[:, 1] * nx + cells[:, 0]
    k = scores.shape[1]
    grid = np.stack([np.bincount(flat, weights=scores[:, j], minlength=nx * ny) for j in range(k)], axis=1)
    grid = grid.reshape(ny, nx, k)
    s = correlation_px / cell_px
    radius = int(np.ceil(3.0 * s))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / s) ** 2)
    blurred = cv2.sepFilter2D(grid, cv2.CV_64F, kernel, kernel, borderType=cv2.BORDER_CONSTANT).reshape(grid.shape)
    meat = np.einsum("yxk,yxl->kl", grid, blurred)
    return 0.5 * (meat + meat.T)
