"""The evaluation issue 11 asks for: the statistical block method vs the
Kalman filter with the diagonal (Torres & Hayat) and the generalized model,
fitted to the statistical history with and without the errors-in-variables
correction, and with the true model; on the project's simulator (uniform
irradiance, the drift of nuc_warp/simulate.py) with the project's kernels.

    python bench/kalman_eval.py [--out bench/results/kalman_eval.json] [--size H W] [--blocks K] [--seeds N]
    python bench/kalman_eval.py --timing [--device cpu]

``--timing``: the Kalman estimator's ``process`` against the statistical
one's on the same frames (4 blocks of 64 frames of 512x640 after one warm block; medians of 5),
and the block-end kernels alone (``finish_block`` vs ``update_kalman_block``).

Per regime (driving std, L) and method: RMSE over pixels and blocks after the
burn-in of the filtered (a, b) of each block vs the truth of that block, and
the mean roughness of the corrected frames (causal correction).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from nuc_warp.estimator import collect_history, to_device_frames  # noqa: E402
from nuc_warp.kalman import KalmanEstimator, fit_self_model  # noqa: E402
from nuc_warp.metrics import roughness  # noqa: E402
from nuc_warp.simulate import simulate_sequence  # noqa: E402
from nuc_warp.statistical import StatisticalEstimator  # noqa: E402

T_MIN, T_MAX, READ_NOISE, MEAN = 0.2, 0.7, 0.002, (1.0, 0.05)
REGIMES = {"slow": ((0.9, -0.3), (0.1, 0.8)), "fast": ((0.5, -0.2), (0.1, 0.4))}


def run(est, frames, burn, truth_a, truth_b, h, w):
    history = collect_history(est)
    dev = to_device_frames(frames, est.device)
    corrected = est.process(dev)
    est.finish()
    rough = float(np.mean(roughness(corrected, h, w)))
    a = np.array([x[0][0] for x in history])[burn:]
    b = np.array([x[1][0] for x in history])[burn:]
    k = len(a) + burn
    return {"rmse_a": float(np.sqrt(((a - truth_a[burn:k]) ** 2).mean())),
            "rmse_b": float(np.sqrt(((b - truth_b[burn:k]) ** 2).mean())), "roughness": rough}


def evaluate(drive, block, regime="slow", blocks=30, height=32, width=40, seed=0, burn=5, device="cpu"):
    """{method: {"rmse_a", "rmse_b", "roughness"}} for one simulated sequence."""
    phi = REGIMES[regime]
    sim = simulate_sequence(blocks * block, height, width, block_length=block, phi=phi, drive_std=(drive, drive),
                            mean=MEAN, scene="uniform", scene_range=(T_MIN, T_MAX), read_noise=READ_NOISE,
                            bits=None, seed=seed)
    frames = sim.frames.astype(np.float32)
    ta, tb = sim.gain, sim.offset
    common = dict(block=block, t_min=T_MIN, t_max=T_MAX, noise_var=READ_NOISE**2)
    out = {"statistical": run(StatisticalEstimator(1, height, width, device, **common), frames, burn, ta, tb,
                              height, width)}
    models = {"kf_true": (np.asarray(phi), np.diag([drive**2, drive**2]), np.asarray(MEAN))}
    for name, kind, estimator in (("kf_diagonal", "diagonal", "eiv"), ("kf_generalized", "generalized", "eiv"),
                                  ("kf_diagonal_no_eiv", "diagonal", "centered"),
                                  ("kf_generalized_no_eiv", "generalized", "centered")):
        fit = fit_self_model([frames], 1, height, width, device, kind=kind, estimator=estimator, **common)
        models[name] = (fit["phi"], fit["q"], fit["mean"])
    for name, (p, q, m) in models.items():
        est = KalmanEstimator(1, height, width, device, phi=p, q=q, mean=m, **common)
        out[name] = run(est, frames, burn, ta, tb, height, width)
        out[name]["phi"] = np.asarray(p).reshape(2, 2).tolist()  # a fit's is (1, 2, 2): one per image
    return out


def timing(device="cpu", height=512, width=640, block=64, blocks=4, repeats=5):
    import warp as wp

    rng = np.random.default_rng(0)
    frames = to_device_frames(rng.uniform(0.2, 0.7, (block * blocks, height, width)).astype(np.float32), device)
    common = dict(block=block, t_min=T_MIN, t_max=T_MAX, noise_var=READ_NOISE**2)
    out = {}
    for name in ("statistical", "kalman"):
        times = []
        for _ in range(repeats):
            est = (StatisticalEstimator(1, height, width, device, **common) if name == "statistical" else
                   KalmanEstimator(1, height, width, device, phi=REGIMES["slow"], q=np.diag([4e-4, 4e-4]),
                                   mean=MEAN, **common))
            est.process(frames[:height * width * block])  # warm: compiled, caches
            wp.synchronize_device(device)
            t = time.perf_counter()
            est.process(frames)
            wp.synchronize_device(device)
            times.append((time.perf_counter() - t) / (block * blocks))
        out[name] = {"seconds_per_frame": float(np.median(times)), "frames_per_s": float(1 / np.median(times))}
        # the block end alone
        ends = []
        for _ in range(repeats):
            t = time.perf_counter()
            est.launch_block_end(float(block))  # the block-end kernel alone
            wp.synchronize_device(device)
            ends.append(time.perf_counter() - t)
        out[name]["block_end_seconds"] = float(np.median(ends))
    out["shape"] = [height, width]
    out["block"] = block
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "kalman_eval.json"))
    ap.add_argument("--size", type=int, nargs=2, default=(32, 40))
    ap.add_argument("--blocks", type=int, default=30)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--timing", action="store_true", help="time the kalman step against the statistical one")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.timing:
        print(json.dumps(timing(args.device), indent=1))
        return
    cases = [("slow", 0.02, 100), ("slow", 0.02, 25), ("slow", 0.02, 400),
             ("fast", 0.08, 25), ("fast", 0.08, 100), ("fast", 0.08, 400)]
    results = []
    for regime, drive, block in cases:
        per_seed = [evaluate(drive, block, regime, args.blocks, *args.size, seed=s) for s in range(args.seeds)]
        mean = {m: {k: float(np.mean([r[m][k] for r in per_seed])) for k in ("rmse_a", "rmse_b", "roughness")}
                for m in per_seed[0]}
        results.append({"regime": regime, "phi": REGIMES[regime], "drive_std": drive, "block": block,
                        "seeds": args.seeds, "methods": mean})
        print(f"{regime} drive {drive} L {block}: " + ", ".join(
            f"{m} a {v['rmse_a']:.4f} b {v['rmse_b']:.4f}" for m, v in mean.items()), flush=True)
    with open(args.out, "w") as f:
        json.dump({"size": args.size, "blocks": args.blocks, "burn_in": 5, "read_noise": READ_NOISE,
                   "irradiance": [T_MIN, T_MAX], "mean": MEAN, "date": time.strftime("%Y-%m-%d"),
                   "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
