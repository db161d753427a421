"""NumPy implementations of the kernels' updates.

They define what the Warp kernels compute (tests compare against them) and are
the baseline the benchmarks report ratios to. Arrays are (B, H, W) float32.
"""

from __future__ import annotations

import numpy as np


def window_sum(image: np.ndarray, radius: int, cross: bool = False) -> tuple:
    """Sum of ``image`` (B, H, W) over each pixel's window, and the number of
    window pixels inside the image. Box: (2r+1)^2 including the centre;
    cross: the row and column through the centre, centre excluded."""
    b, h, w = image.shape
    padded = np.pad(image, ((0, 0), (radius, radius), (radius, radius)))
    inside = np.pad(np.ones((1, h, w), dtype=image.dtype), ((0, 0), (radius, radius), (radius, radius)))
    total = np.zeros_like(image)
    count = np.zeros((1, h, w), dtype=image.dtype)
    for di in range(-radius, radius + 1):
        for dj in range(-radius, radius + 1):
            if cross and (di == 0) == (dj == 0):
                continue
            sl = (slice(None), slice(radius + di, radius + di + h), slice(radius + dj, radius + dj + w))
            total += padded[sl]
            count += inside[sl]
    return total, count


def box_sum(image: np.ndarray, radius: int) -> tuple:
    """Separable box sum of ``image`` (B, H, W) over (2r+1)^2 windows clipped to
    the image, and the count of pixels inside (cumulative sums)."""
    def along(a, axis):
        n = a.shape[axis]
        c = np.cumsum(a, axis=axis, dtype=np.float64)
        c = np.concatenate([np.zeros_like(np.take(c, [0], axis=axis)), c], axis=axis)
        hi = np.minimum(np.arange(n) + radius + 1, n)
        lo = np.maximum(np.arange(n) - radius, 0)
        return np.take(c, hi, axis=axis) - np.take(c, lo, axis=axis)

    total = along(along(image, 2), 1)
    h, w = image.shape[1:]
    ones = np.ones((1, h, w))
    count = along(along(ones, 2), 1)
    return total.astype(image.dtype), count.astype(image.dtype)


def lms_step(y, gain, offset, step, radius=1, cross=False, adaptive=False):
    """One LMS step (kernels/lms.py). Returns (gain', offset', corrected)."""
    x = gain * y + offset
    total, count = window_sum(x, radius, cross)
    err = x - total / count
    eta = step
    if adaptive:
        sy, n = window_sum(y, radius, cross)
        syy, _ = window_sum(y * y, radius, cross)
        if cross:
            sy, syy, n = sy + y, syy + y * y, n + 1
        mean = sy / n
        eta = step / (1.0 + np.maximum(syy / n - mean * mean, 0.0))
    return gain - eta * err * y, offset - eta * err, x


def lms_step_fast(y, gain, offset, step):
    """The 3x3-box LMS step written for NumPy speed (one padded copy,
    separable in-place sums): the benchmark baseline."""
    x = gain * y
    x += offset
    padded = np.pad(x, ((0, 0), (1, 1), (1, 1)))
    rows = padded[:, :, :-2] + padded[:, :, 1:-1]
    rows += padded[:, :, 2:]
    total = rows[:, :-2] + rows[:, 1:-1]
    total += rows[:, 2:]
    h, w = x.shape[1:]
    cw = np.full(w, 3.0, dtype=x.dtype)
    cw[[0, -1]] = 2.0
    ch = np.full(h, 3.0, dtype=x.dtype)
    ch[[0, -1]] = 2.0
    total *= 1.0 / (ch[:, None] * cw[None, :])
    step_err = x - total
    step_err *= step
    new_gain = step_err * y
    np.subtract(gain, new_gain, out=new_gain)
    return new_gain, offset - step_err, x
