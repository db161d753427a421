"""Statistical block NUC (Hayat, Torres et al., Applied Optics 38, 1999).

Irradiance T uniform in [Tmin, Tmax] and a, b constant within a block of L
frames. Per pixel over the block, mean m and variance s^2 of y:

    E[y] = a (Tmin + Tmax)/2 + b,   Var[y] = a^2 (Tmax - Tmin)^2 / 12 + sigma_v^2
    a = sqrt(12 max(s^2 - sigma_v^2, 0)) / (Tmax - Tmin),   b = m - a (Tmin + Tmax)/2

Moments are accumulated with Welford's update on y - y_first (the block's
first sample of the pixel, subtracted exactly): deviations from the running
mean of small shifted values stay accurate in float32 for 16-bit counts over
blocks of thousands of frames, where raw sums of y and y^2 cancel
catastrophically and plain Welford on y loses ~1e-6 of the mean.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def accumulate_moments(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    count: float,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    write_corrected: int,
    shift: wp.array(dtype=wp.float32),
    mean: wp.array(dtype=wp.float32),
    m2: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
):
    """Add one frame to the block moments; launch over B*H*W.

    Args:
        frames: raw frames, float32 normalised, flat; this frame at frame_offset.
        count: frames in the block including this one (n >= 1).
        gain, offset: the correction in force, float32 (B*H*W,).
        write_corrected: non-zero to also write x = g*y + o into ``corrected``.
        shift: the block's first sample per pixel, float32 (B*H*W,), set
            when count == 1.
        mean, m2: running mean of y - shift and sum of squared deviations,
            float32 (B*H*W,), updated in place (zero at the block start).
        corrected: output frames, same layout as ``frames``.
    """
    p = wp.tid()
    y = frames[frame_offset + p]
    if count == 1.0:
        shift[p] = y
    d = y - shift[p]
    m = mean[p]
    delta = d - m
    m = m + delta / count
    mean[p] = m
    m2[p] = m2[p] + delta * (d - m)
    if write_corrected != 0:
        corrected[frame_offset + p] = gain[p] * y + offset[p]


@wp.kernel
def finish_block(
    count: float,
    t_min: float,
    t_max: float,
    noise_var: float,
    min_gain: float,
    smoothing: float,
    shift: wp.array(dtype=wp.float32),
    mean: wp.array(dtype=wp.float32),
    m2: wp.array(dtype=wp.float32),
    detector_gain: wp.array(dtype=wp.float32),
    detector_offset: wp.array(dtype=wp.float32),
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    estimated: wp.array(dtype=wp.int32),
    invalid: wp.array(dtype=wp.int32),
):
    """Turn a block's moments into (a, b) and the correction; resets the moments.

    Args:
        count: frames in the block (>= 2).
        t_min, t_max: irradiance range, normalised units.
        noise_var: read-noise variance sigma_v^2, normalised units^2.
        min_gain: the smallest a accepted as valid.
        smoothing: s in [0, 1): a <- s*a_previous + (1 - s)*a_block (same for b).
        shift, mean, m2: block moments (see ``accumulate_moments``), float32
            (B*H*W,); mean and m2 zeroed on return.
        detector_gain, detector_offset: a, b, float32 (B*H*W,), in/out.
        gain, offset: the correction g = 1/a, o = -b/a, float32 (B*H*W,), out.
        estimated: int32 (B*H*W,), in/out: 1 once a pixel has had a valid
            block (before that there is nothing to smooth with).
        invalid: int32 (B*H*W,), out: 1 where this block gave no valid gain (variance
            not above the noise: dead, saturated or static pixels), which keep
            the previous estimate; 0 elsewhere.
    """
    p = wp.tid()
    var = m2[p] / (count - 1.0)
    signal = var - noise_var
    a_block = wp.sqrt(12.0 * wp.max(signal, 0.0)) / (t_max - t_min)
    b_block = shift[p] + mean[p] - a_block * 0.5 * (t_min + t_max)
    a = detector_gain[p]
    b = detector_offset[p]
    bad = 1
    if a_block > min_gain and wp.isfinite(a_block) and wp.isfinite(b_block):
        bad = 0
        if estimated[p] == 0:
            a = a_block
            b = b_block
        else:
            a = smoothing * a + (1.0 - smoothing) * a_block
            b = smoothing * b + (1.0 - smoothing) * b_block
        estimated[p] = 1
    detector_gain[p] = a
    detector_offset[p] = b
    gain[p] = 1.0 / a
    offset[p] = -b / a
    invalid[p] = bad
    mean[p] = 0.0
    m2[p] = 0.0
