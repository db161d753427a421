"""RLS NUC step (Torres, San Martin, Torres; CIARP 2005/2006), per pixel.

A 2-tap RLS on theta = [g, o] with regressor phi = [y, 1] and desired value d,
the spatially low-pass filtered corrected frame (kernels/filters.py):

    Pphi = P phi,   den = lambda + phi' P phi,   k = Pphi / den
    e = d - theta' phi,   theta <- theta + k e,   P <- (P - k phi' P) / lambda

P is symmetric; it is stored as 3 floats per pixel (p11, p12, p22).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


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
        p_min, p_max: bounds of the diagonal of P (see the guard below).
        gain, offset, p11, p12, p22: the state, float32 (B*H*W,) each,
            updated in place (a pixel's update reads only its own state).
    """
    p = wp.tid()
    i = (p / width) % height
    # column pass of the separable low-pass filter
    lo = wp.max(-radius, -i)
    hi = wp.min(radius, height - 1 - i)
    total = float(0.0)
    norm = float(0.0)
    for t in range(lo, hi + 1):
        w = weights[t + radius]
        total += w * desired_rows[p + t * width]
        norm += w
    d = total / norm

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
    n11 = wp.clamp((a11 - q1 * q1 / den) * inv_lambda, p_min, p_max)
    n22 = wp.clamp((a22 - q2 * q2 / den) * inv_lambda, p_min, p_max)
    bound = wp.sqrt(n11 * n22) * 0.999999
    n12 = wp.clamp((a12 - q1 * q2 / den) * inv_lambda, -bound, bound)

    gain[p] = g
    offset[p] = o
    p11[p] = n11
    p12[p] = n12
    p22[p] = n22
