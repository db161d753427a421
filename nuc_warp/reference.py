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


def local_variance(y, radius=1, cross=False):
    """The variance of ``y`` (B, H, W) over each pixel's window plus its
    centre (the adaptive LMS step's), clamped at 0."""
    sy, n = window_sum(y, radius, cross)
    syy, _ = window_sum(y * y, radius, cross)
    if cross:
        sy, syy, n = sy + y, syy + y * y, n + 1
    mean = sy / n
    return np.maximum(syy / n - mean * mean, 0.0)


def lms_step(y, gain, offset, step, radius=1, cross=False, adaptive=False, adaptive_scale=1.0, gate=0.0, last=None):
    """One LMS step (kernels/lms.py). Returns (gain', offset', corrected), and
    last' too when ``last`` is given.

    ``adaptive``: eta / (1 + var / adaptive_scale^2), var the raw frame's
    variance over the window plus the centre. ``gate`` > 0 with ``last`` (the
    raw frame at each pixel's last update): gated LMS, the update only where
    ``|y - last| > gate``, which then sets ``last = y``.
    """
    x = gain * y + offset
    total, count = window_sum(x, radius, cross)
    err = x - total / count
    eta = np.full_like(y, step)
    if adaptive:
        inv_var = np.float32(1.0 / (adaptive_scale * adaptive_scale))
        eta = step / (1.0 + local_variance(y, radius, cross) * inv_var)
    if last is None:
        return gain - eta * err * y, offset - eta * err, x
    open_ = np.abs(y - last) > np.asarray(gate, y.dtype) if gate > 0 else np.ones(y.shape, bool)
    eta = np.where(open_, eta, 0).astype(y.dtype)
    last = np.where(open_, y, last) if gate > 0 else last
    return gain - eta * err * y, offset - eta * err, x, last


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


def lowpass(image, taps):
    """Separable filter of ``image`` (B, H, W) with 1D ``taps``, weights
    renormalised over the taps inside the image (kernels/filters.py)."""
    r = len(taps) // 2

    def along(a, axis):
        n = a.shape[axis]
        out = np.zeros_like(a)
        norm = np.zeros(n, dtype=a.dtype)
        for t in range(-r, r + 1):
            lo, hi = max(0, -t), min(n, n - t)
            src = [slice(None)] * 3
            dst = [slice(None)] * 3
            src[axis], dst[axis] = slice(lo + t, hi + t), slice(lo, hi)
            out[tuple(dst)] += taps[t + r] * a[tuple(src)]
            norm[lo:hi] += taps[t + r]
        shape = [1, 1, 1]
        shape[axis] = n
        return out / norm.reshape(shape)

    return along(along(image, 2), 1)


def rls_step(y, state, taps, forgetting, p_min, p_max, prior=0.0):
    """One RLS step (kernels/rls.py). ``state`` = (g, o, p11, p12, p22),
    returned updated, with the corrected frame: (state', x). ``prior``:
    c = (1 - lambda) * mu of the stabilised forgetting (0: plain forgetting)."""
    g, o, p11, p12, p22 = state
    x = g * y + o
    d = lowpass(x, taps)
    q1 = p11 * y + p12
    q2 = p12 * y + p22
    den = np.maximum(forgetting + y * q1 + q2, 1e-12)
    e = d - x
    g = g + q1 / den * e
    o = o + q2 / den * e
    n11 = (p11 - q1 * q1 / den) / forgetting
    n12 = (p12 - q1 * q2 / den) / forgetting
    n22 = (p22 - q2 * q2 / den) / forgetting
    c = np.asarray(prior, dtype=y.dtype)
    cdet = c * np.maximum(n11 * n22 - n12 * n12, 0)  # P <- (P^-1 + c I)^-1, closed form
    s = 1 + c * (n11 + n22) + c * cdet
    n11, n12, n22 = (n11 + cdet) / s, n12 / s, (n22 + cdet) / s
    dg, do = c * (1 - g), c * (0 - o)  # theta <- theta + c P (theta0 - theta)
    g, o = g + n11 * dg + n12 * do, o + n12 * dg + n22 * do
    n11 = np.clip(n11, p_min, p_max)
    n22 = np.clip(n22, p_min, p_max)
    bound = np.sqrt(n11 * n22) * 0.999999
    n12 = np.clip(n12, -bound, bound)
    return (g, o, n11, n12, n22), x


def block_estimate(frames, t_min, t_max, noise_var=0.0):
    """(a, b, valid) of the statistical algorithm from one block (L, ...) in
    float64: unbiased variance, a = sqrt(12 max(s^2 - sigma_v^2, 0))/(Tmax - Tmin)."""
    f = np.asarray(frames, dtype=np.float64)
    mean = f.mean(axis=0)
    var = f.var(axis=0, ddof=1)
    a = np.sqrt(12.0 * np.maximum(var - noise_var, 0.0)) / (t_max - t_min)
    return a, mean - a * 0.5 * (t_min + t_max), var > noise_var


def estimate_range(frames, noise_var=0.0):
    """(t_min, t_max) float64 (B,) of each image from its first block
    (L, B, H, W), the statistical method's rule, in float64: over the pixels
    whose unbiased variance exceeds sigma_v^2, the centre is the mean of their
    block means and the width sqrt(12 median(s^2 - sigma_v^2))."""
    f = np.asarray(frames, dtype=np.float64)
    f = f.reshape(f.shape[0], f.shape[1], -1)
    signal = f.var(axis=0, ddof=1) - noise_var
    mean = f.mean(axis=0)
    t_min, t_max = [], []
    for s, m in zip(signal, mean):
        live = s > 0
        width, centre = np.sqrt(12.0 * np.median(s[live])), m[live].mean()
        t_min.append(centre - 0.5 * width)
        t_max.append(centre + 0.5 * width)
    return np.array(t_min), np.array(t_max)


def mean_constraint(gain, offset):
    """The mean constraint (kernels/constraint.py) of (B, H, W) float32 g, o:
    per image g + (1 - m) and o - c with m, c the float64 means of g and o.
    Returns (g', o')."""
    g = np.array(gain, dtype=np.float32)
    o = np.array(offset, dtype=np.float32)
    for n in range(g.shape[0]):
        g[n] += np.float32(1.0 - g[n].astype(np.float64).mean())
        o[n] -= np.float32(o[n].astype(np.float64).mean())
    return g, o


def block_prediction_sums(frames, gain, offset, gain_prev, offset_prev, phi, diagonal, centre, irradiance=None):
    """The per-block prediction error sums of kernels/prediction.py, directly
    from the frames: (sum e^2 generalized, diagonal, identity, sum y, sum y^2).

    frames (n, N) raw Y; gain, offset X^_k and gain_prev, offset_prev X^_{k-1}
    (N,); irradiance (n, N) the true T, or None for T = (Y - b^_k) / a^_k.
    """
    y = frames.astype(np.float64)
    a, b = gain.astype(np.float64), offset.astype(np.float64)
    t = (y - b) / a if irradiance is None else irradiance.astype(np.float64)
    x = np.stack([gain_prev, offset_prev]).astype(np.float64)
    m = np.asarray(centre, dtype=np.float64)[:, None]
    priors = [m + np.asarray(phi) @ (x - m), m + np.asarray(diagonal)[:, None] * (x - m), x]
    sse = [float(((y - p[0] * t - p[1]) ** 2).sum()) for p in priors]
    return np.array(sse + [float(y.sum()), float((y * y).sum())])


def statistical_noise_covariance(a, block, t_min, t_max, noise_var):
    """Estimation-noise covariance of the statistical method's (a^, b^) from
    one block of L frames, float64 (..., 2, 2). With s_u^2 = a^2 D^2/12,
    s^2 = s_u^2 + s_v^2, D = Tmax - Tmin, c = (Tmin + Tmax)/2:

    Var s^2 = (0.8 s_u^4 + 4 s_u^2 s_v^2 + 2 s_v^4)/L + 2 s^4/(L(L - 1)),
    Var a^ = 36 Var s^2 / (D^4 a^2)   (= (a^2/5 + 12 s_v^2/D^2 + 72 s_v^4/(a^2 D^4))/L + O(1/L^2)),
    Var b^ = s^2/L + c^2 Var a^,  Cov(a^, b^) = -c Var a^   (docs/model.md)."""
    a = np.asarray(a, dtype=np.float64)
    d, c = t_max - t_min, 0.5 * (t_min + t_max)
    su2 = a * a * d * d / 12
    var_y = su2 + noise_var
    var_s2 = (0.8 * su2**2 + 4 * su2 * noise_var + 2 * noise_var**2) / block + 2 * var_y**2 / (block * (block - 1))
    var_a = 36 * var_s2 / (d**4 * a * a)
    var_b = var_y / block + c * c * var_a
    out = np.empty(a.shape + (2, 2))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = var_a, -c * var_a, -c * var_a, var_b
    return out


def kalman_observation_noise(a, block, t_min, t_max, noise_var):
    """R = diag(R11, R22) of the Kalman filter's observation
    z = [sqrt(s^2 - s_v^2)/s_T, ybar] (docs/kalman.md), float64 (..., 2):
    with s_T^2 = (Tmax - Tmin)^2/12 and s^2 the unbiased block variance,
    R11 = Var s^2 / (4 a^2 s_T^4) (delta method; Var s^2 as in
    ``statistical_noise_covariance``, its 1/L term gives
    a^2/(5L) + s_v^2/(L s_T^2) + s_v^4/(2 L a^2 s_T^4)), R22 = (a^2 s_T^2 + s_v^2)/L."""
    a = np.asarray(a, dtype=np.float64)
    st2 = (t_max - t_min) ** 2 / 12.0
    su2 = a * a * st2
    var_y = su2 + noise_var
    var_s2 = (0.8 * su2**2 + 4 * su2 * noise_var + 2 * noise_var**2) / block + 2 * var_y**2 / (block * (block - 1))
    return np.stack([var_s2 / (4 * a * a * st2 * st2), var_y / block], axis=-1)


def kalman_block(x, p, mean, m2, count, phi, q, m, t_min, t_max, noise_var, min_gain=1e-3):
    """One block of the Kalman filter, float64 NumPy (kernels/kalman.py does the same).

    Args:
        x: (N, 2) filtered [a, b] of the previous block; p: (N, 2, 2) its covariance.
        mean, m2: (N,) the block's mean of y and sum of squared deviations (count frames).
        phi (2, 2), q (2, 2), m (2,): the model X_k - m = phi (X_{k-1} - m) + w, Cov w = q.

    Returns:
        (x, p, invalid): the update; invalid pixels (s^2 - s_v^2 <= 0 or the
        observed gain <= min_gain) keep the prediction.
    """
    phi, q, m = (np.asarray(v, dtype=np.float64) for v in (phi, q, m))
    xp = m + (x - m) @ phi.T
    pp = phi @ p @ phi.T + q
    st = (t_max - t_min) / np.sqrt(12.0)
    tbar = 0.5 * (t_min + t_max)
    signal = m2 / (count - 1.0) - noise_var
    z1 = np.sqrt(np.maximum(signal, 0.0)) / st
    valid = (signal > 0) & (z1 > min_gain)
    z = np.stack([z1, mean], axis=-1)
    h = np.array([[1.0, 0.0], [tbar, 1.0]])
    r = kalman_observation_noise(np.maximum(xp[:, 0], min_gain), count, t_min, t_max, noise_var)
    s = h @ pp @ h.T
    s[:, 0, 0] += r[:, 0]
    s[:, 1, 1] += r[:, 1]
    k = pp @ h.T @ np.linalg.inv(s)
    innov = z - xp @ h.T
    xu = xp + np.einsum("nij,nj->ni", k, innov)
    ikh = np.eye(2) - k @ h
    rk = k * r[:, None, :]  # K R
    pu = ikh @ pp @ np.swapaxes(ikh, 1, 2) + rk @ np.swapaxes(k, 1, 2)
    pu = 0.5 * (pu + np.swapaxes(pu, 1, 2))
    x_out = np.where(valid[:, None], xu, xp)
    p_out = np.where(valid[:, None, None], pu, pp)
    return x_out, p_out, ~valid


def kalman_filter(frames, block, phi, q, m, t_min, t_max, noise_var, p0=None, min_gain=1e-3):
    """The whole filter over frames (T, N) in float64: the estimate after each
    block, (K, N, 2), starting from x = m and P = p0 (default: the stationary
    covariance of the model)."""
    frames = np.asarray(frames, dtype=np.float64)
    n = frames.shape[1]
    x = np.tile(np.asarray(m, dtype=np.float64), (n, 1))
    p0 = stationary_model_covariance(phi, q) if p0 is None else np.asarray(p0, dtype=np.float64)
    p = np.tile(p0, (n, 1, 1))
    out = []
    for k0 in range(0, frames.shape[0] - 1, block):
        y = frames[k0:k0 + block]
        if y.shape[0] < 2:
            break
        mu = y.mean(axis=0)
        x, p, _ = kalman_block(x, p, mu, ((y - mu) ** 2).sum(axis=0), float(y.shape[0]), phi, q, m, t_min, t_max,
                               noise_var, min_gain)
        out.append(x.copy())
    return np.array(out)


def stationary_model_covariance(phi, q):
    """Sigma = phi Sigma phi' + q (spectral radius of phi < 1)."""
    phi, q = np.asarray(phi, dtype=np.float64), np.asarray(q, dtype=np.float64)
    sigma = np.linalg.solve(np.eye(4) - np.kron(phi, phi), q.ravel()).reshape(2, 2)
    return 0.5 * (sigma + sigma.T)
