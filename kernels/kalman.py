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
the block end's memory traffic).

The kernel is plain C++ (a ``wp.func_native`` snippet, so the same code runs,
and is tested, on the CPU backend): 4 consecutive pixels per thread, each
array moved with one 16-byte load or store, all loads issued before the
arithmetic. With ~90 registers a thread (2 blocks of 256 threads per SM on an
H100) one pixel per thread keeps too few bytes in flight to fill the memory
pipe. P stays symmetric positive definite: it is
stored as its 3 distinct entries (symmetric by construction; the Joseph form
is symmetrised before storing), its diagonal is floored at P_FLOOR and its
off-diagonal shrunk so that det P >= DET_FLOOR * Paa * Pbb.
"""

import warp as wp

from .strips import VECTOR_CPP

wp.set_module_options({"enable_backward": False})

P_FLOOR = 1e-30
DET_FLOOR = 1e-6
# columns of the per-image model array of ``update_kalman_block``
MODEL_SIZE = 9

KALMAN_X4_CPP = VECTOR_CPP + r"""
    struct alignas(16) I4 { int v[4]; };
    const long n = (long)shift.shape[0], p0 = 4 * (long)thread;
    // 16-byte accesses where the thread's 4 pixels are in range and every array is aligned (the
    // estimator's own allocations are); else one pixel at a time, the tail repeating the last pixel
    const unsigned long long misaligned = ((unsigned long long)shift.data | (unsigned long long)mean.data
        | (unsigned long long)m2.data | (unsigned long long)detector_gain.data
        | (unsigned long long)detector_offset.data | (unsigned long long)p_aa.data | (unsigned long long)p_ab.data
        | (unsigned long long)p_bb.data | (unsigned long long)gain.data | (unsigned long long)offset.data
        | (unsigned long long)invalid.data) & 15ull;
    const bool vec = p0 + 4 <= n && misaligned == 0;
    auto at = [&](int c) { return p0 + c < n ? p0 + c : n - 1; };
    auto ld4 = [&](const float* a) {
        F4 r;
        if (vec) r = ld(a + p0);
        else for (int c = 0; c < 4; ++c) r.v[c] = a[at(c)];
        return r;
    };
    const F4 sh = ld4(shift.data), mu = ld4(mean.data), sq = ld4(m2.data), ga = ld4(detector_gain.data),
             gb = ld4(detector_offset.data), qa = ld4(p_aa.data), qc = ld4(p_ab.data), qb = ld4(p_bb.data);
    F4 out_a, out_b, out_paa, out_pab, out_pbb, out_g, out_o;
    I4 out_bad;
    long images[4];
    const double nv = (double)noise_var, min_a = (double)min_gain;
#pragma unroll
    for (int c = 0; c < 4; ++c) {
        const long image = at(c) / (long)image_pixels;
        images[c] = image;
        const double* md = (const double*)((const char*)model.data + image * (long)model.strides[0]);
        const double phi_aa = md[0], phi_ab = md[1], phi_ba = md[2], phi_bb = md[3];
        const double m_a = md[7], m_b = md[8];
        const double t_lo = (double)t_min.data[image], t_hi = (double)t_max.data[image];
        // predict: X- = m + Phi (X^ - m), P- = Phi P Phi' + Q (symmetrised)
        const double da = (double)ga.v[c] - m_a, db = (double)gb.v[c] - m_b;
        const double xa = m_a + phi_aa * da + phi_ab * db, xb = m_b + phi_ba * da + phi_bb * db;
        const double pa = (double)qa.v[c], pc = (double)qc.v[c], pb = (double)qb.v[c];
        const double u00 = phi_aa * pa + phi_ab * pc, u01 = phi_aa * pc + phi_ab * pb;
        const double u10 = phi_ba * pa + phi_bb * pc, u11 = phi_ba * pc + phi_bb * pb;
        const double ma = u00 * phi_aa + u01 * phi_ab + md[4];
        const double mc = 0.5 * ((u00 * phi_ba + u01 * phi_bb) + (u10 * phi_aa + u11 * phi_ab)) + md[5];
        const double mb = u10 * phi_ba + u11 * phi_bb + md[6];
        // observation: s_T^2 = (Tmax - Tmin)^2 / 12, z1 = sqrt(max(s^2 - s_v^2, 0) / s_T^2)
        const double width = t_hi - t_lo;
        const double st2 = width * width * (1.0 / 12.0), inv_st2 = 12.0 / (width * width);
        const double tbar = 0.5 * (t_lo + t_hi);
        const double signal = (double)sq.v[c] * inv_count_m1 - nv;
        const double ybar = (double)sh.v[c] + (double)mu.v[c];
        const double z1 = (double)wp::sqrt((float)((signal > 0.0 ? signal : 0.0) * inv_st2));
        int bad = 1;
        double oa = xa, ob = xb, oaa = ma, oab = mc, obb = mb;
        if (signal > 0.0 && z1 > min_a && wp::isfinite(z1) && wp::isfinite(ybar)) {
            bad = 0;
            const double a = xa > min_a ? xa : min_a;
            const double su2 = a * a * st2, var_y = su2 + nv;
            const double var_s2 = (0.8 * su2 * su2 + 4.0 * su2 * nv + 2.0 * nv * nv) * inv_count
                                  + 2.0 * var_y * var_y * inv_count * inv_count_m1;
            // R11 = Var s^2 / (4 a^2 s_T^4), 1/a^2 in float32 (a >= min_gain); R22 = Var y / L
            const double r1 = var_s2 * 0.25 * inv_st2 * inv_st2 * (double)(1.0f / (float)(a * a));
            const double r2 = var_y * inv_count;
            // H P- = [[ma, mc], [hp10, hp11]]; S = H P- H' + R
            const double hp10 = tbar * ma + mc, hp11 = tbar * mc + mb;
            const double s00 = ma + r1, s01 = hp10, s11 = tbar * hp10 + hp11 + r2;
            const double inv_det = 1.0 / (s00 * s11 - s01 * s01);
            const double i00 = s11 * inv_det, i01 = -s01 * inv_det, i11 = s00 * inv_det;
            // K = P- H' S^-1 with P- H' = [[ma, hp10], [mc, hp11]]
            const double k00 = ma * i00 + hp10 * i01, k01 = ma * i01 + hp10 * i11;
            const double k10 = mc * i00 + hp11 * i01, k11 = mc * i01 + hp11 * i11;
            const double e1 = z1 - xa, e2 = ybar - (tbar * xa + xb);
            oa = xa + k00 * e1 + k01 * e2;
            ob = xb + k10 * e1 + k11 * e2;
            // Joseph form with A = I - K H = [[1 - k00 - k01 tbar, -k01], [-k10 - k11 tbar, 1 - k11]]
            const double a00 = 1.0 - k00 - k01 * tbar, a01 = -k01, a10 = -k10 - k11 * tbar, a11 = 1.0 - k11;
            const double v00 = a00 * ma + a01 * mc, v01 = a00 * mc + a01 * mb;
            const double v10 = a10 * ma + a11 * mc, v11 = a10 * mc + a11 * mb;
            oaa = v00 * a00 + v01 * a01 + k00 * k00 * r1 + k01 * k01 * r2;
            oab = 0.5 * ((v00 * a10 + v01 * a11) + (v10 * a00 + v11 * a01)) + k00 * k10 * r1 + k01 * k11 * r2;
            obb = v10 * a10 + v11 * a11 + k10 * k10 * r1 + k11 * k11 * r2;
        }
        if (!(wp::isfinite(oa) && wp::isfinite(ob) && wp::isfinite(oaa) && wp::isfinite(oab) && wp::isfinite(obb))) {
            oa = xa; ob = xb; oaa = ma; oab = mc; obb = mb;  // a non-finite update keeps the prediction
            bad = 1;
        }
        // P symmetric positive definite in float32: |Pab| <= sqrt((1 - DET_FLOOR) Paa Pbb)
        oaa = oaa > P_FLOOR ? oaa : P_FLOOR;
        obb = obb > P_FLOOR ? obb : P_FLOOR;
        const double bound = (1.0 - DET_FLOOR) * oaa * obb;
        if (oab * oab > bound) oab = oab > 0.0 ? wp::sqrt(bound) : -wp::sqrt(bound);  // rare
        double ca = oa, cb = ob;
        if (predicted) {
            ca = m_a + phi_aa * (oa - m_a) + phi_ab * (ob - m_b);
            cb = m_b + phi_ba * (oa - m_a) + phi_bb * (ob - m_b);
        }
        const float g = 1.0f / (float)(ca > min_a ? ca : min_a);
        out_a.v[c] = (float)oa; out_b.v[c] = (float)ob;
        out_paa.v[c] = (float)oaa; out_pab.v[c] = (float)oab; out_pbb.v[c] = (float)obb;
        out_g.v[c] = g; out_o.v[c] = -(float)cb * g;
        out_bad.v[c] = bad;
    }
    if (vec) {
        *reinterpret_cast<F4*>(detector_gain.data + p0) = out_a;
        *reinterpret_cast<F4*>(detector_offset.data + p0) = out_b;
        *reinterpret_cast<F4*>(p_aa.data + p0) = out_paa;
        *reinterpret_cast<F4*>(p_ab.data + p0) = out_pab;
        *reinterpret_cast<F4*>(p_bb.data + p0) = out_pbb;
        *reinterpret_cast<F4*>(gain.data + p0) = out_g;
        *reinterpret_cast<F4*>(offset.data + p0) = out_o;
        *reinterpret_cast<I4*>(invalid.data + p0) = out_bad;
    } else {
        for (int c = 0; c < 4 && p0 + c < n; ++c) {
            const long p = p0 + c;
            detector_gain.data[p] = out_a.v[c]; detector_offset.data[p] = out_b.v[c];
            p_aa.data[p] = out_paa.v[c]; p_ab.data[p] = out_pab.v[c]; p_bb.data[p] = out_pbb.v[c];
            gain.data[p] = out_g.v[c]; offset.data[p] = out_o.v[c]; invalid.data[p] = out_bad.v[c];
        }
    }
    for (int c = 0; c < 4 && p0 + c < n; ++c)  // few pixels are invalid: the atomics rarely collide
        if (out_bad.v[c]) wp::atomic_add(invalid_counts.data + slot + images[c], 1);
""".replace("DET_FLOOR", repr(DET_FLOOR)).replace("P_FLOOR", repr(P_FLOOR))


@wp.func_native(KALMAN_X4_CPP)
def kalman_x4_cpp(
    inv_count: wp.float64,
    inv_count_m1: wp.float64,
    image_pixels: int,
    t_min: wp.array(dtype=wp.float32),
    t_max: wp.array(dtype=wp.float32),
    noise_var: float,
    min_gain: float,
    predicted: int,
    model: wp.array2d(dtype=wp.float64),
    thread: int,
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
): ...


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
    """Predict and update one block's estimate, 4 pixels per thread: launch
    over ceil(B*H*W / 4) (``launch_size``).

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
        shift, mean, m2: block moments (``block_stats.accumulate_moments``),
            float32 (B*H*W,).
        detector_gain, detector_offset: X^ = [a, b], float32 (B*H*W,), in/out.
        p_aa, p_ab, p_bb: its covariance P, float32 (B*H*W,), in/out.
        gain, offset: the correction 1/a, -b/a of X^ or of its prediction
            (``predicted``), float32 (B*H*W,), out.
        invalid: int32 (B*H*W,), out: 1 where s^2 <= s_v^2, the observed gain
            <= min_gain or the update is not finite: the pixel keeps the
            prediction (X-, P-).
    """
    kalman_x4_cpp(inv_count, inv_count_m1, image_pixels, t_min, t_max, noise_var, min_gain, predicted, model, wp.tid(),
                  shift, mean, m2, detector_gain, detector_offset, p_aa, p_ab, p_bb, gain, offset, invalid, slot,
                  invalid_counts)


def launch_size(num_pixels: int) -> int:
    """Threads of an ``update_kalman_block`` launch over ``num_pixels`` pixels."""
    return (num_pixels + 3) // 4
