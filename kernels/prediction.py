"""A priori prediction error of the model (seed paper, eq. 15).

For the frames n of block k the prediction of the raw frame is
H X^-_k = a^- T(n) + b^-, with X^-_k = m + Phi (X^_{k-1} - m) (m = 0 for the
raw model, the centring mean otherwise), once for the generalized Phi and
once for the diagonal one.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def predict_parameters(
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    phi: wp.mat22d,
    diagonal: wp.vec2d,
    centre: wp.vec2d,
    gain_prior: wp.array(dtype=wp.float32),
    offset_prior: wp.array(dtype=wp.float32),
    gain_prior_diagonal: wp.array(dtype=wp.float32),
    offset_prior_diagonal: wp.array(dtype=wp.float32),
):
    """X^- = m + Phi (X - m) per pixel for both models; arrays float32 (N,)."""
    p = wp.tid()
    d = wp.vec2d(wp.float64(gain[p]), wp.float64(offset[p])) - centre
    g = centre + phi * d
    gain_prior[p] = wp.float32(g[0])
    offset_prior[p] = wp.float32(g[1])
    gain_prior_diagonal[p] = wp.float32(centre[0] + diagonal[0] * d[0])
    offset_prior_diagonal[p] = wp.float32(centre[1] + diagonal[1] * d[1])


@wp.kernel
def sum_prediction_error_rows(
    frames: wp.array(dtype=wp.float32),
    irradiance: wp.array(dtype=wp.float32),
    width: int,
    gain_prior: wp.array(dtype=wp.float32),
    offset_prior: wp.array(dtype=wp.float32),
    gain_prior_diagonal: wp.array(dtype=wp.float32),
    offset_prior_diagonal: wp.array(dtype=wp.float32),
    sums: wp.array(dtype=wp.float64),
):
    """Per image row r (launch over B*H rows), adds to sums[4r..4r+3]:
    sum e^2 (generalized), sum e^2 (diagonal), sum y, sum y^2; frames and
    irradiance (the T(n) of H) float32 (B*H*W,) for one frame."""
    r = wp.tid()
    row = r * width
    e_gen = wp.float64(0.0)
    e_diag = wp.float64(0.0)
    s_y = wp.float64(0.0)
    s_yy = wp.float64(0.0)
    for j in range(width):
        p = row + j
        y = frames[p]
        t = irradiance[p]
        eg = wp.float64(y - (gain_prior[p] * t + offset_prior[p]))
        ed = wp.float64(y - (gain_prior_diagonal[p] * t + offset_prior_diagonal[p]))
        e_gen += eg * eg
        e_diag += ed * ed
        s_y += wp.float64(y)
        s_yy += wp.float64(y) * wp.float64(y)
    sums[4 * r] = sums[4 * r] + e_gen
    sums[4 * r + 1] = sums[4 * r + 1] + e_diag
    sums[4 * r + 2] = sums[4 * r + 2] + s_y
    sums[4 * r + 3] = sums[4 * r + 3] + s_yy
