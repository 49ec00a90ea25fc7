"""The sampler's numpy code before the compiled kernels (flowmotion.samples.Sampler,
commit dfbeb2b), kept verbatim as the reference of kernels.node_gradients and
kernels.dense_candidates."""

import numpy as np


def node_gradients(image, xi, yi):
    img = image.astype(np.float32)
    h, w = img.shape
    x0, x1 = np.clip(xi - 1, 0, w - 1), np.clip(xi + 1, 0, w - 1)
    y0, y1 = np.clip(yi - 1, 0, h - 1), np.clip(yi + 1, 0, h - 1)
    gx = (img[y0, x1] - img[y0, x0]) + 2 * (img[yi, x1] - img[yi, x0]) + (img[y1, x1] - img[y1, x0])
    gy = (img[y1, x0] - img[y0, x0]) + 2 * (img[y1, xi] - img[y0, xi]) + (img[y1, x1] - img[y0, x1])
    return np.hypot(gx, gy)


def dense_candidates(field, grid_x, grid_y, texture, valid):
    grid = np.column_stack([grid_x, grid_y]).astype(np.float64)
    h, w = field.shape[:2]
    f = field[grid_y, grid_x].astype(np.float64)
    end = grid + f
    ok = np.all(np.isfinite(f), axis=1) & (end[:, 0] >= 0) & (end[:, 0] <= w - 1) \
        & (end[:, 1] >= 0) & (end[:, 1] <= h - 1)
    if valid is not None:
        ok &= valid[np.clip(np.rint(end[:, 1]).astype(int), 0, h - 1),
                    np.clip(np.rint(end[:, 0]).astype(int), 0, w - 1)]
    ok &= texture
    idx = np.flatnonzero(ok)
    return idx, end[idx]
