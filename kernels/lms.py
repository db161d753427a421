"""LMS (Scribner's retina-like neural network) NUC step, fused per frame.

Per pixel: correction ``x = g*y + o``; desired value ``T`` = mean of the
corrected frame over a window around the pixel; error ``E = x - T``; update
``g <- g - eta*E*y`` and ``o <- o - eta*E``. Neighbours' corrected values are
recomputed from the *previous* state, so a step reads ``gain_in``/``offset_in``
and writes ``gain_out``/``offset_out`` (ping-pong buffers), and one launch
reads the raw frame and the state and writes the corrected frame and the new
state.

Window: ``radius`` r gives the (2r+1)x(2r+1) box including the centre, or, with
``cross``, the 4r pixels on the row and the column through the centre,
centre excluded (r = 1 is Scribner's 4-neighbour mean). At the borders the
mean is taken over the window pixels inside the image. With the adaptive step
``eta = step / (1 + var * inv_var)``, ``var`` is the variance of the raw frame
over the window plus the centre (normalised units^2) and ``inv_var`` = 1/s^2
for a reference deviation s (normalised units; by default the driver takes the
first frame's median local deviation, so a typical pixel gets step/2).

Gated LMS (Hardie et al., Opt. Express 17, 14918 (2009)): with ``gate`` > 0 a
pixel's g and o change only where ``|y - last| > gate`` (normalised units),
``last`` the pixel's raw value at its last update, which such an update sets;
elsewhere they are copied. ``last`` is read and written in place (only the
pixel itself reads it), so it needs no ping-pong buffer.

Several kernels compute the same step (tests hold each to NumPy):

* ``update_lms_pixels``: one thread per pixel, any radius; gate.
* ``STRIPS_KERNELS[(cross, adaptive)]`` (``update_lms_3x3_strips_*``): the
  CUDA path for 3x3 windows when W % 4 == 0: a strip of 4 columns x
  ``rows_per_thread`` rows per thread, 16-byte loads and stores, the window
  sliding down the rows in registers; one kernel per window kind.
* ``update_lms_3x3``: one thread per pixel, radius 1 unrolled, coalesced flat
  indexing; gate (the CUDA path of gated LMS). ``update_lms_3x3_x4`` the same
  for 4 pixels of a row per thread (the CUDA path when W % 4 != 0), no gate.
* ``update_lms_image``: one thread per image running vectorisable C++ row
  loops (a ``wp.func_native`` snippet), radius 1, for Warp's CPU backend,
  which runs a launch as one serial loop. Column sums of 3 rows are formed
  once per column instead of recomputing 9 neighbours per pixel; gate.

The strips and x4 kernels take no gate: the driver's table of variants
(nuc_warp/lms.py, ``KERNELS``) runs a gated step on a variant that has one.
"""

import warp as wp

from .strips import STRIP_LAYOUT_CPP

wp.set_module_options({"enable_backward": False, "optimization_level": 3})


@wp.func
def in_window(di: int, dj: int, cross: int) -> bool:
    if cross != 0:
        return (di == 0) != (dj == 0)
    return True


@wp.func
def adapted_step(step: float, adaptive: int, inv_var: float, sum_y: float, sum_yy: float, count: float) -> float:
    if adaptive == 0:
        return step
    mean_y = sum_y / count
    var_y = wp.max(sum_yy / count - mean_y * mean_y, 0.0)
    return step / (1.0 + var_y * inv_var)


@wp.func
def gated_step(eta: float, y: float, gate: float, last: wp.array(dtype=wp.float32), p: int) -> float:
    """eta where the gate is off or open (then ``last[p] = y``), else 0."""
    if gate > 0.0:
        if wp.abs(y - last[p]) > gate:
            last[p] = y
        else:
            return 0.0
    return eta


@wp.kernel
def update_lms_pixels(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    gain_in: wp.array(dtype=wp.float32),
    offset_in: wp.array(dtype=wp.float32),
    height: int,
    width: int,
    radius: int,
    cross: int,
    step: float,
    adaptive: int,
    inv_var: float,
    gate: float,
    last: wp.array(dtype=wp.float32),
    gain_out: wp.array(dtype=wp.float32),
    offset_out: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
):
    """One LMS step, one thread per pixel; launch over B*H*W.

    Args:
        frames: raw frames, float32 normalised units, flat; the batch's current
            frame (B*H*W values) starts at ``frame_offset``.
        frame_offset: index of the current frame's first value in ``frames``.
        gain_in, offset_in: g and o before the step, float32 (B*H*W,).
        height, width: image size H, W in pixels.
        radius, cross: the window (module docstring).
        step: eta, in 1/(normalised unit)^2 for g.
        adaptive: non-zero for eta / (1 + inv_var * local variance of the raw
            frame).
        inv_var: 1/s^2, s the reference deviation in normalised units.
        gate: gated-LMS threshold in normalised units (<= 0: off).
        last: float32 (B*H*W,), the raw value at each pixel's last update,
            read and written in place (only with gate > 0; else not read).
        gain_out, offset_out: g and o after the step, float32 (B*H*W,).
        corrected: x = g*y + o with the state before the step, float32, same
            layout and offset as ``frames``.
    """
    p = wp.tid()
    hw = height * width
    q = p % hw
    base = p - q
    i = q / width
    j = q - i * width

    y = frames[frame_offset + p]
    g = gain_in[p]
    o = offset_in[p]
    x = g * y + o

    total = float(0.0)
    count = float(0.0)
    sum_y = y
    sum_yy = y * y
    for di in range(-radius, radius + 1):
        ii = i + di
        if ii >= 0 and ii < height:
            row = base + ii * width
            for dj in range(-radius, radius + 1):
                jj = j + dj
                if jj >= 0 and jj < width and in_window(di, dj, cross):
                    n = row + jj
                    yn = frames[frame_offset + n]
                    total += gain_in[n] * yn + offset_in[n]
                    count += 1.0
                    if di != 0 or dj != 0:
                        sum_y += yn
                        sum_yy += yn * yn

    n_var = count + 1.0
    if cross == 0:
        n_var = count
    eta = gated_step(adapted_step(step, adaptive, inv_var, sum_y, sum_yy, n_var), y, gate, last, p)
    err = x - total / wp.max(count, 1.0)
    gain_out[p] = g - eta * err * y
    offset_out[p] = o - eta * err
    corrected[frame_offset + p] = x


@wp.func
def window_weight(di: int, dj: int, cross: int) -> float:
    if in_window(di, dj, cross):
        return 1.0
    return 0.0


@wp.kernel
def update_lms_3x3(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    gain_in: wp.array(dtype=wp.float32),
    offset_in: wp.array(dtype=wp.float32),
    height: int,
    width: int,
    cross: int,
    step: float,
    adaptive: int,
    inv_var: float,
    gate: float,
    last: wp.array(dtype=wp.float32),
    gain_out: wp.array(dtype=wp.float32),
    offset_out: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
):
    """``update_lms_pixels`` with radius 1, one thread per pixel, the 3x3
    loops unrolled and the borders handled by clamped indices with zero
    weights (no divergent loop bounds): the CUDA path. Arguments as in
    ``update_lms_pixels``."""
    p = wp.tid()
    hw = height * width
    q = p % hw
    base = p - q
    i = q / width
    j = q - i * width
    f = frame_offset

    y = frames[f + p]
    g = gain_in[p]
    o = offset_in[p]
    x = g * y + o
    total = float(0.0)
    count = float(0.0)
    sum_y = float(0.0)
    sum_yy = float(0.0)
    for di in range(-1, 2):
        ii = wp.clamp(i + di, 0, height - 1)
        w_row = float(ii == i + di)
        for dj in range(-1, 2):
            jj = wp.clamp(j + dj, 0, width - 1)
            w = w_row * float(jj == j + dj) * window_weight(di, dj, cross)
            n = base + ii * width + jj
            yn = frames[f + n]
            total += w * (gain_in[n] * yn + offset_in[n])
            count += w
            sum_y += w * yn
            sum_yy += w * yn * yn
    eta = step
    if adaptive != 0:
        n_var = count
        if cross != 0:  # the centre joins the cross for the variance
            n_var = count + 1.0
            sum_y += y
            sum_yy += y * y
        eta = adapted_step(step, adaptive, inv_var, sum_y, sum_yy, n_var)
    eta = gated_step(eta, y, gate, last, p)
    err = x - total / count
    gain_out[p] = g - eta * err * y
    offset_out[p] = o - eta * err
    corrected[f + p] = x


vec6 = wp.types.vector(length=6, dtype=wp.float32)


@wp.kernel
def update_lms_3x3_x4(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    gain_in: wp.array(dtype=wp.float32),
    offset_in: wp.array(dtype=wp.float32),
    height: int,
    width: int,
    cross: int,
    step: float,
    adaptive: int,
    inv_var: float,
    gain_out: wp.array(dtype=wp.float32),
    offset_out: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
):
    """``update_lms_3x3`` (no gate) for 4 consecutive pixels of a row per thread; launch
    over B*H*ceil(W/4). The 3 rows x 6 columns around the 4 pixels are
    corrected once (18 corrections for 4 pixels instead of 36), which halves
    the cached loads and the index arithmetic per pixel."""
    t = wp.tid()
    quads = (width + 3) / 4
    r = t / quads  # image row over the batch
    j0 = (t - r * quads) * 4
    i = r % height
    f = frame_offset
    cs = vec6()  # 3-row sums of x, of y and of y^2 at columns j0-1 .. j0+4
    cy = vec6()
    cyy = vec6()
    xc = vec6()  # the centre row's x and y
    yc = vec6()
    wc = vec6()  # 1 for columns inside the image
    rows_in = float(0.0)
    for di in range(-1, 2):
        ii = i + di
        w_row = float(0.0)
        if ii >= 0 and ii < height:
            w_row = 1.0
        rows_in += w_row
        row = (r + wp.clamp(ii, 0, height - 1) - i) * width
        for c in range(6):
            jj = j0 - 1 + c
            w = w_row
            if jj < 0 or jj >= width:
                w = 0.0
            n = row + wp.clamp(jj, 0, width - 1)
            y = frames[f + n]
            x = gain_in[n] * y + offset_in[n]
            cs[c] = cs[c] + w * x
            cy[c] = cy[c] + w * y
            cyy[c] = cyy[c] + w * y * y
            if di == 0:
                xc[c] = x
                yc[c] = y
                wc[c] = w
    for k in range(4):
        j = j0 + k
        if j < width:
            p = r * width + j
            total = float(0.0)
            count = float(0.0)
            sum_y = float(0.0)
            sum_yy = float(0.0)
            n_var = float(0.0)
            if cross == 0:
                total = wc[k] * cs[k] + cs[k + 1] + wc[k + 2] * cs[k + 2]
                count = rows_in * (wc[k] + 1.0 + wc[k + 2])
                sum_y = wc[k] * cy[k] + cy[k + 1] + wc[k + 2] * cy[k + 2]
                sum_yy = wc[k] * cyy[k] + cyy[k + 1] + wc[k + 2] * cyy[k + 2]
                n_var = count
            else:
                total = wc[k] * xc[k] + wc[k + 2] * xc[k + 2] + cs[k + 1] - xc[k + 1]
                count = rows_in - 1.0 + wc[k] + wc[k + 2]
                sum_y = wc[k] * yc[k] + wc[k + 2] * yc[k + 2] + cy[k + 1]
                sum_yy = wc[k] * yc[k] * yc[k] + wc[k + 2] * yc[k + 2] * yc[k + 2] + cyy[k + 1]
                n_var = count + 1.0
            eta = adapted_step(step, adaptive, inv_var, sum_y, sum_yy, n_var)
            x = xc[k + 1]
            y = yc[k + 1]
            err = x - total / count
            gain_out[p] = gain_in[p] - eta * err * y
            offset_out[p] = offset_in[p] - eta * err
            corrected[f + p] = x


# The step size in C++ (``adapted_step``), shared by the CPU and CUDA snippets:
# eta, or eta / (1 + var * inv_var) with var the variance from the window's
# sums of y and y^2 over n pixels.
LMS_STEP_CPP = r"""
    auto lms_eta = [&](float sy, float syy, float n) {
        if (!adaptive) return step;
        const float mean = sy / n;
        const float v = syy / n - mean * mean;
        return step / (1.0f + (v > 0.0f ? v : 0.0f) * inv_var);
    };
"""


# One image per call: the row loops below are plain C++ that clang
# auto-vectorises. Warp 1.19 does not vectorise the loops of its own CPU code
# ("loop not vectorized: cannot identify array bounds"), which leaves a Warp
# kernel at about NumPy's speed on the CPU; see bench/. Per row: pass 1 writes
# the centre-row x and the 3-row column sums into scratch, pass 2 forms the
# window mean from them and updates the state. Edge columns use the general
# ``update`` lambda, interior columns a branch-free loop.
LMS_IMAGE_CPP = LMS_STEP_CPP + r"""
    const int W = width;
    const bool gated = gate > 0.0f;
    for (int i = 0; i < height; ++i) {
        const long row = ((long)image * height + i) * W;
        const float* __restrict yc = frames.data + frame_offset + row;
        const float* __restrict gc = gain_in.data + row;
        const float* __restrict oc = offset_in.data + row;
        const bool has_up = i > 0, has_dn = i < height - 1;
        const float* __restrict yu = has_up ? yc - W : yc;
        const float* __restrict gu = has_up ? gc - W : gc;
        const float* __restrict ou = has_up ? oc - W : oc;
        const float* __restrict yd = has_dn ? yc + W : yc;
        const float* __restrict gd = has_dn ? gc + W : gc;
        const float* __restrict od = has_dn ? oc + W : oc;
        const float wu = has_up ? 1.0f : 0.0f, wd = has_dn ? 1.0f : 0.0f;
        float* __restrict xs = scratch.data + (long)image * 4 * W;
        float* __restrict cs = xs + W;
        float* __restrict cy = cs + W;
        float* __restrict cyy = cy + W;
        float* __restrict go = gain_out.data + row;
        float* __restrict oo = offset_out.data + row;
        float* __restrict xo = corrected.data + frame_offset + row;
        float* __restrict ls = gated ? last.data + row : nullptr;
        for (int j = 0; j < W; ++j) {
            const float x = gc[j] * yc[j] + oc[j];
            xs[j] = x;
            cs[j] = x + wu * (gu[j] * yu[j] + ou[j]) + wd * (gd[j] * yd[j] + od[j]);
        }
        if (adaptive) {
            for (int j = 0; j < W; ++j) {
                cy[j] = yc[j] + wu * yu[j] + wd * yd[j];
                cyy[j] = yc[j] * yc[j] + wu * yu[j] * yu[j] + wd * yd[j] * yd[j];
            }
        }
        const float rows_in = 1.0f + wu + wd;
        // one pixel: left/right neighbour columns weighted wl, wr (0 at the edges)
        auto update = [&](int j, int jl, int jr, float wl, float wr) {
            float total, count, sy = 0.0f, syy = 0.0f, n = 1.0f;
            if (cross) {
                total = wl * xs[jl] + wr * xs[jr] + (cs[j] - xs[j]);
                count = rows_in - 1.0f + wl + wr;
                if (adaptive) { sy = cy[j] + wl * yc[jl] + wr * yc[jr];
                                syy = cyy[j] + wl * yc[jl] * yc[jl] + wr * yc[jr] * yc[jr]; n = count + 1.0f; }
            } else {
                total = wl * cs[jl] + cs[j] + wr * cs[jr];
                count = rows_in * (1.0f + wl + wr);
                if (adaptive) { sy = wl * cy[jl] + cy[j] + wr * cy[jr];
                                syy = wl * cyy[jl] + cyy[j] + wr * cyy[jr]; n = count; }
            }
            float eta = lms_eta(sy, syy, n);
            if (gated) {  // gated LMS: update where |y - last| > gate
                if (fabsf(yc[j] - ls[j]) > gate) ls[j] = yc[j];
                else eta = 0.0f;
            }
            const float x = xs[j];
            const float err = x - total / count;
            go[j] = gc[j] - eta * err * yc[j];
            oo[j] = oc[j] - eta * err;
            xo[j] = x;
        };
        update(0, 0, W > 1 ? 1 : 0, 0.0f, W > 1 ? 1.0f : 0.0f);
        if (adaptive || gated) {
            for (int j = 1; j < W - 1; ++j) update(j, j - 1, j + 1, 1.0f, 1.0f);
        } else if (cross) {
            // interior, fixed step: a branch-free loop the compiler vectorises
            const float inv = 1.0f / (rows_in + 1.0f);
            for (int j = 1; j < W - 1; ++j) {
                const float x = xs[j];
                const float err = x - (xs[j - 1] + xs[j + 1] + cs[j] - x) * inv;
                go[j] = gc[j] - step * err * yc[j];
                oo[j] = oc[j] - step * err;
                xo[j] = x;
            }
        } else {
            const float inv = 1.0f / (3.0f * rows_in);
            for (int j = 1; j < W - 1; ++j) {
                const float x = xs[j];
                const float err = x - (cs[j - 1] + cs[j] + cs[j + 1]) * inv;
                go[j] = gc[j] - step * err * yc[j];
                oo[j] = oc[j] - step * err;
                xo[j] = x;
            }
        }
        if (W > 1) update(W - 1, W - 2, W - 1, 1.0f, 0.0f);
    }
"""


@wp.func_native(LMS_IMAGE_CPP)
def lms_image_cpp(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    gain_in: wp.array(dtype=wp.float32),
    offset_in: wp.array(dtype=wp.float32),
    height: int,
    width: int,
    cross: int,
    step: float,
    adaptive: int,
    inv_var: float,
    gate: float,
    last: wp.array(dtype=wp.float32),
    image: int,
    scratch: wp.array(dtype=wp.float32),
    gain_out: wp.array(dtype=wp.float32),
    offset_out: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
): ...


@wp.kernel
def update_lms_image(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    gain_in: wp.array(dtype=wp.float32),
    offset_in: wp.array(dtype=wp.float32),
    height: int,
    width: int,
    cross: int,
    step: float,
    adaptive: int,
    inv_var: float,
    gate: float,
    last: wp.array(dtype=wp.float32),
    scratch: wp.array(dtype=wp.float32),
    gain_out: wp.array(dtype=wp.float32),
    offset_out: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
):
    """The step of ``update_lms_pixels`` with radius 1, one thread per image
    (launch over B), for the CPU. ``scratch``: float32 (4*B*W,). Other
    arguments as in ``update_lms_pixels``."""
    image = wp.tid()
    lms_image_cpp(frames, frame_offset, gain_in, offset_in, height, width, cross, step, adaptive, inv_var, gate, last,
                  image, scratch, gain_out, offset_out, corrected)


# The CUDA path: 4 columns x ``rows_per_thread`` rows per thread, 16-byte
# vector loads and stores (Warp's own vector types are only 4-byte aligned,
# so its array loads compile to 32-bit accesses: a warp's 4-pixel loads then
# span 4x the bytes they use). The 3x3 window slides down the rows: each row
# of y, g, o is loaded once per thread, the left and right neighbour columns
# as scalars (L1 hits: the neighbouring threads load those lines). Plain C++,
# so the same code runs (and is tested) on the CPU backend.
LMS_STRIPS_CPP = LMS_STEP_CPP + STRIP_LAYOUT_CPP + r"""
    const float wl = c > 0 ? 1.0f : 0.0f, wr = c < quads - 1 ? 1.0f : 0.0f;
    const int jl = c > 0 ? j0 - 1 : j0, jr = c < quads - 1 ? j0 + 4 : j0 + 3;
    const float* __restrict Y = frames.data + frame_offset + img;
    const float* __restrict G = gain_in.data + img;
    const float* __restrict O = offset_in.data + img;
    // a window row: x = g*y + o and y at columns j0-1 .. j0+4, zero outside
    // the image; returns 1 for a row inside the image, else 0
    auto load = [&](int i, float* x, float* y, F4& g4, F4& o4, F4& y4) -> float {
        if (i < 0 || i >= H) {
#pragma unroll
            for (int k = 0; k < 6; ++k) { x[k] = 0.0f; y[k] = 0.0f; }
            return 0.0f;
        }
        const long r = (long)i * W;
        y4 = ld(Y + r + j0);
        g4 = ld(G + r + j0);
        o4 = ld(O + r + j0);
#pragma unroll
        for (int k = 0; k < 4; ++k) { y[k + 1] = y4.v[k]; x[k + 1] = g4.v[k] * y4.v[k] + o4.v[k]; }
        const float yl = Y[r + jl], yr = Y[r + jr];
        x[0] = wl * (G[r + jl] * yl + O[r + jl]);
        y[0] = wl * yl;
        x[5] = wr * (G[r + jr] * yr + O[r + jr]);
        y[5] = wr * yr;
        return 1.0f;
    };
    float xu[6], yu[6], xc[6], yc[6], xd[6], yd[6];
    F4 gc, oc, y4c, gd, od, y4d;
    const float cw[6] = {wl, 1.0f, 1.0f, 1.0f, 1.0f, wr};
    float wu = load(i0 - 1, xu, yu, gd, od, y4d);
    load(i0, xc, yc, gc, oc, y4c);
    for (int i = i0; i < i1; ++i) {
        const float wd = load(i + 1, xd, yd, gd, od, y4d);
        const float rows_in = wu + 1.0f + wd;
        F4 go, oo, xo;
#pragma unroll
        for (int k = 0; k < 4; ++k) {
            float total, count, sy = 0.0f, syy = 0.0f, n = 1.0f;
            if (cross) {
                total = xc[k] + xc[k + 2] + xu[k + 1] + xd[k + 1];
                count = cw[k] + cw[k + 2] + wu + wd;
                if (adaptive) {
                    sy = yc[k] + yc[k + 1] + yc[k + 2] + yu[k + 1] + yd[k + 1];
                    syy = yc[k] * yc[k] + yc[k + 1] * yc[k + 1] + yc[k + 2] * yc[k + 2]
                        + yu[k + 1] * yu[k + 1] + yd[k + 1] * yd[k + 1];
                    n = count + 1.0f;
                }
            } else {
                total = 0.0f;
#pragma unroll
                for (int m = k; m < k + 3; ++m) total += xu[m] + xc[m] + xd[m];
                count = rows_in * (cw[k] + 1.0f + cw[k + 2]);
                if (adaptive) {
#pragma unroll
                    for (int m = k; m < k + 3; ++m) {
                        sy += yu[m] + yc[m] + yd[m];
                        syy += yu[m] * yu[m] + yc[m] * yc[m] + yd[m] * yd[m];
                    }
                    n = count;
                }
            }
            const float eta = lms_eta(sy, syy, n);
            const float x = xc[k + 1];
            const float err = x - total / count;
            go.v[k] = gc.v[k] - eta * err * y4c.v[k];
            oo.v[k] = oc.v[k] - eta * err;
            xo.v[k] = x;
        }
        const long p = img + (long)i * W + j0;
        *reinterpret_cast<F4*>(gain_out.data + p) = go;
        *reinterpret_cast<F4*>(offset_out.data + p) = oo;
        *reinterpret_cast<F4*>(corrected.data + frame_offset + p) = xo;
        // slide the window down one row
#pragma unroll
        for (int k = 0; k < 6; ++k) { xu[k] = xc[k]; yu[k] = yc[k]; xc[k] = xd[k]; yc[k] = yd[k]; }
        gc = gd; oc = od; y4c = y4d;
        wu = 1.0f;
    }
"""


def _strips_kernel(cross: bool, adaptive: bool):
    """``update_lms_3x3_strips`` for one window kind, compiled with ``cross``
    and ``adaptive`` as constants (the raw values of the window rows, kept for
    the adaptive step only, then take no registers)."""
    tag = ("cross" if cross else "box") + ("_adaptive" if adaptive else "")
    snippet = (f"    constexpr bool cross = {str(cross).lower()}, adaptive = {str(adaptive).lower()};\n"
               + LMS_STRIPS_CPP)

    def native(
        frames: wp.array(dtype=wp.float32),
        frame_offset: int,
        gain_in: wp.array(dtype=wp.float32),
        offset_in: wp.array(dtype=wp.float32),
        height: int,
        width: int,
        step: float,
        inv_var: float,
        rows_per_thread: int,
        thread: int,
        gain_out: wp.array(dtype=wp.float32),
        offset_out: wp.array(dtype=wp.float32),
        corrected: wp.array(dtype=wp.float32),
    ): ...

    native.__name__ = native.__qualname__ = f"lms_strips_{tag}_cpp"
    native = wp.func_native(snippet)(native)

    def update_lms_3x3_strips(
        frames: wp.array(dtype=wp.float32),
        frame_offset: int,
        gain_in: wp.array(dtype=wp.float32),
        offset_in: wp.array(dtype=wp.float32),
        height: int,
        width: int,
        step: float,
        inv_var: float,
        rows_per_thread: int,
        gain_out: wp.array(dtype=wp.float32),
        offset_out: wp.array(dtype=wp.float32),
        corrected: wp.array(dtype=wp.float32),
    ):
        """The step of ``update_lms_3x3`` for a strip of 4 columns x
        ``rows_per_thread`` rows per thread; launch over
        B * ceil(H / rows_per_thread) * W/4. Needs W % 4 == 0, every array
        16-byte aligned and ``frame_offset`` % 4 == 0
        (nuc_warp.variants.strips_fit); other arguments as in
        ``update_lms_pixels``."""
        native(frames, frame_offset, gain_in, offset_in, height, width, step, inv_var, rows_per_thread, wp.tid(),
               gain_out, offset_out, corrected)

    return wp.kernel(update_lms_3x3_strips, name=f"update_lms_3x3_strips_{tag}")


# (cross, adaptive) -> the strips kernel for that window
STRIPS_KERNELS = {(cross, adaptive): _strips_kernel(cross, adaptive) for cross in (False, True)
                  for adaptive in (False, True)}
