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
``eta = step / (1 + var)``, ``var`` is the variance of the raw frame over the
window plus the centre.

Two kernels compute the same step (a test holds them to each other and to
NumPy):

* ``update_lms_pixels``: one thread per pixel, any radius. Coalesced on CUDA.
* ``update_lms_rows``: one thread per image row walking along it with a
  sliding 3-column window, radius 1 only. Warp's CPU backend runs a launch as
  one serial loop, so recomputing the 9 neighbours per pixel costs 3x the
  loads; sliding column sums compute each column of 3 once.
"""

import warp as wp

wp.set_module_options({"enable_backward": False, "optimization_level": 3})


@wp.func
def in_window(di: int, dj: int, cross: int) -> bool:
    if cross != 0:
        return (di == 0) != (dj == 0)
    return True


@wp.func
def adapted_step(step: float, adaptive: int, sum_y: float, sum_yy: float, count: float) -> float:
    if adaptive == 0:
        return step
    mean_y = sum_y / count
    var_y = wp.max(sum_yy / count - mean_y * mean_y, 0.0)
    return step / (1.0 + var_y)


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
        adaptive: non-zero for eta / (1 + local variance of the raw frame).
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
    eta = adapted_step(step, adaptive, sum_y, sum_yy, n_var)
    err = x - total / wp.max(count, 1.0)
    gain_out[p] = g - eta * err * y
    offset_out[p] = o - eta * err
    corrected[frame_offset + p] = x


@wp.kernel
def update_lms_rows(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    gain_in: wp.array(dtype=wp.float32),
    offset_in: wp.array(dtype=wp.float32),
    height: int,
    width: int,
    cross: int,
    step: float,
    adaptive: int,
    gain_out: wp.array(dtype=wp.float32),
    offset_out: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
):
    """The same step as ``update_lms_pixels`` with radius 1, one thread per
    image row; launch over B*H. Arguments as in ``update_lms_pixels``."""
    r = wp.tid()
    i = r % height
    row = r * width
    f = frame_offset
    # rows above/below, clamped to this row with weight 0 at the image edge
    up = row
    w_up = float(0.0)
    if i > 0:
        up = row - width
        w_up = 1.0
    dn = row
    w_dn = float(0.0)
    if i < height - 1:
        dn = row + width
        w_dn = 1.0
    rows_in = 1.0 + w_up + w_dn

    # column j-1 ("prev"), j ("cur"), j+1 ("next"): centre-row raw/state and
    # 3-row sums of x, y, y^2
    y_cur = frames[f + row]
    g_cur = gain_in[row]
    o_cur = offset_in[row]
    x_cur = g_cur * y_cur + o_cur
    yu = frames[f + up]
    yd = frames[f + dn]
    c_cur = x_cur + w_up * (gain_in[up] * yu + offset_in[up]) + w_dn * (gain_in[dn] * yd + offset_in[dn])
    cy_cur = y_cur + w_up * yu + w_dn * yd
    cyy_cur = y_cur * y_cur + w_up * yu * yu + w_dn * yd * yd
    c_prev = float(0.0)
    cy_prev = float(0.0)
    cyy_prev = float(0.0)
    x_prev = float(0.0)
    y_prev = float(0.0)
    w_prev = float(0.0)

    for j in range(width):
        p = row + j
        y_next = float(0.0)
        g_next = float(0.0)
        o_next = float(0.0)
        x_next = float(0.0)
        c_next = float(0.0)
        cy_next = float(0.0)
        cyy_next = float(0.0)
        w_next = float(0.0)
        if j + 1 < width:
            k = j + 1
            y_next = frames[f + p + 1]
            g_next = gain_in[p + 1]
            o_next = offset_in[p + 1]
            x_next = g_next * y_next + o_next
            yu = frames[f + up + k]
            yd = frames[f + dn + k]
            c_next = x_next + w_up * (gain_in[up + k] * yu + offset_in[up + k]) + w_dn * (gain_in[dn + k] * yd + offset_in[dn + k])
            if adaptive != 0:
                cy_next = y_next + w_up * yu + w_dn * yd
                cyy_next = y_next * y_next + w_up * yu * yu + w_dn * yd * yd
            w_next = 1.0

        total = float(0.0)
        count = float(0.0)
        eta = step
        if cross == 0:
            total = c_prev + c_cur + c_next
            count = rows_in * (w_prev + 1.0 + w_next)
            eta = adapted_step(step, adaptive, cy_prev + cy_cur + cy_next, cyy_prev + cyy_cur + cyy_next, count)
        else:
            total = x_prev + x_next + (c_cur - x_cur)
            count = rows_in - 1.0 + w_prev + w_next
            eta = adapted_step(step, adaptive, cy_cur + y_prev + y_next, cyy_cur + y_prev * y_prev + y_next * y_next, count + 1.0)

        err = x_cur - total / count
        gain_out[p] = g_cur - eta * err * y_cur
        offset_out[p] = o_cur - eta * err
        corrected[f + p] = x_cur

        c_prev = c_cur
        cy_prev = cy_cur
        cyy_prev = cyy_cur
        x_prev = x_cur
        y_prev = y_cur
        w_prev = 1.0
        c_cur = c_next
        cy_cur = cy_next
        cyy_cur = cyy_next
        x_cur = x_next
        y_cur = y_next
        g_cur = g_next
        o_cur = o_next
