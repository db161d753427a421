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

from .strips import VECTOR_CPP

wp.set_module_options({"enable_backward": False})


@wp.kernel
def accumulate_moments(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    num_frames: int,
    count: float,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    write_corrected: int,
    shift: wp.array(dtype=wp.float32),
    mean: wp.array(dtype=wp.float32),
    m2: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
):
    """Add ``num_frames`` consecutive frames to the block moments; launch over
    B*H*W. The state stays in registers across the frames, so a run of n
    frames moves 8 bytes per pixel and frame plus the state once.

    Args:
        frames: raw frames, float32 normalised, flat; the run's first frame of
            the batch (B*H*W values) at frame_offset, the others after it.
        num_frames: frames in the run (>= 1; the block may end only at the last).
        count: frames in the block including the run's first (n >= 1).
        gain, offset: the correction in force, float32 (B*H*W,).
        write_corrected: non-zero to also write x = g*y + o into ``corrected``.
        shift: the block's first sample per pixel, float32 (B*H*W,), set
            when count == 1.
        mean, m2: running mean of y - shift and sum of squared deviations,
            float32 (B*H*W,), updated in place; not read when count == 1
            (the block starts from zero: the block end need not reset them).
        corrected: output frames, same layout as ``frames``.
    """
    p = wp.tid()
    n_pix = gain.shape[0]
    m = float(0.0)
    q = float(0.0)
    if count == 1.0:  # a new block: the moments start from zero (the last block's are not read)
        shift[p] = frames[frame_offset + p]
    else:
        m = mean[p]
        q = m2[p]
    s = shift[p]
    g = gain[p]
    o = offset[p]
    for t in range(num_frames):
        k = frame_offset + t * n_pix + p
        y = frames[k]
        d = y - s
        delta = d - m
        m = m + delta / (count + float(t))
        q = q + delta * (d - m)
        if write_corrected != 0:
            corrected[k] = g * y + o
    mean[p] = m
    m2[p] = q


@wp.kernel
def finish_block(
    count: float,
    image_pixels: int,
    t_min: wp.array(dtype=wp.float32),
    t_max: wp.array(dtype=wp.float32),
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
    slot: int,
    invalid_counts: wp.array(dtype=wp.int32),
):
    """Turn a block's moments into (a, b) and the correction, and count its invalid pixels.

    Args:
        count: frames in the block (>= 2).
        image_pixels: H*W, pixels per image of the batch.
        t_min, t_max: irradiance range of each image, normalised units,
            float32 (B,) (pixel p belongs to image p // image_pixels).
        noise_var: read-noise variance sigma_v^2, normalised units^2.
        min_gain: the smallest a accepted as valid.
        smoothing: s in [0, 1): a <- s*a_previous + (1 - s)*a_block (same for b).
        shift, mean, m2: block moments (see ``accumulate_moments``), float32
            (B*H*W,).
        detector_gain, detector_offset: a, b, float32 (B*H*W,), in/out.
        gain, offset: the correction g = 1/a, o = -b/a, float32 (B*H*W,), out.
        estimated: int32 (B*H*W,), in/out: 1 once a pixel has had a valid
            block (before that there is nothing to smooth with).
        invalid: int32 (B*H*W,), out: 1 where this block gave no valid gain (variance
            not above the noise: dead, saturated or static pixels), which keep
            the previous estimate; 0 elsewhere.
        slot, invalid_counts: invalid_counts[slot + image] += the image's
            invalid pixels (int32; slot = block * B). Only invalid pixels add
            (few: dead, saturated or static ones), so the atomics rarely collide.
    """
    p = wp.tid()
    image = p // image_pixels
    lo = t_min[image]
    hi = t_max[image]
    var = m2[p] / (count - 1.0)
    signal = var - noise_var
    a_block = wp.sqrt(12.0 * wp.max(signal, 0.0)) / (hi - lo)
    b_block = shift[p] + mean[p] - a_block * 0.5 * (lo + hi)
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
    if bad != 0:
        wp.atomic_add(invalid_counts, slot + image, 1)


# The CPU path of accumulate_moments: one thread per image, C++ loops that
# clang auto-vectorises (Warp 1.19 does not vectorise its own CPU loops, see
# kernels/lms.py).
ACCUMULATE_IMAGE_CPP = r"""
    const long n = (long)height * width, base = (long)image * n, n_pix = gain.shape[0];
    const float* __restrict g = gain.data + base;
    const float* __restrict o = offset.data + base;
    float* __restrict s = shift.data + base;
    float* __restrict m = mean.data + base;
    float* __restrict q = m2.data + base;
    if (count == 1.0f) {  // a new block: the moments start from zero
        const float* __restrict y = frames.data + frame_offset + base;
        for (long p = 0; p < n; ++p) { s[p] = y[p]; m[p] = 0.0f; q[p] = 0.0f; }
    }
    // tiles of pixels, all frames of the run per tile: the state of a tile
    // stays in L1 across the frames
    const long TILE = 1024;
    for (long p0 = 0; p0 < n; p0 += TILE) {
        const long p1 = p0 + TILE < n ? p0 + TILE : n;
        for (int t = 0; t < num_frames; ++t) {
            const long off = frame_offset + (long)t * n_pix + base;
            const float* __restrict y = frames.data + off;
            float* __restrict x = corrected.data + off;
            const float inv_count = 1.0f / (count + (float)t);
            for (long p = p0; p < p1; ++p) {
                const float d = y[p] - s[p];
                const float delta = d - m[p];
                const float mp = m[p] + delta * inv_count;
                m[p] = mp;
                q[p] += delta * (d - mp);
            }
            if (write_corrected)
                for (long p = p0; p < p1; ++p) x[p] = g[p] * y[p] + o[p];
        }
    }
"""


@wp.func_native(ACCUMULATE_IMAGE_CPP)
def accumulate_image_cpp(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    num_frames: int,
    count: float,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    write_corrected: int,
    height: int,
    width: int,
    image: int,
    shift: wp.array(dtype=wp.float32),
    mean: wp.array(dtype=wp.float32),
    m2: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
): ...


@wp.kernel
def accumulate_moments_image(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    num_frames: int,
    count: float,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    write_corrected: int,
    height: int,
    width: int,
    shift: wp.array(dtype=wp.float32),
    mean: wp.array(dtype=wp.float32),
    m2: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
):
    """``accumulate_moments`` for one image per thread; launch over B, on the CPU."""
    image = wp.tid()
    accumulate_image_cpp(frames, frame_offset, num_frames, count, gain, offset, write_corrected, height, width, image, shift,
                         mean, m2, corrected)


# The CUDA path: 4 consecutive pixels per thread with 16-byte loads and stores
# (Warp's vector types are 4-byte aligned, so its own loads are 32-bit; see
# kernels/lms.py). Same arithmetic as ``accumulate_moments``; plain C++, so
# the same code runs (and is tested) on the CPU backend.
ACCUMULATE_X4_CPP = VECTOR_CPP + r"""
    const long p = 4 * (long)thread, n_pix = gain.shape[0];
    // a new block (count == 1): the moments start from zero, the last block's are not read
    F4 m = {{0.0f, 0.0f, 0.0f, 0.0f}}, q = m;
    if (count == 1.0f) *reinterpret_cast<F4*>(shift.data + p) = ld(frames.data + frame_offset + p);
    else { m = ld(mean.data + p); q = ld(m2.data + p); }
    const F4 s = ld(shift.data + p), g = ld(gain.data + p), o = ld(offset.data + p);
    for (int t = 0; t < num_frames; ++t) {
        const long k = frame_offset + (long)t * n_pix + p;
        const F4 y = ld(frames.data + k);
        const float n = count + (float)t;
        F4 x;
#pragma unroll
        for (int c = 0; c < 4; ++c) {
            const float d = y.v[c] - s.v[c];
            const float delta = d - m.v[c];
            m.v[c] = m.v[c] + delta / n;
            q.v[c] = q.v[c] + delta * (d - m.v[c]);
            x.v[c] = g.v[c] * y.v[c] + o.v[c];
        }
        if (write_corrected) *reinterpret_cast<F4*>(corrected.data + k) = x;
    }
    *reinterpret_cast<F4*>(mean.data + p) = m;
    *reinterpret_cast<F4*>(m2.data + p) = q;
"""


@wp.func_native(ACCUMULATE_X4_CPP)
def accumulate_x4_cpp(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    num_frames: int,
    count: float,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    write_corrected: int,
    thread: int,
    shift: wp.array(dtype=wp.float32),
    mean: wp.array(dtype=wp.float32),
    m2: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
): ...


@wp.kernel
def accumulate_moments_x4(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    num_frames: int,
    count: float,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    write_corrected: int,
    shift: wp.array(dtype=wp.float32),
    mean: wp.array(dtype=wp.float32),
    m2: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
):
    """``accumulate_moments`` for 4 consecutive pixels per thread; launch over
    B*H*W/4. Needs B*H*W % 4 == 0, 16-byte aligned arrays and ``frame_offset``
    % 4 == 0 (nuc_warp.variants.strips_fit)."""
    accumulate_x4_cpp(frames, frame_offset, num_frames, count, gain, offset, write_corrected, wp.tid(), shift, mean,
                      m2, corrected)
