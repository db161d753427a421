"""Closed-form 2x2 algebra per pixel: the transition matrix, its eigenvalues,
and the driving-noise model of the generalized Gauss-Markov model
X(k+1) = Phi X(k) + G W(k).

With the paper's R_ij(l) = E[X_i(k) X_j(k+l)] (eq. 12), R(1) = E[X(k) X(k+1)']
= R(0) Phi', so Phi = R(1)' R(0)^-1. The paper's eq. 10, Phi = R(1) R(0)^-1,
holds only for R(1) defined the other way round, E[X(k+1) X(k)'] (the two
agree when R(1) is symmetric, as for the paper's LMS and RLS rows).

Stationary Sigma = R(0); Q = Sigma - Phi Sigma Phi' = G E[WW'] G' with
G = [[1, g12], [0, 1]] and E[WW'] = diag(s_wa, s_wb) (the UDU' factorisation):
g12 = Q12/Q22, s_wa = Q11 - Q12^2/Q22, s_wb = Q22; E[W] = G^-1 (I - Phi) E[X].
The classic diagonal model alpha = R(1)_11/R(0)_11, beta = R(1)_22/R(0)_22 is
fitted alongside.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

FLAG_SINGULAR = 1  # R(0) singular or ill-conditioned: no Phi (outputs 0)
FLAG_Q_NOT_PSD = 2  # Q indefinite: Phi inconsistent with stationarity
FLAG_UNSTABLE = 4  # spectral radius >= 1


@wp.func
def symmetric_condition(m: wp.mat22d) -> wp.float64:
    """Condition number of the symmetric part of m (inf if not positive definite)."""
    a = m[0, 0]
    b = wp.float64(0.5) * (m[0, 1] + m[1, 0])
    d = m[1, 1]
    half_tr = wp.float64(0.5) * (a + d)
    root = wp.sqrt(wp.max(half_tr * half_tr - (a * d - b * b), wp.float64(0.0)))
    lo = half_tr - root
    hi = half_tr + root
    if lo <= wp.float64(0.0):
        return wp.float64(1.0e300)
    return hi / lo


@wp.kernel
def fit_transition(
    r0: wp.array(dtype=wp.mat22d),
    r1: wp.array(dtype=wp.mat22d),
    mean: wp.array(dtype=wp.vec2d),
    max_condition: wp.float64,
    phi: wp.array(dtype=wp.mat22d),
    eigenvalues: wp.array(dtype=wp.vec4d),
    spectral_radius: wp.array(dtype=wp.float64),
    determinant: wp.array(dtype=wp.float64),
    q: wp.array(dtype=wp.mat22d),
    g12: wp.array(dtype=wp.float64),
    noise_var: wp.array(dtype=wp.vec2d),
    drive_mean: wp.array(dtype=wp.vec2d),
    diagonal: wp.array(dtype=wp.vec2d),
    flags: wp.array(dtype=wp.int32),
):
    """Fit the model per pixel; launch over N pixels (N = 1 for the array level).

    Args:
        r0, r1: correlations R(0), R(1), float64 2x2 (N,).
        mean: E[X] per pixel, float64 vec2 (N,).
        max_condition: R(0) with a larger condition number is flagged singular.
        phi: Phi = R(1)' R(0)^-1 (zero where flagged singular).
        eigenvalues: (re1, im1, re2, im2) of Phi, |lambda1| >= |lambda2|.
        spectral_radius, determinant: max |lambda| and det Phi.
        q, g12, noise_var, drive_mean: Q, G's g12, (s_wa, s_wb) and E[W].
        diagonal: (alpha, beta) of the classic diagonal model.
        flags: FLAG_* bits.
    """
    p = wp.tid()
    s = r0[p]
    flag = int(0)
    det_s = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
    f = wp.mat22d()
    if symmetric_condition(s) > max_condition or det_s <= wp.float64(0.0):
        flag = flag | 1
    else:
        inv = wp.mat22d(s[1, 1], -s[0, 1], -s[1, 0], s[0, 0]) / det_s
        f = wp.transpose(r1[p]) * inv
    phi[p] = f

    half_tr = wp.float64(0.5) * (f[0, 0] + f[1, 1])
    det_f = f[0, 0] * f[1, 1] - f[0, 1] * f[1, 0]
    disc = half_tr * half_tr - det_f
    ev = wp.vec4d()
    radius = wp.float64(0.0)
    if disc >= wp.float64(0.0):
        root = wp.sqrt(disc)
        l1 = half_tr + root
        l2 = half_tr - root
        if wp.abs(l2) > wp.abs(l1):
            t = l1
            l1 = l2
            l2 = t
        ev = wp.vec4d(l1, wp.float64(0.0), l2, wp.float64(0.0))
        radius = wp.abs(l1)
    else:
        root = wp.sqrt(-disc)
        ev = wp.vec4d(half_tr, root, half_tr, -root)
        radius = wp.sqrt(det_f)
    eigenvalues[p] = ev
    spectral_radius[p] = radius
    determinant[p] = det_f
    if radius >= wp.float64(1.0):
        flag = flag | 4

    qm = s - f * s * wp.transpose(f)
    qm = wp.float64(0.5) * (qm + wp.transpose(qm))
    q[p] = qm
    gq = wp.float64(0.0)
    wa = qm[0, 0]
    wb = qm[1, 1]
    if wb > wp.float64(0.0):
        gq = qm[0, 1] / wb
        wa = qm[0, 0] - qm[0, 1] * qm[0, 1] / wb
    if (flag & 1) == 0 and (wb <= wp.float64(0.0) or wa < wp.float64(0.0)):
        flag = flag | 2
    g12[p] = gq
    noise_var[p] = wp.vec2d(wa, wb)
    m = mean[p]
    v = m - f * m
    drive_mean[p] = wp.vec2d(v[0] - gq * v[1], v[1])

    alpha = wp.float64(0.0)
    beta = wp.float64(0.0)
    if s[0, 0] > wp.float64(0.0):
        alpha = r1[p][0, 0] / s[0, 0]
    if s[1, 1] > wp.float64(0.0):
        beta = r1[p][1, 1] / s[1, 1]
    diagonal[p] = wp.vec2d(alpha, beta)
    flags[p] = flag
