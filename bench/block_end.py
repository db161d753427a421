"""Per-block cost of the statistical and Kalman block end (the moments turned
into (a, b) and the correction, once per block of L frames).

Times ``_finish_block`` (the kernel, the invalid-pixel count read back and
the observers, none here) on moments of a real block, restored before every
call; the restore alone is timed too and subtracted. Uses only the
estimators' driver API, so the same script times any version of the
kernels (e.g. before and after the per-image irradiance range).

    python bench/block_end.py --device cpu [--size 16 512 640] [--repeats 20]
"""

import argparse
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import warp as wp  # noqa: E402

from nuc_warp.estimator import to_device_frames  # noqa: E402
from nuc_warp.kalman import KalmanEstimator  # noqa: E402
from nuc_warp.statistical import StatisticalEstimator  # noqa: E402

BLOCK = 16


def time_block_end(est, repeats):
    """Median seconds of one block end, restore time subtracted."""
    saved = {k: wp.clone(getattr(est, k)) for k in ("mean", "m2", "detector_gain", "detector_offset")}

    def restore():
        for k, v in saved.items():
            wp.copy(getattr(est, k), v)
        est.in_block = BLOCK

    def median(call):
        times = []
        for _ in range(repeats):
            wp.synchronize_device(est.device)
            t = time.perf_counter()
            call()
            wp.synchronize_device(est.device)
            times.append(time.perf_counter() - t)
        return statistics.median(times)

    def both():
        restore()
        est._finish_block()

    restore()
    est._finish_block()  # warm
    return median(both) - median(restore)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--size", nargs=3, type=int, action="append", metavar=("B", "H", "W"))
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    sizes = [tuple(s) for s in args.size] if args.size else [(1, 512, 640), (16, 512, 640)]
    rng = np.random.default_rng(0)
    for batch, height, width in sizes:
        frames = rng.uniform(0.2, 0.7, (BLOCK - 1, batch, height, width)).astype(np.float32)
        frames = to_device_frames(frames, args.device)
        common = dict(block=BLOCK, t_min=0.2, t_max=0.7, noise_var=1e-6)
        for name, est in (("statistical", StatisticalEstimator(batch, height, width, args.device, **common)),
                          ("kalman", KalmanEstimator(batch, height, width, args.device, phi=((0.9, -0.3), (0.1, 0.8)),
                                                     q=(4e-4, 0.0, 4e-4), mean=(1.0, 0.05), **common))):
            est.process(frames)  # BLOCK - 1 frames: the block's moments, not yet finished
            seconds = time_block_end(est, args.repeats)
            pixels = batch * height * width
            print(f"block end {name:12s} ({batch:2d}, {height}, {width}) on {args.device}: {seconds * 1e3:8.3f} ms "
                  f"per block, {seconds / pixels * 1e9:6.2f} ns/pixel", flush=True)


if __name__ == "__main__":
    main()
