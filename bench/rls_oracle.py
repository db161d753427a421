"""Where RLS's long-run loss comes from: the NumPy reference step
(``reference.rls_step``) in float64 on the panned simulation of
bench/longrun.py, with the error split into its parts.

    python bench/rls_oracle.py [--size T H W] [--prior MU] [--constraint mean|none] [--float32] [--no-bounds]

Every ``--every`` frames it prints the PSNR (mean over every 4th of the last
256 frames), mean(g), the residual FPN in detector terms, the per-pixel
effective gain g*a (relative) and offset g*b + o with their array means
removed, each as its std and the std of its smooth part (a Gaussian of 4
pixels: what a low-pass target cannot see), and the median of P's diagonal.
Float32 against float64 and with or without the P bounds separate rounding
and the guards from the method itself.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from nuc_warp.metrics import psnr  # noqa: E402
from nuc_warp.reference import rls_step  # noqa: E402
from nuc_warp.rls import filter_taps  # noqa: E402
from nuc_warp.simulate import PannedSequence  # noqa: E402

CONSTRAINT_EVERY = 8  # nuc_warp.estimator.CONSTRAINT_EVERY


def smooth(a: np.ndarray, sigma: float = 4.0) -> np.ndarray:
    """Periodic Gaussian low-pass of ``a`` (H, W) (FFT)."""
    fy, fx = np.fft.fftfreq(a.shape[0])[:, None], np.fft.fftfreq(a.shape[1])[None, :]
    return np.real(np.fft.ifft2(np.fft.fft2(a) * np.exp(-2 * (np.pi * sigma) ** 2 * (fx**2 + fy**2))))


def oracle(num_frames, height, width, prior=4.0, constraint="none", forgetting=0.995, delta=1.0, window=5,
           dtype=np.float64, bounds=(1e-9, 1e4), every=1000, seed=0):
    """Yield one dict of figures every ``every`` frames."""
    seq = PannedSequence(num_frames, height, width, seed=seed)
    a, b = seq.gain.astype(np.float64), seq.offset.astype(np.float64)
    taps = filter_taps(window).astype(dtype)
    ones, zeros = np.ones((1, height, width), dtype), np.zeros((1, height, width), dtype)
    state = (ones, zeros, delta * ones, zeros, delta * ones)
    lam, c = dtype(forgetting), (1 - forgetting) * prior
    p_min, p_max = bounds or (0.0, np.inf)
    psnrs = []
    for start in range(0, num_frames, every):
        y_chunk = seq.frames(start, start + every).astype(dtype)
        truth = seq.scene(start, start + every)
        for i, y in enumerate(y_chunk):
            state, x = rls_step(y[None], state, taps, lam, p_min, p_max, c)
            if constraint == "mean" and (start + i + 1) % CONSTRAINT_EVERY == 0:
                g, o = state[0], state[1]
                state = (g + (1 - g.mean()), o - o.mean(), *state[2:])
            if i >= every - 256 and i % 4 == 0:
                psnrs.append(psnr(x[0], truth[i]))
        g, o, p11, _, p22 = (s[0].astype(np.float64) for s in state)
        ge, oe = g * a, g * b + o
        rg, ro = ge / ge.mean() - 1, oe - oe.mean()
        yield {"frame": start + every, "psnr": float(np.mean(psnrs)), "mean_g": float(g.mean()),
               "gain_fpn": float(rg.std()), "gain_fpn_smooth": float(smooth(rg).std()),
               "offset_fpn": float(ro.std()), "offset_fpn_smooth": float(smooth(ro).std()),
               "p11": float(np.median(p11)), "p22": float(np.median(p22)), "p_max": float(max(p11.max(), p22.max()))}
        psnrs = []


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", nargs=3, type=int, default=(20000, 48, 64), metavar=("T", "H", "W"))
    p.add_argument("--prior", type=float, default=4.0)
    p.add_argument("--constraint", choices=["mean", "none"], default="none")
    p.add_argument("--forgetting", type=float, default=0.995)
    p.add_argument("--every", type=int, default=1000)
    p.add_argument("--float32", action="store_true", help="float32 state and arithmetic (as the kernels)")
    p.add_argument("--no-bounds", action="store_true", help="P's diagonal unbounded (p_min 0, p_max inf)")
    args = p.parse_args(argv)
    dtype = np.float32 if args.float32 else np.float64
    print("  frame  PSNR dB  mean g  gain FPN (smooth)  offset FPN (smooth)  median p11  p22  max P")
    for r in oracle(*args.size, prior=args.prior, constraint=args.constraint, forgetting=args.forgetting,
                    dtype=dtype, bounds=None if args.no_bounds else (1e-9, 1e4), every=args.every):
        print(f"{r['frame']:>7} {r['psnr']:8.2f} {r['mean_g']:7.4f}  {r['gain_fpn']:.4f} ({r['gain_fpn_smooth']:.4f})"
              f"    {r['offset_fpn']:.4f} ({r['offset_fpn_smooth']:.4f})     {r['p11']:.3g}  {r['p22']:.3g}"
              f"  {r['p_max']:.3g}", flush=True)


if __name__ == "__main__":
    main()
