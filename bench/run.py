"""Kernel microbenchmarks of nuc-warp.

    python bench/run.py [--device DEV] [--case NAME ...] [--size B H W ...] [--quick] [--json OUT]

Each case times one estimator step (one frame of a batch of B sequences of
H x W; the block-statistics case runs 16 frames per launch and reports the
time per frame) after warm-up, with the device synchronised outside the timed region
and the launches of one repetition back to back. Figures are reported as
Mpixel*frames/s, effective bandwidth (the bytes the step must move, stated per
case) and ratios to the NumPy implementation of the same update measured in
the same run on the same machine (and to PyTorch eager on CUDA when torch is
importable). Every time is reported as min/median/max over the repetitions
(the best alone hides the spread of a noisy machine), and every report names
its provenance: the exact command, the host CPU model and core count, the GPU,
the versions and the date.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import warp as wp  # noqa: E402

wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING

from nuc_warp.estimator import to_device_frames  # noqa: E402
from nuc_warp.kalman import KalmanEstimator, stationary_model_covariance  # noqa: E402
from nuc_warp.lms import LMSEstimator  # noqa: E402
from nuc_warp.model import CorrelationAccumulator  # noqa: E402
from nuc_warp.reference import lms_step_fast, mean_constraint, rls_step  # noqa: E402
from nuc_warp.rls import RLSEstimator, filter_taps  # noqa: E402
from nuc_warp.statistical import StatisticalEstimator  # noqa: E402

DEFAULT_SIZES = [(1, 512, 640), (16, 512, 640)]
QUICK_SIZES = [(1, 512, 640)]


def repeat_times(fn, repeats: int, inner: int, sync=lambda: None) -> np.ndarray:
    """Per repetition, the mean time of ``inner`` back-to-back calls, s
    (float64 (repeats,)); one untimed call first."""
    fn()
    sync()
    times = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        sync()
        times.append((time.perf_counter() - t0) / inner)
    return np.asarray(times)


def best_time(fn, repeats: int, inner: int, sync=lambda: None) -> float:
    """Best over ``repeats`` of the mean time of ``inner`` back-to-back calls, s."""
    return float(repeat_times(fn, repeats, inner, sync).min())


def spread(times: np.ndarray, scale: float = 1e3) -> dict:
    """min/median/max of repetition times, in ms by default."""
    return {"min": float(times.min()) * scale, "median": float(np.median(times)) * scale,
            "max": float(times.max()) * scale, "repeats": int(times.size)}


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), else the platform's word for it."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance(dev) -> dict:
    """Where a result comes from: the exact command, host CPU, GPU, versions."""
    return {"command": " ".join(["python", *sys.argv]), "cpu": cpu_model(), "cpu_count": os.cpu_count(),
            "device": str(dev), "device_name": dev.name if dev.is_cuda else cpu_model(),
            "warp": wp.__version__, "numpy": np.__version__, "python": platform.python_version(),
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


class Case:
    """A benchmark case: ``warp_step`` and ``numpy_step`` do one frame."""

    name = "case"
    bytes_per_pixel = 0  # bytes a step must move per pixel (reads + writes)
    frames_per_call = 1  # frames one warp_step call processes
    numpy_frames_per_call = 1  # frames one numpy_step call processes
    calls_per_period = 1  # warp_step calls of one period of its work (the timed runs hold whole periods)

    def __init__(self, device, batch, height, width, rng):
        self.device = wp.get_device(device)
        self.shape = (batch, height, width)

    def random_frames(self, rng, frames: int | None = None) -> np.ndarray:
        """Frames uniform in [0.2, 0.8], float32 (B, H, W) (or (frames, B, H,
        W)), put on the device as the Warp step's input ``self.frames`` with
        its output buffer ``self.corrected``; returns them."""
        y = rng.uniform(0.2, 0.8, self.shape if frames is None else (frames, *self.shape)).astype(np.float32)
        self.frames = to_device_frames(y, self.device)
        self.corrected = wp.empty_like(self.frames)
        return y

    def warp_step(self):
        """One step of the case's estimator ``self.est`` over ``self.frames``."""
        self.est.step(self.frames, 0, self.corrected)

    def torch_arrays(self, *arrays):
        """``arrays`` as torch tensors on the case's device, copied on the first
        call only (torch_step's state then lives in them)."""
        if not hasattr(self, "_torch"):
            import torch

            self._torch = [torch.from_numpy(a).to(str(self.device)) for a in arrays]
        return self._torch


class LMSCase(Case):
    """LMS step, 3x3 box: reads y, g, o; writes g, o, x (24 bytes/pixel)."""

    name = "lms"
    bytes_per_pixel = 24

    def __init__(self, device, batch, height, width, rng):
        super().__init__(device, batch, height, width, rng)
        y = self.random_frames(rng)
        self.est = LMSEstimator(batch, height, width, self.device, step=0.05)
        self.y, self.g = y, np.ones_like(y)
        self.o = np.zeros_like(y)

    def numpy_step(self):
        lms_step_fast(self.y, self.g, self.o, np.float32(0.05))

    def torch_step(self):
        import torch
        import torch.nn.functional as F

        y, g, o = self.torch_arrays(self.y, self.g, self.o)
        x = g * y + o
        total = F.avg_pool2d(F.pad(x[:, None], (1, 1, 1, 1)), 3, 1, divisor_override=1)[:, 0]
        count = F.avg_pool2d(F.pad(torch.ones_like(x[:1, None]), (1, 1, 1, 1)), 3, 1, divisor_override=1)[:, 0]
        err = x - total / count
        return g - 0.05 * err * y, o - 0.05 * err, x


class LMSQuadsCase(LMSCase):
    """LMS with the previous CUDA kernel, 4 pixels of a row per thread with
    32-bit loads (update_lms_3x3_x4): the baseline of the "strips" kernel."""

    name = "lms_x4"
    kernel = "3x3_x4"

    def __init__(self, device, batch, height, width, rng):
        super().__init__(device, batch, height, width, rng)
        self.est.kernel = self.kernel


class LMSOnePixelCase(LMSQuadsCase):
    """LMS with one pixel per thread (update_lms_3x3)."""

    name = "lms_px1"
    kernel = "3x3"


class RLSCase(Case):
    """RLS step, 5x5 box filter: reads y, g, o, P (3); writes g, o, P (3), x
    (48 bytes/pixel; the row-filtered intermediate is extra traffic)."""

    name = "rls"
    bytes_per_pixel = 48

    def __init__(self, device, batch, height, width, rng):
        super().__init__(device, batch, height, width, rng)
        y = self.random_frames(rng)
        self.est = RLSEstimator(batch, height, width, self.device, window=5)
        ones, zeros = np.ones_like(y), np.zeros_like(y)
        self.y, self.state, self.taps = y, (ones, zeros, ones, zeros, ones), filter_taps(5)

    def numpy_step(self):
        rls_step(self.y, self.state, self.taps, np.float32(0.995), 1e-9, 1e4, self.est.prior_step)

    def torch_step(self):
        import torch
        import torch.nn.functional as F

        y, g, o, p11, p12, p22 = self.torch_arrays(self.y, *self.state)
        if not hasattr(self, "_kernel"):
            taps = torch.from_numpy(self.taps).to(y.device)
            self._kernel = (taps[:, None] * taps[None, :])[None, None]
            self._norm = F.conv2d(torch.ones_like(y[:1, None]), self._kernel, padding=len(self.taps) // 2)[:, 0]
        lam = 0.995
        x = g * y + o
        d = F.conv2d(x[:, None], self._kernel, padding=len(self.taps) // 2)[:, 0] / self._norm
        q1 = p11 * y + p12
        q2 = p12 * y + p22
        den = torch.clamp(lam + y * q1 + q2, min=1e-12)
        e = d - x
        g2, o2 = g + q1 / den * e, o + q2 / den * e
        n11, n12, n22 = (p11 - q1 * q1 / den) / lam, (p12 - q1 * q2 / den) / lam, (p22 - q2 * q2 / den) / lam
        c = self.est.prior_step  # the stabilised forgetting (kernels/rls.py)
        cdet = c * torch.clamp(n11 * n22 - n12 * n12, min=0.0)
        s = 1.0 + c * (n11 + n22) + c * cdet
        n11, n12, n22 = (n11 + cdet) / s, n12 / s, (n22 + cdet) / s
        dg, do = c * (1.0 - g2), -c * o2
        g2, o2 = g2 + n11 * dg + n12 * do, o2 + n12 * dg + n22 * do
        n11, n22 = torch.clamp(n11, 1e-9, 1e4), torch.clamp(n22, 1e-9, 1e4)
        bound = torch.sqrt(n11 * n22) * 0.999999
        n12 = torch.maximum(torch.minimum(n12, bound), -bound)
        return g2, o2, n11, n12, n22, x


class RLSRowsCase(RLSCase):
    """RLS with the two-launch CUDA step (correct_and_filter_rows, update_rls;
    68 bytes/pixel move: the row-filtered frame is written and read back and
    y, g, o are read twice): the baseline of the one-launch "strips" kernel."""

    name = "rls_rows"

    def __init__(self, device, batch, height, width, rng):
        super().__init__(device, batch, height, width, rng)
        self.est.kernel = "rows"


class BlockStatsCase(Case):
    """Statistical method, per-frame part: shifted Welford moments plus the
    correction, over runs of 16 frames per launch (the moments stay on chip
    across the run). Per frame a step must read y and write x (8 bytes/pixel);
    the state (shift, mean, m2, g, o: 20 bytes) moves once per run."""

    name = "block_stats"
    bytes_per_pixel = 8
    frames_per_call = 16

    def __init__(self, device, batch, height, width, rng):
        super().__init__(device, batch, height, width, rng)
        y = rng.uniform(0.2, 0.8, self.shape).astype(np.float32)
        self.est = StatisticalEstimator(batch, height, width, self.device, block=1 << 30, t_min=0.2, t_max=0.8)
        self.random_frames(rng, self.frames_per_call)
        self.y = y
        self.np_state = [y.copy(), np.zeros_like(y), np.zeros_like(y), np.ones_like(y), np.zeros_like(y), 1.0]

    def warp_step(self):
        self.est.process(self.frames, self.corrected)

    def numpy_step(self):
        shift, mean, m2, g, o, count = self.np_state
        d = self.y - shift
        delta = d - mean
        mean += delta / np.float32(count)
        m2 += delta * (d - mean)
        self.np_state[5] = count + 1.0
        return g * self.y + o

    def torch_step(self):
        y, shift, mean, m2, g, o = self.torch_arrays(self.y, *self.np_state[:5])
        self._count = getattr(self, "_count", 1.0)
        d = y - shift
        delta = d - mean
        mean += delta / self._count
        m2 += delta * (d - mean)
        self._count += 1.0
        return g * y + o


def kalman_block_numpy(state: dict, count: float, phi, q, m, t_min, t_max, noise_var, min_gain=1e-3,
                       predicted=True) -> None:
    """The Kalman block end of all pixels, vectorised NumPy, in place on the
    float32 state (``a``, ``b``, ``paa``, ``pab``, ``pbb``, ``g``, ``o``,
    ``invalid``, ``shift``, ``mean``, ``m2``; (N,) arrays): the same scalar
    formulas as kernels/kalman.py in float64 elementwise (nuc_warp.reference.
    kalman_block does it with (N, 2, 2) matrices, slower); ``state["invalid"]``
    marks the pixels that kept the prediction; ``g``, ``o`` are the correction
    of the next block's prediction (``predicted``, the estimator's default)
    or of X^."""
    f8 = np.float64
    da, db = state["a"].astype(f8) - m[0], state["b"].astype(f8) - m[1]
    xa = m[0] + phi[0, 0] * da + phi[0, 1] * db
    xb = m[1] + phi[1, 0] * da + phi[1, 1] * db
    pa, pc, pb = (state[k].astype(f8) for k in ("paa", "pab", "pbb"))
    u00, u01 = phi[0, 0] * pa + phi[0, 1] * pc, phi[0, 0] * pc + phi[0, 1] * pb
    u10, u11 = phi[1, 0] * pa + phi[1, 1] * pc, phi[1, 0] * pc + phi[1, 1] * pb
    ma = u00 * phi[0, 0] + u01 * phi[0, 1] + q[0, 0]
    mc = 0.5 * ((u00 * phi[1, 0] + u01 * phi[1, 1]) + (u10 * phi[0, 0] + u11 * phi[0, 1])) + q[0, 1]
    mb = u10 * phi[1, 0] + u11 * phi[1, 1] + q[1, 1]
    st2 = f8(t_max - t_min) ** 2 / 12.0
    tbar = 0.5 * (f8(t_min) + f8(t_max))
    signal = state["m2"].astype(f8) / (count - 1.0) - noise_var
    ybar = state["shift"].astype(f8) + state["mean"]
    z1 = np.sqrt(np.maximum(signal, 0.0) / st2)
    valid = (signal > 0) & (z1 > min_gain) & np.isfinite(z1) & np.isfinite(ybar)
    a = np.maximum(xa, min_gain)
    su2 = a * a * st2
    var_y = su2 + noise_var
    var_s2 = (0.8 * su2 * su2 + 4.0 * su2 * noise_var + 2.0 * noise_var ** 2) / count \
        + 2.0 * var_y * var_y / (count * (count - 1.0))
    r1 = var_s2 / (4.0 * a * a * st2 * st2)
    r2 = var_y / count
    hp10, hp11 = tbar * ma + mc, tbar * mc + mb
    s00, s01, s11 = ma + r1, hp10, tbar * hp10 + hp11 + r2
    det = s00 * s11 - s01 * s01
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    k00, k01 = ma * i00 + hp10 * i01, ma * i01 + hp10 * i11
    k10, k11 = mc * i00 + hp11 * i01, mc * i01 + hp11 * i11
    e1, e2 = z1 - xa, ybar - (tbar * xa + xb)
    oa, ob = xa + k00 * e1 + k01 * e2, xb + k10 * e1 + k11 * e2
    a00, a01, a10, a11 = 1.0 - k00 - k01 * tbar, -k01, -k10 - k11 * tbar, 1.0 - k11
    v00, v01 = a00 * ma + a01 * mc, a00 * mc + a01 * mb
    v10, v11 = a10 * ma + a11 * mc, a10 * mc + a11 * mb
    oaa = v00 * a00 + v01 * a01 + k00 * k00 * r1 + k01 * k01 * r2
    oab = 0.5 * ((v00 * a10 + v01 * a11) + (v10 * a00 + v11 * a01)) + k00 * k10 * r1 + k01 * k11 * r2
    obb = v10 * a10 + v11 * a11 + k10 * k10 * r1 + k11 * k11 * r2
    valid &= np.isfinite(oa) & np.isfinite(ob) & np.isfinite(oaa) & np.isfinite(oab) & np.isfinite(obb)
    oa, ob = np.where(valid, oa, xa), np.where(valid, ob, xb)
    oaa, oab, obb = np.maximum(np.where(valid, oaa, ma), 1e-30), np.where(valid, oab, mc), \
        np.maximum(np.where(valid, obb, mb), 1e-30)
    lim = np.sqrt((1.0 - 1e-6) * oaa * obb)
    ca, cb = oa, ob
    if predicted:  # the correction of the next block: its a priori estimate m + Phi (X^ - m)
        ca = m[0] + phi[0, 0] * (oa - m[0]) + phi[0, 1] * (ob - m[1])
        cb = m[1] + phi[1, 0] * (oa - m[0]) + phi[1, 1] * (ob - m[1])
    g = 1.0 / np.maximum(ca, min_gain)
    for key, value in (("a", oa), ("b", ob), ("paa", oaa), ("pab", np.clip(oab, -lim, lim)), ("pbb", obb),
                       ("g", g), ("o", -cb * g)):
        state[key][:] = value
    state["invalid"][:] = ~valid
    state["mean"][:] = 0.0
    state["m2"][:] = 0.0


class KalmanCase(Case):
    """Kalman filter over blocks (nuc_warp/kalman.py), per frame: the
    statistical method's per-frame part (shifted Welford moments plus the
    correction, 16 frames per ``process`` call) and, every 4 calls, the block
    end of the default block L = 64: the per-pixel predict/update with the
    count of invalid pixels fused in (kernels/kalman.py), its cost amortised
    into the per-frame time. Bytes per pixel and frame: y read and x written
    (8) plus the block end's state traffic over the 64 frames (reads shift,
    mean, m2, a, b and P's 3 entries, writes a, b, P, g, o, invalid: 60 B /
    64); the state of each 16-frame run (28 B / 16, 20 B at a block's first
    run, which does not read the moments) is not counted, as in block_stats.

    The NumPy step does a whole block per call (64 frames of the same 16 as
    the Warp step, cycled; its time is reported per frame): per frame the
    same Welford update and correction as block_stats' NumPy step, and at
    the block end ``kalman_block_numpy``, the kernel's float64 scalar
    formulas vectorised elementwise over all pixels (a float64 equivalent of
    nuc_warp.reference.kalman_block, faster than its (N, 2, 2) matrix form)."""

    name = "kalman"
    block = 64
    frames_per_call = 16
    numpy_frames_per_call = 64
    calls_per_period = 4  # block // frames_per_call
    bytes_per_pixel = 8 + 60 / 64
    t_min, t_max = 0.2, 0.8

    def __init__(self, device, batch, height, width, rng):
        super().__init__(device, batch, height, width, rng)
        self.est = KalmanEstimator(batch, height, width, self.device, block=self.block, t_min=self.t_min,
                                   t_max=self.t_max)
        self.chunk = rng.uniform(0.2, 0.8, (self.frames_per_call, *self.shape)).astype(np.float32)
        self.frames = to_device_frames(self.chunk, self.device)
        self.corrected = wp.empty_like(self.frames)
        n = batch * height * width
        self.chunk = self.chunk.reshape(self.frames_per_call, n)
        # one model for the whole batch here (KalmanEstimator keeps one per image)
        self.phi, self.q, self.m = self.est.phi[0], self.est.q[0], self.est.mean_x[0]
        p0 = stationary_model_covariance(self.phi, self.q)
        ma, mb = self.m
        self.np_state = {"shift": np.zeros(n, np.float32), "mean": np.zeros(n, np.float32),
                         "m2": np.zeros(n, np.float32), "a": np.full(n, ma, np.float32),
                         "b": np.full(n, mb, np.float32), "paa": np.full(n, p0[0, 0], np.float32),
                         "pab": np.full(n, p0[0, 1], np.float32), "pbb": np.full(n, p0[1, 1], np.float32),
                         "g": np.full(n, 1.0 / ma, np.float32), "o": np.full(n, -mb / ma, np.float32),
                         "invalid": np.zeros(n, bool)}
        self.np_invalid_counts = []

    def warp_step(self):
        self.est.process(self.frames, self.corrected)

    def numpy_step(self):
        st = self.np_state
        shift, mean, m2, g, o = st["shift"], st["mean"], st["m2"], st["g"], st["o"]
        for t in range(self.block):
            y = self.chunk[t % self.frames_per_call]
            if t == 0:
                shift[:] = y
            d = y - shift
            delta = d - mean
            mean += delta / np.float32(t + 1)
            m2 += delta * (d - mean)
            x = g * y + o  # the correction, as the Warp step writes it
        self.np_last = x  # the block's last corrected frame (tests compare it)
        est = self.est
        kalman_block_numpy(st, float(self.block), self.phi, self.q, self.m, self.t_min, self.t_max,
                           est.noise_var, est.min_gain)
        self.np_invalid_counts.append(st["invalid"].reshape(self.shape[0], -1).sum(axis=1))


class BlockStatsPixelsCase(BlockStatsCase):
    """The statistical method's accumulation with one pixel per thread and
    32-bit loads (accumulate_moments): the baseline of the "x4" kernel."""

    name = "block_stats_px1"

    def __init__(self, device, batch, height, width, rng):
        super().__init__(device, batch, height, width, rng)
        self.est.kernel = "pixels"


class CorrelationCase(Case):
    """Model: add one sample of X = [a, b] to the per-pixel float64 moments
    (reads a, b and 13 float64 of state, writes the state: 216 bytes/pixel)."""

    name = "correlation"
    bytes_per_pixel = 8 + 2 * 13 * 8

    def __init__(self, device, batch, height, width, rng):
        super().__init__(device, batch, height, width, rng)
        n = batch * height * width
        a = (1.0 + 0.05 * rng.standard_normal(n)).astype(np.float32)
        b = (0.05 * rng.standard_normal(n)).astype(np.float32)
        self.acc = CorrelationAccumulator(n, self.device)
        self.a, self.b = wp.array(a, device=self.device), wp.array(b, device=self.device)
        self.acc.add(self.a, self.b)
        x = np.stack([a, b], axis=1).astype(np.float64)
        self.np_state = [x.copy(), x.copy(), np.zeros((n, 2)), np.zeros((n, 2, 2)), np.zeros((n, 2, 2))]
        self.x = x

    def warp_step(self):
        self.acc.add(self.a, self.b)

    def numpy_step(self):
        shift, last, s, s0, s1 = self.np_state
        z = self.x - shift
        s1 += (last - shift)[:, :, None] * z[:, None, :]
        s += z
        s0 += z[:, :, None] * z[:, None, :]
        last[:] = self.x


class FitCase(Case):
    """Model: the per-pixel fit (Phi = R(1)' R(0)^-1, eigenvalues, Q, UDU')
    against NumPy's linalg.inv + linalg.eigvals of the same matrices."""

    name = "fit"
    bytes_per_pixel = 8 * (4 + 4 + 2) + 8 * (4 + 4 + 1 + 1 + 4 + 1 + 2 + 2 + 2) + 4

    def __init__(self, device, batch, height, width, rng):
        super().__init__(device, batch, height, width, rng)
        n = batch * height * width
        m = rng.normal(0, 1, (n, 2, 2))
        self.r0 = m @ m.transpose(0, 2, 1) + 0.5 * np.eye(2)
        self.r1 = rng.normal(0, 0.5, (n, 2, 2))
        self.mean = rng.normal(0, 1, (n, 2))
        from nuc_warp.kernels import mat22

        self.kernel = mat22.fit_transition
        self.inputs = [wp.array(self.r0, dtype=wp.mat22d, device=self.device),
                       wp.array(self.r1, dtype=wp.mat22d, device=self.device),
                       wp.array(self.mean, dtype=wp.vec2d, device=self.device), 1e10]
        self.outputs = [wp.empty(n, dtype=t, device=self.device) for t in
                        (wp.mat22d, wp.vec4d, wp.float64, wp.float64, wp.mat22d, wp.float64, wp.vec2d, wp.vec2d,
                         wp.vec2d, wp.int32)]
        self.n = n

    def warp_step(self):
        wp.launch(self.kernel, self.n, inputs=self.inputs, outputs=self.outputs, device=self.device)

    def numpy_step(self):
        phi = self.r1.transpose(0, 2, 1) @ np.linalg.inv(self.r0)
        ev = np.linalg.eigvals(phi)
        q = self.r0 - phi @ self.r0 @ phi.transpose(0, 2, 1)
        return phi, ev, np.abs(ev).max(axis=1), np.linalg.det(phi), q[:, 0, 1] / q[:, 1, 1]


class ConstraintCase(Case):
    """The LMS/RLS mean constraint (kernels/constraint.py), one application:
    reads g, o; reads and writes g, o (24 bytes/pixel). LMS and RLS apply it
    every CONSTRAINT_EVERY frames: its cost per frame is this over that."""

    name = "constraint"
    bytes_per_pixel = 24

    def __init__(self, device, batch, height, width, rng):
        super().__init__(device, batch, height, width, rng)
        self.g = rng.uniform(0.9, 1.1, self.shape).astype(np.float32)
        self.o = rng.uniform(-0.1, 0.1, self.shape).astype(np.float32)
        self.est = LMSEstimator(batch, height, width, self.device)
        self.est.gain.assign(self.g.ravel())
        self.est.offset.assign(self.o.ravel())

    def warp_step(self):
        self.est.apply_constraint()

    def numpy_step(self):
        mean_constraint(self.g, self.o)


CASES = {c.name: c for c in (LMSCase, LMSQuadsCase, LMSOnePixelCase, RLSCase, RLSRowsCase, BlockStatsCase,
                             BlockStatsPixelsCase, KalmanCase, CorrelationCase, FitCase, ConstraintCase)}


def end_to_end(device: str, sequences: int, frames: int, height: int, width: int, writer_threads=None,
               checkpoint_seconds: float = 5.0) -> dict:
    """``correct_sequences`` on a batch of raw uint16 .npy files with EXR output
    (half, zip) against writing the same EXR frames alone with the same pool.

    Reports both whole-run rates and steady-state rates (between the first and
    the last frame written: the start-up, i.e. CUDA context, module load, pinned
    buffers and the first chunk's read and compute, is left out).
    ``checkpoint_seconds``: as in ``correct_sequences`` (0: a checkpoint after
    every chunk, 1e9: none), to measure what checkpoints cost."""
    import shutil
    import tempfile
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from nuc_warp import exr
    from nuc_warp.correct import correct_sequences
    from nuc_warp.io import open_sequence

    stamps = []
    lock = threading.Lock()
    original_write = exr.FrameWriter.write

    def timed_write(self, index, frame):
        path = original_write(self, index, frame)
        with lock:
            stamps.append(time.perf_counter())
        return path

    def steady_fps():
        return (len(stamps) - 1) / (max(stamps) - min(stamps))

    work = tempfile.mkdtemp(prefix="nuc-warp-bench-")
    exr.FrameWriter.write = timed_write
    try:
        rng = np.random.default_rng(0)
        noise = rng.integers(0, 64, (32, height, width), dtype=np.uint16)
        paths = []
        for k in range(sequences):
            path = os.path.join(work, f"seq{k:02d}.npy")
            mm = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint16, shape=(frames, height, width))
            base = rng.integers(2000, 3000, (height, width), dtype=np.uint16)
            for t in range(0, frames, 32):
                n = min(32, frames - t)
                mm[t:t + n] = base + np.roll(noise[:n], k, axis=0)
            mm.flush()
            del mm
            paths.append(path)
        threads = writer_threads or max(2, os.cpu_count() or 1)
        readers = [open_sequence(p, bits=14) for p in paths]
        t0 = time.perf_counter()
        correct_sequences(readers, os.path.join(work, "out"), device=device, writer_threads=threads,
                          checkpoint_seconds=checkpoint_seconds)
        t_full = time.perf_counter() - t0
        steady_correct = steady_fps()
        # the same EXR frames written alone (held in memory), same encoder settings and pool
        with ThreadPoolExecutor(threads) as pool:
            corrected = [list(pool.map(
                lambda t, k=k: exr.read_exr(os.path.join(work, "out", f"seq{k:02d}", f"frame_{t:06d}.exr"))[0][:, :, 0],
                range(frames))) for k in range(sequences)]
        stamps.clear()
        t0 = time.perf_counter()
        with ThreadPoolExecutor(threads) as pool:
            for k in range(sequences):
                w = exr.FrameWriter(os.path.join(work, "alone", f"s{k}"), frames)
                list(pool.map(lambda t, w=w, k=k: w.write(t, corrected[k][t]), range(frames)))
        t_alone = time.perf_counter() - t0
        steady_alone = steady_fps()
    finally:
        exr.FrameWriter.write = original_write
        shutil.rmtree(work, ignore_errors=True)
    total = sequences * frames
    return {"case": "end_to_end", "shape": [sequences, frames, height, width], "writer_threads": threads,
            "checkpoint_seconds": checkpoint_seconds,
            "exr_alone_fps": total / t_alone, "correct_fps": total / t_full,
            "fraction_of_exr_rate": t_alone / t_full, "steady_exr_alone_fps": steady_alone,
            "steady_correct_fps": steady_correct, "steady_fraction": steady_correct / steady_alone}


def copy_bandwidth(dev, nbytes: int = 1 << 28) -> float:
    """Device-to-device copy rate of a large buffer, GB/s (bytes read + written)."""
    src = wp.zeros(nbytes // 4, dtype=wp.float32, device=dev)
    dst = wp.empty_like(src)
    t = best_time(lambda: wp.copy(dst, src), 5, 10, lambda: wp.synchronize_device(dev))
    return 2 * nbytes / t / 1e9


def graph_step_time(case, dev, steps: int = 20, repeats: int = 7) -> float:
    """Per-frame time of ``steps`` calls captured as one CUDA graph, s."""
    case.warp_step()
    with wp.ScopedCapture(device=dev) as capture:
        for _ in range(steps):
            case.warp_step()
    t = best_time(lambda: wp.capture_launch(capture.graph), repeats, 1, lambda: wp.synchronize_device(dev))
    return t / (steps * case.frames_per_call)


def run(device: str, cases: list, sizes: list, quick: bool, rows_per_thread=None) -> dict:
    rng = np.random.default_rng(0)
    dev = wp.get_device(device)
    sync = lambda: wp.synchronize_device(dev)  # noqa: E731
    repeats, inner = (3, 5) if quick else (7, 20)
    report = {**provenance(dev), "results": []}
    torch = _torch_if_cuda(dev)
    if dev.is_cuda:
        report["copy_GBps"] = copy_bandwidth(dev)
        print(f"device-to-device copy: {report['copy_GBps']:.0f} GB/s (read + write)", flush=True)
    for name in cases:
        for batch, height, width in sizes:
            case = CASES[name](device, batch, height, width, rng)
            if rows_per_thread and hasattr(case, "est"):
                case.est.rows_per_thread = rows_per_thread
            pixels = batch * height * width
            # whole periods per repetition (the Kalman case's block end every 4 calls)
            periods = -(-inner // case.calls_per_period) * case.calls_per_period
            warp_times = repeat_times(case.warp_step, repeats, periods, sync) / case.frames_per_call
            t_warp = float(warp_times.min())
            t0 = time.perf_counter()
            case.numpy_step()
            slow = time.perf_counter() - t0 > 0.2  # e.g. linalg over millions of matrices
            numpy_times = repeat_times(case.numpy_step, 3 if slow else repeats,
                                       1 if slow else max(1, inner // 4)) / case.numpy_frames_per_call
            t_numpy = float(numpy_times.min())
            est = getattr(case, "est", None)
            row = {"case": name, "shape": [batch, height, width], "kernel": getattr(est, "kernel", None),
                   "rows_per_thread": getattr(est, "rows_per_thread", None), "warp_ms": t_warp * 1e3,
                   "numpy_ms": t_numpy * 1e3, "warp_ms_spread": spread(warp_times),
                   "numpy_ms_spread": spread(numpy_times), "speedup_vs_numpy": t_numpy / t_warp,
                   "speedup_vs_numpy_median": float(np.median(numpy_times) / np.median(warp_times)),
                   "mpix_frames_per_s": pixels / t_warp / 1e6, "bytes_per_pixel": case.bytes_per_pixel,
                   "effective_GBps": pixels * case.bytes_per_pixel / t_warp / 1e9}
            if dev.is_cuda:
                t_graph = graph_step_time(case, dev)
                row.update(graph_ms=t_graph * 1e3, graph_GBps=pixels * case.bytes_per_pixel / t_graph / 1e9,
                           graph_fraction_of_copy=pixels * case.bytes_per_pixel / t_graph / 1e9 / report["copy_GBps"])
            if torch is not None and hasattr(case, "torch_step"):
                torch_times = repeat_times(case.torch_step, repeats, inner, torch.cuda.synchronize)
                t_torch = float(torch_times.min())
                row.update(torch_ms=t_torch * 1e3, torch_ms_spread=spread(torch_times),
                           speedup_vs_torch=t_torch / t_warp)
            report["results"].append(row)
            print(_format(row), flush=True)
    return report


def _torch_if_cuda(dev):
    if not dev.is_cuda:
        return None
    try:
        import torch
    except ImportError:
        return None
    return torch if torch.cuda.is_available() else None


def _format(row) -> str:
    b, h, w = row["shape"]
    kernel = f"[{row['kernel']}{'/' + str(row['rows_per_thread']) if row['kernel'] == 'strips' else ''}]"
    ws, ns = row["warp_ms_spread"], row["numpy_ms_spread"]
    text = (f"{row['case']:<6} {kernel if row['kernel'] else '':<11} ({b:>2}, {h}, {w})  "
            f"warp {ws['min']:8.3f}/{ws['median']:.3f}/{ws['max']:.3f} ms  "
            f"numpy {ns['min']:8.3f}/{ns['median']:.3f}/{ns['max']:.3f} ms (min/median/max)  "
            f"x{row['speedup_vs_numpy']:5.2f} vs numpy (median x{row['speedup_vs_numpy_median']:.2f})  "
            f"{row['mpix_frames_per_s']:8.1f} Mpix*frames/s  "
            f"{row['effective_GBps']:7.1f} GB/s")
    if "graph_ms" in row:
        text += f"  graph {row['graph_ms']:.4f} ms ({row['graph_GBps']:.0f} GB/s, {row['graph_fraction_of_copy']:.0%} of copy)"
    if "torch_ms" in row:
        text += f"  torch {row['torch_ms']:.3f} ms (x{row['speedup_vs_torch']:.2f})"
    return text


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default=None, help="cpu or cuda:N (default: cuda:0 when present)")
    p.add_argument("--case", nargs="+", choices=sorted(CASES),
                   default=["block_stats", "kalman", "lms", "rls", "correlation", "fit"])
    p.add_argument("--size", nargs=3, type=int, action="append", metavar=("B", "H", "W"))
    p.add_argument("--quick", action="store_true", help="one size, few repetitions (< 1 min on CPU)")
    p.add_argument("--json", help="write the report as JSON to this path")
    p.add_argument("--rows-per-thread", type=int, help='rows per CUDA thread of the "strips" kernels (LMS, RLS)')
    p.add_argument("--e2e", nargs=4, type=int, metavar=("SEQS", "FRAMES", "H", "W"),
                   help="also run nuc-warp correct end to end on SEQS raw sequences (EXR output) against "
                        "writing the EXR frames alone (--quick: 2 x 32 x 512 x 640)")
    p.add_argument("--e2e-checkpoint-seconds", type=float, default=5.0, metavar="S",
                   help="--e2e: seconds between checkpoints (default 5; 0: every chunk; 1e9: none)")
    args = p.parse_args(argv)
    wp.init()
    device = args.device or ("cuda:0" if wp.get_cuda_device_count() else "cpu")
    sizes = [tuple(s) for s in args.size] if args.size else (QUICK_SIZES if args.quick else DEFAULT_SIZES)
    prov = provenance(wp.get_device(device))
    print(f"nuc-warp bench on {device} ({prov['device_name']}; host CPU {prov['cpu']}, {prov['cpu_count']} cores), "
          f"warp {wp.__version__}; command: {prov['command']}")
    report = run(device, args.case, sizes, args.quick, args.rows_per_thread)
    e2e = args.e2e or ((2, 32, 512, 640) if args.quick else None)
    if e2e:
        row = end_to_end(device, *e2e, checkpoint_seconds=args.e2e_checkpoint_seconds)
        report["results"].append(row)
        print(f"end_to_end {tuple(e2e)}: correct {row['correct_fps']:.1f} frames/s, EXR writing alone "
              f"{row['exr_alone_fps']:.1f} frames/s ({row['fraction_of_exr_rate']:.0%}); steady state "
              f"{row['steady_correct_fps']:.1f} vs {row['steady_exr_alone_fps']:.1f} frames/s "
              f"({row['steady_fraction']:.0%}); {row['writer_threads']} writer threads; checkpoints every "
              f"{row['checkpoint_seconds']:g} s", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
