"""Streaming correlations of the detector-parameter history X(k) = [a, b]
(seed paper, eqs. 12/13), per pixel, in O(pixels) memory.

Each pixel keeps float64 moments of Z(k) = X(k) - X(0), the history shifted
by its first sample (so the sums stay small and cancellation-free over 1e5
steps): n, S = sum_k Z(k), S0 = sum_k Z(k) Z(k)', S1 = sum_{k<n-1} Z(k) Z(k+1)',
and the last sample. For any centring vector m, with e = X(0) - m,

    R(0) = (S0 + S e' + e S' + n e e') / n
    R(1) = (S1 + (S - Z(n-1)) e' + e S' + (n - 1) e e') / (n - 1)

m = 0 gives the paper's raw correlations (each lag averaged over its n or
n - 1 terms); m = the pixel's mean or the population mean gives the centred
(Yule-Walker) estimates.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

CENTRE_NONE = 0
CENTRE_PIXEL = 1
CENTRE_GIVEN = 2


@wp.kernel
def accumulate_correlation(
    gain_samples: wp.array(dtype=wp.float32),
    offset_samples: wp.array(dtype=wp.float32),
    num_samples: int,
    count: int,
    shift: wp.array(dtype=wp.vec2d),
    last: wp.array(dtype=wp.vec2d),
    sum_z: wp.array(dtype=wp.vec2d),
    sum_zz: wp.array(dtype=wp.mat22d),
    sum_zz_lag: wp.array(dtype=wp.mat22d),
):
    """Add ``num_samples`` consecutive samples of X = [a, b]; launch over N pixels.

    Args:
        gain_samples, offset_samples: a and b, float32 (num_samples * N,),
            sample after sample.
        num_samples: samples in this call (>= 1).
        count: samples accumulated before this call (0 on the first).
        shift: X(0) per pixel, float64 vec2 (N,), set on the first sample.
        last: the latest sample X(n-1), float64 vec2 (N,).
        sum_z, sum_zz, sum_zz_lag: S, S0, S1 of the module docstring, float64.
    """
    p = wp.tid()
    n_pix = shift.shape[0]
    c = shift[p]
    z_prev = last[p] - c
    s = sum_z[p]
    s0 = sum_zz[p]
    s1 = sum_zz_lag[p]
    for k in range(num_samples):
        x = wp.vec2d(wp.float64(gain_samples[k * n_pix + p]), wp.float64(offset_samples[k * n_pix + p]))
        if count + k == 0:
            c = x
        z = x - c
        if count + k > 0:
            s1 = s1 + wp.outer(z_prev, z)
        s = s + z
        s0 = s0 + wp.outer(z, z)
        z_prev = z
    shift[p] = c
    last[p] = z_prev + c
    sum_z[p] = s
    sum_zz[p] = s0
    sum_zz_lag[p] = s1


@wp.kernel
def correlations_from_moments(
    count: int,
    centre_mode: int,
    centre: wp.vec2d,
    shift: wp.array(dtype=wp.vec2d),
    last: wp.array(dtype=wp.vec2d),
    sum_z: wp.array(dtype=wp.vec2d),
    sum_zz: wp.array(dtype=wp.mat22d),
    sum_zz_lag: wp.array(dtype=wp.mat22d),
    r0: wp.array(dtype=wp.mat22d),
    r1: wp.array(dtype=wp.mat22d),
    mean: wp.array(dtype=wp.vec2d),
):
    """R(0), R(1) and the temporal mean E[X] per pixel from the moments.

    Args:
        count: n, samples accumulated (>= 2).
        centre_mode: CENTRE_NONE (raw), CENTRE_PIXEL (each pixel's own mean) or
            CENTRE_GIVEN (``centre``, e.g. the population mean).
        r0, r1, mean: outputs, float64 (N,).
    """
    p = wp.tid()
    n = wp.float64(count)
    c = shift[p]
    s = sum_z[p]
    m = c + s / n
    mean[p] = m
    e = c  # raw: m = 0
    if centre_mode == 1:
        e = c - m
    elif centre_mode == 2:
        e = c - centre
    z_last = last[p] - c
    r0[p] = (sum_zz[p] + wp.outer(s, e) + wp.outer(e, s) + n * wp.outer(e, e)) / n
    r1[p] = (sum_zz_lag[p] + wp.outer(s - z_last, e) + wp.outer(e, s) + (n - wp.float64(1.0)) * wp.outer(e, e)) / (
        n - wp.float64(1.0)
    )


@wp.kernel
def accumulate_statistical_noise(
    gain: wp.array(dtype=wp.float32),
    count: wp.float64,
    t_min: wp.float64,
    t_max: wp.float64,
    noise_var: wp.float64,
    sum_noise: wp.array(dtype=wp.mat22d),
):
    """Add one block's estimation-noise covariance of the statistical method's
    (a^, b^) per pixel (first order in 1/L; derived in docs/model.md, held to a
    Monte Carlo in tests/test_model.py); launch over N pixels.

    Args:
        gain: a^ of the block, float32 (N,) (it fixes the block variance
            s^2 = a^2 D^2/12 + s_v^2, so it carries the pixel's own moments).
        count: L, frames in the block.
        t_min, t_max: the irradiance range, normalised units.
        noise_var: read-noise variance s_v^2, normalised units^2.
        sum_noise: float64 (N,), [[Var a, Cov], [Cov, Var b]] added to.
    """
    p = wp.tid()
    a = wp.float64(gain[p])
    if a <= wp.float64(0.0):
        return
    d = t_max - t_min
    c = wp.float64(0.5) * (t_min + t_max)
    d2 = d * d
    su2 = a * a * d2 / wp.float64(12.0)  # the irradiance's share of the block variance
    var_y = su2 + noise_var
    # Var s^2 = (mu4 - sigma^4)/L + 2 sigma^4/(L(L - 1)), mu4 of uniform + Gaussian
    var_s2 = (wp.float64(0.8) * su2 * su2 + wp.float64(4.0) * su2 * noise_var
              + wp.float64(2.0) * noise_var * noise_var) / count \
        + wp.float64(2.0) * var_y * var_y / (count * (count - wp.float64(1.0)))
    var_a = wp.float64(36.0) * var_s2 / (d2 * d2 * a * a)  # delta method, da/ds^2 = 6/(D^2 a)
    var_b = var_y / count + c * c * var_a
    cov = -c * var_a
    sum_noise[p] = sum_noise[p] + wp.mat22d(var_a, cov, cov, var_b)
