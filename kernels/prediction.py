"""A priori prediction error of the model (seed paper, eq. 15), per block.

Block k is the frames between the estimator's samples X^_{k-1} and X^_k. For
its frames n the prediction of the raw frame is H X^-_k = a^- T(n) + b^-, with
three priors from X^_{k-1}:

* generalized: X^- = m + Phi (X^_{k-1} - m);
* diagonal:    X^- = m + diag(alpha, beta) (X^_{k-1} - m);
* identity:    X^- = X^_{k-1} (persistence);

(m = 0 for the raw model, the centring mean otherwise). T(n) must not contain
the prior: it is the true irradiance when given, else the block's own
(non-causal) estimate, T(n) = (Y(n) - b^_k) / a^_k, which the estimator only
knows at the end of the block. So the frames' moments are accumulated per
pixel during the block (``accumulate_block_moments``) and the squared errors,
quadratic in Y and T, are formed from them when X^_k arrives
(``sum_block_prediction_error``), without keeping the frames.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

NUM_MOMENTS = 5  # sum y, sum y^2, sum t, sum t^2, sum y t
NUM_SUMS = 5  # sum e^2 generalized, diagonal, identity; sum y, sum y^2


@wp.kernel
def accumulate_block_moments(
    frames: wp.array(dtype=wp.float32),
    irradiance: wp.array(dtype=wp.float32),
    use_irradiance: int,
    moments: wp.array2d(dtype=wp.float64),
):
    """Add one frame to each pixel's block moments; launch over N pixels.

    Args:
        frames: the raw frame Y, float32 (N,), normalised units.
        irradiance: the true T, float32 (N,) (read only when
            ``use_irradiance`` is 1; pass ``frames`` otherwise).
        moments: float64 (N, 5): sum y, sum y^2, sum t, sum t^2, sum y t.
    """
    p = wp.tid()
    y = wp.float64(frames[p])
    moments[p, 0] = moments[p, 0] + y
    moments[p, 1] = moments[p, 1] + y * y
    if use_irradiance != 0:
        t = wp.float64(irradiance[p])
        moments[p, 2] = moments[p, 2] + t
        moments[p, 3] = moments[p, 3] + t * t
        moments[p, 4] = moments[p, 4] + y * t


@wp.func
def block_sse(n: wp.float64, sy: wp.float64, syy: wp.float64, st: wp.float64, stt: wp.float64, syt: wp.float64,
              a: wp.float64, b: wp.float64):
    """sum over the block of (y - a t - b)^2 from the moments."""
    return syy + a * a * stt + n * b * b - wp.float64(2.0) * (a * syt + b * sy - a * b * st)


@wp.kernel
def sum_block_prediction_error(
    moments: wp.array2d(dtype=wp.float64),
    count: wp.float64,
    use_irradiance: int,
    width: int,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    gain_prev: wp.array(dtype=wp.float32),
    offset_prev: wp.array(dtype=wp.float32),
    phi: wp.mat22d,
    diagonal: wp.vec2d,
    centre: wp.vec2d,
    sums: wp.array2d(dtype=wp.float64),
):
    """At the end of block k, add its squared prediction errors; launch over
    the B*H image rows. Resets the moments.

    Args:
        moments: float64 (N, 5) of ``accumulate_block_moments`` over the
            block's ``count`` frames; zeroed on return.
        use_irradiance: 1: T from the moments (the truth); 0: T(n) =
            (Y(n) - b^_k) / a^_k.
        width: W (pixels per row).
        gain, offset: X^_k = (a, b), float32 (N,).
        gain_prev, offset_prev: X^_{k-1}, float32 (N,).
        phi, diagonal, centre: the fitted model (module docstring).
        sums: float64 (rows, 5), per row: sum e^2 (generalized, diagonal,
            identity), sum y, sum y^2; added to.
    """
    r = wp.tid()
    n = count
    e_gen = wp.float64(0.0)
    e_diag = wp.float64(0.0)
    e_id = wp.float64(0.0)
    s_y = wp.float64(0.0)
    s_yy = wp.float64(0.0)
    for j in range(width):
        p = r * width + j
        sy = moments[p, 0]
        syy = moments[p, 1]
        st = moments[p, 2]
        stt = moments[p, 3]
        syt = moments[p, 4]
        if use_irradiance == 0:
            a = wp.float64(gain[p])
            b = wp.float64(offset[p])
            st = (sy - n * b) / a
            stt = (syy - wp.float64(2.0) * b * sy + n * b * b) / (a * a)
            syt = (syy - b * sy) / a
        x = wp.vec2d(wp.float64(gain_prev[p]), wp.float64(offset_prev[p]))
        d = x - centre
        g = centre + phi * d
        e_gen += block_sse(n, sy, syy, st, stt, syt, g[0], g[1])
        e_diag += block_sse(n, sy, syy, st, stt, syt, centre[0] + diagonal[0] * d[0], centre[1] + diagonal[1] * d[1])
        e_id += block_sse(n, sy, syy, st, stt, syt, x[0], x[1])
        s_y += sy
        s_yy += syy
        for i in range(5):
            moments[p, i] = wp.float64(0.0)
    sums[r, 0] = sums[r, 0] + e_gen
    sums[r, 1] = sums[r, 1] + e_diag
    sums[r, 2] = sums[r, 2] + e_id
    sums[r, 3] = sums[r, 3] + s_y
    sums[r, 4] = sums[r, 4] + s_yy
