"""Kalman filter of the detector parameters X = [a, b] over blocks (issue 11).

Model per pixel (Phi, Q, m and the irradiance range are those of the pixel's
image of the batch): X_k - m = Phi (X_{k-1} - m) + w_k, Cov w = Q. Observation of
block k (L frames, mean ybar and unbiased variance s^2 from the statistical
method's block moments, kernels/block_stats.py):

    z = [sqrt(s^2 - s_v^2)/s_T, ybar] = H X + r,   H = [[1, 0], [Tbar, 1]],
    R = diag(R11, (a^2 s_T^2 + s_v^2)/L),   R11 = Var s^2 / (4 a^2 s_T^4)

with Tbar = (Tmin + Tmax)/2, s_T^2 = (Tmax - Tmin)^2/12 and a from the
prediction (docs/kalman.md derives R). Per block: predict X- = m + Phi (X^ - m),
P- = Phi P Phi' + Q; update K = P- H' (H P- H' + R)^-1, X^ = X- + K (z - H X-),
P = (I - K H) P- (I - K H)' + K R K' (Joseph form).

The state is float32 (a, b and the 3 numbers of the symmetric P); the 2x2
predict/update algebra runs in float64, with two float64 divisions per pixel
(1/det S and the image's 1/s_T^2; the rest are multiplications by the host's
1/L and 1/(L - 1)). The observation z1 (a square root of float32 moments), the
scale of R11 and the correction 1/a are float32, the precision of their
inputs and outputs (float64 division and square root cost the GPU as much as
the block end's memory traffic). P stays symmetric positive definite: it is
stored as its 3 distinct entries (symmetric by construction; the Joseph form
is symmetrised before storing), its diagonal is floored at P_FLOOR and its
off-diagonal shrunk so that det P >= DET_FLOOR * Paa * Pbb.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

P_FLOOR = 1e-30
DET_FLOOR = 1e-6
TWELFTH = 1.0 / 12.0  # float64 in a kernel as wp.float64(TWELFTH) (a literal 1.0 / 12.0 there is float32)
# columns of the per-image model array of ``update_kalman_block``
MODEL_SIZE = 9


@wp.kernel
def update_kalman_block(
    inv_count: wp.float64,
    inv_count_m1: wp.float64,
    image_pixels: int,
    t_min: wp.array(dtype=wp.float32),
    t_max: wp.array(dtype=wp.float32),
    noise_var: float,
    min_gain: float,
    predicted: int,
    model: wp.array2d(dtype=wp.float64),
    shift: wp.array(dtype=wp.float32),
    mean: wp.array(dtype=wp.float32),
    m2: wp.array(dtype=wp.float32),
    detector_gain: wp.array(dtype=wp.float32),
    detector_offset: wp.array(dtype=wp.float32),
    p_aa: wp.array(dtype=wp.float32),
    p_ab: wp.array(dtype=wp.float32),
    p_bb: wp.array(dtype=wp.float32),
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    invalid: wp.array(dtype=wp.int32),
    slot: int,
    invalid_counts: wp.array(dtype=wp.int32),
):
    """Predict and update one block's estimate. Launch over B*H*W.

    Args:
        inv_count, inv_count_m1: 1/L and 1/(L - 1) of the block's L >= 2
            frames; image_pixels, t_min, t_max (per image of the batch),
            noise_var, min_gain, slot, invalid_counts: as
            ``block_stats.finish_block``.
        predicted: 1: the correction is that of the next block's a priori
            estimate m + Phi (X^ - m) (causal: the frames of block k+1 are
            corrected before their own update); 0: of X^ itself.
        model: the model of each image (array-wide over its pixels), float64
            (B, MODEL_SIZE): phi_aa, phi_ab, phi_ba, phi_bb, q_aa, q_ab, q_bb,
            m_a, m_b (``MODEL_SIZE`` columns; pixel i belongs to image
            i // image_pixels).
        shift, mean, m2: block moments (``block_stats.accumulate_moments``).
        detector_gain, detector_offset: X^ = [a, b], in/out.
        p_aa, p_ab, p_bb: its covariance P, in/out.
        gain, offset: the correction 1/a, -b/a of X^ or of its prediction
            (``predicted``), out.
        invalid: 1 where s^2 <= s_v^2 or the observed gain <= min_gain: the
            pixel keeps the prediction (X-, P-).
    """
    i = wp.tid()
    image = i // image_pixels
    phi_aa = model[image, 0]
    phi_ab = model[image, 1]
    phi_ba = model[image, 2]
    phi_bb = model[image, 3]
    m_a = model[image, 7]
    m_b = model[image, 8]
    t_lo = wp.float64(t_min[image])
    t_hi = wp.float64(t_max[image])
    one = wp.float64(1.0)
    half = wp.float64(0.5)
    zero = wp.float64(0.0)
    # predict
    da = wp.float64(detector_gain[i]) - m_a
    db = wp.float64(detector_offset[i]) - m_b
    xa = m_a + phi_aa * da + phi_ab * db
    xb = m_b + phi_ba * da + phi_bb * db
    pa = wp.float64(p_aa[i])
    pc = wp.float64(p_ab[i])
    pb = wp.float64(p_bb[i])
    # Phi P: rows (u00, u01), (u10, u11); then (Phi P) Phi'
    u00 = phi_aa * pa + phi_ab * pc
    u01 = phi_aa * pc + phi_ab * pb
    u10 = phi_ba * pa + phi_bb * pc
    u11 = phi_ba * pc + phi_bb * pb
    ma = u00 * phi_aa + u01 * phi_ab + model[image, 4]
    mc = half * ((u00 * phi_ba + u01 * phi_bb) + (u10 * phi_aa + u11 * phi_ab)) + model[image, 5]
    mb = u10 * phi_ba + u11 * phi_bb + model[image, 6]
    # observation: s_T^2 = (Tmax - Tmin)^2 / 12, z1 = sqrt(max(s^2 - s_v^2, 0) / s_T^2)
    width = t_hi - t_lo
    st2 = width * width * wp.float64(TWELFTH)
    inv_st2 = wp.float64(12.0) / (width * width)
    tbar = half * (t_lo + t_hi)
    nv = wp.float64(noise_var)
    signal = wp.float64(m2[i]) * inv_count_m1 - nv
    ybar = wp.float64(shift[i]) + wp.float64(mean[i])
    z1 = wp.float64(wp.sqrt(wp.float32(wp.max(signal, zero) * inv_st2)))
    bad = 1
    oa = xa
    ob = xb
    oaa = ma
    oab = mc
    obb = mb
    if signal > zero and z1 > wp.float64(min_gain) and wp.isfinite(z1) and wp.isfinite(ybar):
        bad = 0
        a = wp.max(xa, wp.float64(min_gain))
        su2 = a * a * st2
        var_y = su2 + nv
        var_s2 = (wp.float64(0.8) * su2 * su2 + wp.float64(4.0) * su2 * nv + wp.float64(2.0) * nv * nv) * inv_count \
            + wp.float64(2.0) * var_y * var_y * inv_count * inv_count_m1
        # R11 = Var s^2 / (4 a^2 s_T^4); 1/a^2 in float32 (a >= min_gain)
        r1 = var_s2 * wp.float64(0.25) * inv_st2 * inv_st2 * wp.float64(1.0 / wp.float32(a * a))
        r2 = var_y * inv_count
        # H P- = [[ma, mc], [tbar ma + mc, tbar mc + mb]]; S = H P- H' + R
        hp10 = tbar * ma + mc
        hp11 = tbar * mc + mb
        s00 = ma + r1
        s01 = hp10
        s11 = tbar * hp10 + hp11 + r2
        inv_det = one / (s00 * s11 - s01 * s01)
        # K = P- H' S^-1, P- H' = (H P-)' = [[ma, hp10], [mc, hp11]]
        i00 = s11 * inv_det
        i01 = -s01 * inv_det
        i11 = s00 * inv_det
        k00 = ma * i00 + hp10 * i01
        k01 = ma * i01 + hp10 * i11
        k10 = mc * i00 + hp11 * i01
        k11 = mc * i01 + hp11 * i11
        e1 = z1 - xa
        e2 = ybar - (tbar * xa + xb)
        oa = xa + k00 * e1 + k01 * e2
        ob = xb + k10 * e1 + k11 * e2
        # Joseph form: A = I - K H = [[1 - k00 - k01 tbar, -k01], [-k10 - k11 tbar, 1 - k11]]
        a00 = one - k00 - k01 * tbar
        a01 = -k01
        a10 = -k10 - k11 * tbar
        a11 = one - k11
        v00 = a00 * ma + a01 * mc
        v01 = a00 * mc + a01 * mb
        v10 = a10 * ma + a11 * mc
        v11 = a10 * mc + a11 * mb
        oaa = v00 * a00 + v01 * a01 + k00 * k00 * r1 + k01 * k01 * r2
        oab = half * ((v00 * a10 + v01 * a11) + (v10 * a00 + v11 * a01)) + k00 * k10 * r1 + k01 * k11 * r2
        obb = v10 * a10 + v11 * a11 + k10 * k10 * r1 + k11 * k11 * r2
    if not (wp.isfinite(oa) and wp.isfinite(ob) and wp.isfinite(oaa) and wp.isfinite(oab) and wp.isfinite(obb)):
        oa = xa  # a non-finite update keeps the prediction, as an invalid block does
        ob = xb
        oaa = ma
        oab = mc
        obb = mb
        bad = 1
    # keep P symmetric positive definite in float32: |Pab| <= sqrt((1 - DET_FLOOR) Paa Pbb)
    oaa = wp.max(oaa, wp.float64(P_FLOOR))
    obb = wp.max(obb, wp.float64(P_FLOOR))
    bound = (one - wp.float64(DET_FLOOR)) * oaa * obb
    if oab * oab > bound:  # rare: the square root only here
        oab = wp.sign(oab) * wp.sqrt(bound)
    detector_gain[i] = wp.float32(oa)
    detector_offset[i] = wp.float32(ob)
    p_aa[i] = wp.float32(oaa)
    p_ab[i] = wp.float32(oab)
    p_bb[i] = wp.float32(obb)
    ca = oa
    cb = ob
    if predicted != 0:
        ca = m_a + phi_aa * (oa - m_a) + phi_ab * (ob - m_b)
        cb = m_b + phi_ba * (oa - m_a) + phi_bb * (ob - m_b)
    g = 1.0 / wp.float32(wp.max(ca, wp.float64(min_gain)))
    gain[i] = g
    offset[i] = -wp.float32(cb) * g
    invalid[i] = bad
    if bad != 0:
        wp.atomic_add(invalid_counts, slot + image, 1)
