"""Long-run behaviour of LMS and RLS: does the correction drift toward the
trivial solution (g -> 0, o -> local mean)?

    python bench/longrun.py [--method lms rls] [--size T H W ...] [--constraint mean none] [--prior 4 0]
                            [--json OUT]

Each case corrects a panned-texture simulation with fixed FPN
(``simulate.PannedSequence``) with the method's default parameters, chunk by
chunk on the device (default cpu), and reports at a few frames: the mean
detector gain a = 1/g and the mean g over the array, the PSNR of the
corrected frame against the true scene (after the best affine fit,
``metrics.psnr``) and the output contrast std(x)/std(T) relative to its value
at frame 1000; PSNR and contrast are means over every EVERY-th of ``WINDOW``
frames from there (the scene's content, hence one frame's PSNR, varies a lot).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import warp as wp  # noqa: E402

wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING

from nuc_warp.estimator import to_device_frames  # noqa: E402
from nuc_warp.lms import LMSEstimator  # noqa: E402
from nuc_warp.metrics import psnr  # noqa: E402
from nuc_warp.rls import RLSEstimator  # noqa: E402
from nuc_warp.simulate import PannedSequence  # noqa: E402

ESTIMATORS = {"lms": LMSEstimator, "rls": RLSEstimator}
WINDOW = 256  # frames per PSNR / contrast figure
EVERY = 4  # of which every EVERY-th is measured
CHUNK = 1000


def marks(num_frames: int) -> list:
    """Frames at which the run is measured: 1000, then about every decade, and the end."""
    out = [m for m in (1000, 2000, 5000, 10000, 20000, 50000, 100000, 200000) if m + WINDOW < num_frames]
    return sorted(set(out + [num_frames - WINDOW]))


def long_run(method: str, num_frames: int, height: int, width: int, device="cpu", constraint=None,
             seed: int = 0, prior=None) -> dict:
    """Run ``method`` over a ``PannedSequence`` and measure it at ``marks``
    (``prior``: RLS's stabilised-forgetting weight, None its default)."""
    seq = PannedSequence(num_frames, height, width, seed=seed)
    params = {} if constraint is None else {"constraint": constraint}
    if prior is not None:
        params["prior"] = prior
    est = ESTIMATORS[method](1, height, width, device, **params)
    rows = []
    at = marks(num_frames)
    t0 = time.perf_counter()
    for start in range(0, num_frames, CHUNK):
        stop = min(start + CHUNK, num_frames)
        out = est.process(to_device_frames(seq.frames(start, stop), est.device)).numpy().reshape(-1, height, width)
        kept = out if start == 0 else np.concatenate([kept[-WINDOW:], out])  # a window may span two chunks
        first = stop - len(kept)  # frame index of kept[0]
        for m in (m for m in at if start < m + WINDOW <= stop):  # windows that end in this chunk
            x = kept[m - first: m - first + WINDOW: EVERY]
            truth = seq.scene(m, m + WINDOW)[::EVERY]
            g = est.gain.numpy().astype(np.float64)
            rows.append({"frame": m, "mean_g": float(g.mean()), "mean_a": float((1.0 / g).mean()),
                         "psnr": float(np.mean([psnr(xi, ti) for xi, ti in zip(x, truth)])),
                         "contrast": float(np.mean([xi.std() / ti.std() for xi, ti in zip(x, truth)]))})
    seconds = time.perf_counter() - t0
    early = rows[0]["contrast"]
    for r in rows:
        r["contrast_rel"] = r["contrast"] / early
    return {"method": method, "frames": num_frames, "shape": [height, width], "device": str(est.device),
            "parameters": est.parameters, "seconds": seconds, "marks": rows}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--method", nargs="+", default=["lms", "rls"], choices=sorted(ESTIMATORS))
    p.add_argument("--size", nargs=3, type=int, action="append", metavar=("T", "H", "W"),
                   help="frames, height, width (default: 20000 48 64 and 100000 32 32)")
    p.add_argument("--constraint", nargs="+", default=[None], help="constraint values to compare")
    p.add_argument("--prior", nargs="+", type=float, default=[None],
                   help="RLS prior weights to compare (0: the plain forgetting)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    wp.init()
    sizes = args.size or [(20000, 48, 64), (100000, 32, 32)]
    results = []
    for t, h, w in sizes:
        for method in args.method:
            priors = args.prior if method == "rls" else [None]
            for c, prior in ((c, prior) for c in args.constraint for prior in priors):
                r = long_run(method, t, h, w, args.device, c, prior=prior)
                results.append(r)
                extra = f" prior={r['parameters']['prior']:g}" if method == "rls" else ""
                print(f"{method} {t}x{h}x{w} constraint={r['parameters'].get('constraint')}{extra} "
                      f"({r['seconds']:.1f} s on {r['device']})")
                for m in r["marks"]:
                    print(f"  frame {m['frame']:>6}: mean a {m['mean_a']:.4f}  mean g {m['mean_g']:.4f}  "
                          f"PSNR {m['psnr']:6.2f} dB  contrast {m['contrast_rel']:.3f}")
                sys.stdout.flush()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
