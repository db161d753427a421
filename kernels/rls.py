"""RLS NUC step (Torres, San Martin, Torres; CIARP 2005/2006), per pixel.

A 2-tap RLS on theta = [g, o] with regressor phi = [y, 1] and desired value d,
the spatially low-pass filtered corrected frame (kernels/filters.py; on CUDA
two launches per frame: ``correct_and_filter_rows``, then ``update_rls`` with
the column pass fused):

    Pphi = P phi,   den = lambda + phi' P phi,   k = Pphi / den
    e = d - theta' phi,   theta <- theta + k e,   P <- (P - k phi' P) / lambda

then the stabilised forgetting (Kulhavy, Automatica 23, 1987; Kulhavy and
Zarrop, Int. J. Control 58, 1993): forgetting relaxes the information toward
that of a prior theta0 = [1, 0], R0 = mu*I, instead of toward nothing. In
information form R = P^-1 the step is R <- lambda R + phi phi' + (1 - lambda) R0,
R theta <- lambda R theta + phi d + (1 - lambda) R0 theta0; after the plain
step above that is, with c = (1 - lambda) mu (the ``prior`` argument):

    P <- (P^-1 + c I)^-1 = [[p11 + c det, p12], [p12, p22 + c det]] / (1 + c tr + c^2 det)
    theta <- theta + c P (theta0 - theta)

(det, tr of P before; the closed form needs no inverse of P.) Why: the
desired image is a low-pass of the corrected frame, so a smooth pattern in
the offsets leaves e unchanged and nothing in the data removes it, while each
step (and the mean constraint's correction of the drift toward g -> 0) adds to
it: with mu = 0 (the plain method) the smooth part of the residual offsets
grows like a random walk and the PSNR falls by ~8 dB over 20 000 frames
(bench/longrun.py, mean constraint on). The prior gives those directions a
restoring force; it also keeps R >= mu*I, i.e. P <= I/mu: no covariance
wind-up while mu > 0. Cost: no extra memory traffic (the same state, one more
scalar argument); about 20 flops and one division more per pixel.

P is symmetric; it is stored as 3 floats per pixel (p11, p12, p22).
"""

import warp as wp

from .filters import filter_along, filter_corrected_along_row
from .strips import STRIP_LAYOUT_CPP

wp.set_module_options({"enable_backward": False})


@wp.kernel
def correct_and_filter_rows(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    height: int,
    width: int,
    weights: wp.array(dtype=wp.float32),
    radius: int,
    corrected: wp.array(dtype=wp.float32),
    desired_rows: wp.array(dtype=wp.float32),
):
    """First half of an RLS step; launch over B*H*W. Writes the corrected
    frame x = g*y + o (state before the step) at the frames' position, and x
    filtered along rows into ``desired_rows`` float32 (B*H*W,)."""
    p = wp.tid()
    corrected[frame_offset + p] = gain[p] * frames[frame_offset + p] + offset[p]
    desired_rows[p] = filter_corrected_along_row(frames, frame_offset, gain, offset, p, p % width, width, weights,
                                                 radius)


@wp.kernel
def update_rls(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    desired_rows: wp.array(dtype=wp.float32),
    height: int,
    width: int,
    weights: wp.array(dtype=wp.float32),
    radius: int,
    forgetting: float,
    prior: float,
    p_min: float,
    p_max: float,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    p11: wp.array(dtype=wp.float32),
    p12: wp.array(dtype=wp.float32),
    p22: wp.array(dtype=wp.float32),
):
    """One RLS step per pixel; launch over B*H*W.

    Args:
        frames: raw frames, float32 normalised, flat; this frame of the batch
            starts at ``frame_offset``.
        desired_rows: the corrected frame already filtered along rows, float32
            (B*H*W,); the column pass of the separable filter is fused here.
        height, width, weights, radius: image size and the 1D filter taps.
        forgetting: lambda in (0, 1].
        prior: c = (1 - lambda) * mu >= 0 of the stabilised forgetting (the
            module docstring); 0 gives the plain exponential forgetting.
        p_min, p_max: bounds of the diagonal of P (see the guard below).
        gain, offset, p11, p12, p22: the state, float32 (B*H*W,) each,
            updated in place (a pixel's update reads only its own state).
    """
    p = wp.tid()
    # column pass of the separable low-pass filter
    d = filter_along(desired_rows, p, (p / width) % height, height, width, weights, radius)

    y = frames[frame_offset + p]
    g = gain[p]
    o = offset[p]
    a11 = p11[p]
    a12 = p12[p]
    a22 = p22[p]

    # P phi with phi = [y, 1]
    q1 = a11 * y + a12
    q2 = a12 * y + a22
    # den >= lambda > 0 while P is positive semi-definite; the floor only
    # matters if rounding ever breaks that.
    den = wp.max(forgetting + y * q1 + q2, 1.0e-12)
    e = d - (g * y + o)
    g = g + q1 / den * e
    o = o + q2 / den * e

    # Symmetric form P - (P phi)(P phi)' / den keeps P exactly symmetric.
    # Guards for long runs: with lambda < 1 and a poorly exciting (static)
    # scene, P grows as lambda^-n (covariance wind-up) and float32
    # cancellation can make it indefinite. The diagonal is kept in
    # [p_min, p_max] and |p12| < sqrt(p11*p22), so P stays positive definite
    # and bounded; on exciting data the bounds are never reached.
    inv_lambda = 1.0 / forgetting
    n11 = (a11 - q1 * q1 / den) * inv_lambda
    n12 = (a12 - q1 * q2 / den) * inv_lambda
    n22 = (a22 - q2 * q2 / den) * inv_lambda
    # stabilised forgetting: P <- (P^-1 + c I)^-1, theta pulled toward [1, 0]
    cdet = prior * wp.max(n11 * n22 - n12 * n12, 0.0)
    inv_s = 1.0 / (1.0 + prior * (n11 + n22) + prior * cdet)
    n11 = (n11 + cdet) * inv_s
    n12 = n12 * inv_s
    n22 = (n22 + cdet) * inv_s
    dg = prior * (1.0 - g)
    d_o = prior * (0.0 - o)
    g = g + n11 * dg + n12 * d_o
    o = o + n12 * dg + n22 * d_o
    n11 = wp.clamp(n11, p_min, p_max)
    n22 = wp.clamp(n22, p_min, p_max)
    bound = wp.sqrt(n11 * n22) * 0.999999
    n12 = wp.clamp(n12, -bound, bound)

    gain[p] = g
    offset[p] = o
    p11[p] = n11
    p12[p] = n12
    p22[p] = n22


# One pixel's update in C++ (the arithmetic of ``update_rls``), shared by the
# CPU and the CUDA vector-load paths: y the raw value, d the desired value;
# g, o, P (p11, p12, p22) updated in place.
RLS_PIXEL_CPP = r"""
    const float inv_lambda = 1.0f / forgetting;
    auto rls_pixel = [&](float y, float d, float& g, float& o, float& a11, float& a12, float& a22) {
        const float q1 = a11 * y + a12, q2 = a12 * y + a22;
        float den = forgetting + y * q1 + q2;
        den = den > 1.0e-12f ? den : 1.0e-12f;
        const float e = d - (g * y + o);
        const float inv_den = 1.0f / den;
        g += q1 * inv_den * e;
        o += q2 * inv_den * e;
        float n11 = (a11 - q1 * q1 * inv_den) * inv_lambda;
        float n12 = (a12 - q1 * q2 * inv_den) * inv_lambda;
        float n22 = (a22 - q2 * q2 * inv_den) * inv_lambda;
        // stabilised forgetting: P <- (P^-1 + c I)^-1, theta pulled toward [1, 0]
        const float det = n11 * n22 - n12 * n12;
        const float cdet = prior * (det > 0.0f ? det : 0.0f);
        const float inv_s = 1.0f / (1.0f + prior * (n11 + n22) + prior * cdet);
        n11 = (n11 + cdet) * inv_s;
        n12 = n12 * inv_s;
        n22 = (n22 + cdet) * inv_s;
        const float dg = prior * (1.0f - g), d_o = prior * (0.0f - o);
        g += n11 * dg + n12 * d_o;
        o += n12 * dg + n22 * d_o;
        n11 = n11 < p_min ? p_min : (n11 > p_max ? p_max : n11);
        n22 = n22 < p_min ? p_min : (n22 > p_max ? p_max : n22);
        const float bound = sqrtf(n11 * n22) * 0.999999f;
        n12 = n12 < -bound ? -bound : (n12 > bound ? bound : n12);
        a11 = n11;
        a12 = n12;
        a22 = n22;
    };
"""


# The CPU path: one thread per image runs the three per-frame passes
# (correction, row filter, column filter + update) as C++ loops that clang
# auto-vectorises; Warp 1.19 does not vectorise its own CPU loops (see
# kernels/lms.py). Filters are accumulated tap by tap over whole rows (axpy
# loops); edge columns and rows renormalise the weights like filter_along.
RLS_IMAGE_CPP = RLS_PIXEL_CPP + r"""
    const int W = width, H = height, R = radius;
    const long base = (long)image * H * W;
    const float* __restrict w = weights.data;
    float* __restrict acc = scratch.data + (long)image * W;
    float wsum = 0.0f;
    for (int t = 0; t <= 2 * R; ++t) wsum += w[t];
    const float inv_wsum = 1.0f / wsum;
    // pass 1: x = g*y + o, then its row filter into rows
    for (int i = 0; i < H; ++i) {
        const long row = base + (long)i * W;
        const float* __restrict y = frames.data + frame_offset + row;
        const float* __restrict g = gain.data + row;
        const float* __restrict o = offset.data + row;
        float* __restrict x = corrected.data + frame_offset + row;
        float* __restrict h = rows.data + row;
        for (int j = 0; j < W; ++j) x[j] = g[j] * y[j] + o[j];
        for (int j = 0; j < W; ++j) acc[j] = 0.0f;
        for (int t = -R; t <= R; ++t) {
            const float wt = w[t + R];
            const int lo = t < 0 ? -t : 0, hi = t > 0 ? W - t : W;
            for (int j = lo; j < hi; ++j) acc[j] += wt * x[j + t];
        }
        for (int j = 0; j < W; ++j) {
            float norm = wsum;
            if (j < R || j >= W - R) {
                norm = 0.0f;
                for (int t = -R; t <= R; ++t) if (j + t >= 0 && j + t < W) norm += w[t + R];
                h[j] = acc[j] / norm;
            } else {
                h[j] = acc[j] * inv_wsum;
            }
        }
    }
    // pass 2: column filter of rows -> d, and the RLS update
    for (int i = 0; i < H; ++i) {
        const long row = base + (long)i * W;
        for (int j = 0; j < W; ++j) acc[j] = 0.0f;
        float norm = 0.0f;
        for (int t = -R; t <= R; ++t) {
            if (i + t < 0 || i + t >= H) continue;
            const float wt = w[t + R];
            norm += wt;
            const float* __restrict h = rows.data + row + (long)t * W;
            for (int j = 0; j < W; ++j) acc[j] += wt * h[j];
        }
        const float inv_norm = 1.0f / norm;
        const float* __restrict y = frames.data + frame_offset + row;
        float* __restrict g = gain.data + row;
        float* __restrict o = offset.data + row;
        float* __restrict a11 = p11.data + row;
        float* __restrict a12 = p12.data + row;
        float* __restrict a22 = p22.data + row;
        for (int j = 0; j < W; ++j) rls_pixel(y[j], acc[j] * inv_norm, g[j], o[j], a11[j], a12[j], a22[j]);
    }
"""


@wp.func_native(RLS_IMAGE_CPP)
def rls_image_cpp(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    height: int,
    width: int,
    weights: wp.array(dtype=wp.float32),
    radius: int,
    forgetting: float,
    prior: float,
    p_min: float,
    p_max: float,
    image: int,
    scratch: wp.array(dtype=wp.float32),
    rows: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    p11: wp.array(dtype=wp.float32),
    p12: wp.array(dtype=wp.float32),
    p22: wp.array(dtype=wp.float32),
): ...


@wp.kernel
def update_rls_image(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    height: int,
    width: int,
    weights: wp.array(dtype=wp.float32),
    radius: int,
    forgetting: float,
    prior: float,
    p_min: float,
    p_max: float,
    scratch: wp.array(dtype=wp.float32),
    rows: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    p11: wp.array(dtype=wp.float32),
    p12: wp.array(dtype=wp.float32),
    p22: wp.array(dtype=wp.float32),
):
    """The whole RLS step (correction, separable filter, update) for one image
    per thread; launch over B, on the CPU. ``scratch`` float32 (B*W,), ``rows``
    float32 (B*H*W,); other arguments as in ``update_rls``; ``corrected``
    receives x = g*y + o before the update."""
    image = wp.tid()
    rls_image_cpp(frames, frame_offset, height, width, weights, radius, forgetting, prior, p_min, p_max, image,
                  scratch, rows, corrected, gain, offset, p11, p12, p22)


# The CUDA path: the whole step in one launch, 4 columns x ``rows_per_thread``
# rows per thread, 16-byte loads and stores (see kernels/lms.py). Each row of
# x = g*y + o is filtered along the row once (the quads left and right give
# the 4 columns of halo), and the last 2r+1 filtered rows stay in registers
# as a ring sliding down the strip, so the column pass needs no intermediate
# buffer. The newest filtered row (row i + r for output row i) sits at ring
# slot 8; slot s holds row i + r - 8 + s. Radius r <= 4 (window <= 9). The
# gain and offset are ping-ponged (neighbours read the state before the
# step); P is updated in place. Plain C++: the same code runs on the CPU.
RLS_STRIPS_CPP = RLS_PIXEL_CPP + STRIP_LAYOUT_CPP + r"""
    const int R = radius;
    const bool has_left = c > 0, has_right = c < quads - 1;
    const float* __restrict Y = frames.data + frame_offset + img;
    const float* __restrict G = gain_in.data + img;
    const float* __restrict O = offset_in.data + img;
    // wt[m]: tap of the column at offset m - 4; ws[s]: tap of ring slot s
    float wt[9], ws[9];
#pragma unroll
    for (int m = 0; m < 9; ++m) {
        const int t = m - 4;
        wt[m] = (t >= -R && t <= R) ? weights.data[t + R] : 0.0f;
        const int u = m - 8 + 2 * R;  // slot m holds the row at offset m - 8 + r
        ws[m] = u >= 0 ? weights.data[u] : 0.0f;
    }
    // the row filter's norm at each of the 4 columns (taps inside the image)
    float inv_hnorm[4];
#pragma unroll
    for (int k = 0; k < 4; ++k) {
        float s = 0.0f;
#pragma unroll
        for (int m = 0; m < 9; ++m) {
            const int pos = k + m;  // column j0 - 4 + pos
            const bool inside = pos < 4 ? has_left : (pos < 8 ? true : has_right);
            s += inside ? wt[m] : 0.0f;
        }
        inv_hnorm[k] = 1.0f / s;
    }
    float ring[9][4], valid[9];
#pragma unroll
    for (int s = 0; s < 9; ++s) {
        valid[s] = 0.0f;
#pragma unroll
        for (int k = 0; k < 4; ++k) ring[s][k] = 0.0f;
    }
    // shift the ring up one slot and put row q, filtered along the row, in slot 8
    auto push = [&](int q) {
#pragma unroll
        for (int s = 0; s < 8; ++s) {
            valid[s] = valid[s + 1];
#pragma unroll
            for (int k = 0; k < 4; ++k) ring[s][k] = ring[s + 1][k];
        }
        if (q < 0 || q >= H) {
            valid[8] = 0.0f;
#pragma unroll
            for (int k = 0; k < 4; ++k) ring[8][k] = 0.0f;
            return;
        }
        const long r = (long)q * W + j0;
        float x[12];
#pragma unroll
        for (int part = 0; part < 3; ++part) {
            const bool inside = part == 0 ? has_left : (part == 1 ? true : has_right);
            if (inside) {
                const long p = r + 4 * (part - 1);
                const F4 y4 = ld(Y + p), g4 = ld(G + p), o4 = ld(O + p);
#pragma unroll
                for (int k = 0; k < 4; ++k) x[4 * part + k] = g4.v[k] * y4.v[k] + o4.v[k];
            } else {
#pragma unroll
                for (int k = 0; k < 4; ++k) x[4 * part + k] = 0.0f;
            }
        }
        valid[8] = 1.0f;
#pragma unroll
        for (int k = 0; k < 4; ++k) {
            float s = 0.0f;
#pragma unroll
            for (int m = 0; m < 9; ++m) s += wt[m] * x[k + m];
            ring[8][k] = s * inv_hnorm[k];
        }
    };
    for (int q = i0 - R; q < i0 + R; ++q) push(q);
    for (int i = i0; i < i1; ++i) {
        push(i + R);
        float vnorm = 0.0f;
#pragma unroll
        for (int s = 0; s < 9; ++s) vnorm += ws[s] * valid[s];
        const float inv_vnorm = 1.0f / vnorm;
        const long p = img + (long)i * W + j0;
        const F4 y4 = ld(Y + (long)i * W + j0), g4 = ld(G + (long)i * W + j0), o4 = ld(O + (long)i * W + j0);
        F4 a11 = ld(p11.data + p), a12 = ld(p12.data + p), a22 = ld(p22.data + p);
        F4 go, oo, xo;
#pragma unroll
        for (int k = 0; k < 4; ++k) {
            float d = 0.0f;
#pragma unroll
            for (int s = 0; s < 9; ++s) d += ws[s] * ring[s][k];
            go.v[k] = g4.v[k];
            oo.v[k] = o4.v[k];
            xo.v[k] = g4.v[k] * y4.v[k] + o4.v[k];
            rls_pixel(y4.v[k], d * inv_vnorm, go.v[k], oo.v[k], a11.v[k], a12.v[k], a22.v[k]);
        }
        *reinterpret_cast<F4*>(gain_out.data + p) = go;
        *reinterpret_cast<F4*>(offset_out.data + p) = oo;
        *reinterpret_cast<F4*>(corrected.data + frame_offset + p) = xo;
        *reinterpret_cast<F4*>(p11.data + p) = a11;
        *reinterpret_cast<F4*>(p12.data + p) = a12;
        *reinterpret_cast<F4*>(p22.data + p) = a22;
    }
"""

MAX_STRIPS_RADIUS = 4  # update_rls_strips keeps 2*4 + 1 filtered rows and 4 halo columns a side


@wp.func_native(RLS_STRIPS_CPP)
def rls_strips_cpp(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    gain_in: wp.array(dtype=wp.float32),
    offset_in: wp.array(dtype=wp.float32),
    height: int,
    width: int,
    weights: wp.array(dtype=wp.float32),
    radius: int,
    forgetting: float,
    prior: float,
    p_min: float,
    p_max: float,
    rows_per_thread: int,
    thread: int,
    gain_out: wp.array(dtype=wp.float32),
    offset_out: wp.array(dtype=wp.float32),
    p11: wp.array(dtype=wp.float32),
    p12: wp.array(dtype=wp.float32),
    p22: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
): ...


@wp.kernel
def update_rls_strips(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    gain_in: wp.array(dtype=wp.float32),
    offset_in: wp.array(dtype=wp.float32),
    height: int,
    width: int,
    weights: wp.array(dtype=wp.float32),
    radius: int,
    forgetting: float,
    prior: float,
    p_min: float,
    p_max: float,
    rows_per_thread: int,
    gain_out: wp.array(dtype=wp.float32),
    offset_out: wp.array(dtype=wp.float32),
    p11: wp.array(dtype=wp.float32),
    p12: wp.array(dtype=wp.float32),
    p22: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
):
    """One whole RLS step (correction, separable filter, update) for a strip of
    4 columns x ``rows_per_thread`` rows per thread; launch over
    B * ceil(H / rows_per_thread) * W/4. Needs radius <= MAX_STRIPS_RADIUS,
    W % 4 == 0, 16-byte aligned arrays and ``frame_offset`` % 4 == 0.

    gain_in, offset_in -> gain_out, offset_out: g, o before and after the step
    (separate buffers); p11, p12, p22 updated in place; ``corrected`` receives
    x = g*y + o before the update. Other arguments as in ``update_rls``."""
    rls_strips_cpp(frames, frame_offset, gain_in, offset_in, height, width, weights, radius, forgetting, prior,
                   p_min, p_max, rows_per_thread, wp.tid(), gain_out, offset_out, p11, p12, p22, corrected)
