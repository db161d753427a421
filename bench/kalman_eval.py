"""The evaluation issue 11 asks for: the statistical block method vs the
Kalman filter with the diagonal (Torres & Hayat) and the generalized model,
fitted to the statistical history with and without the errors-in-variables
correction, and with the true model; on the project's simulator (uniform
irradiance, the drift of nuc_warp/simulate.py) with the project's kernels.

    python bench/kalman_eval.py [--out bench/results/kalman_eval.json] [--size H W] [--blocks K] [--seeds N]
                                [--adapt-every N]
    python bench/kalman_eval.py --timing [--device cpu]

``--timing``: the Kalman estimator's ``process`` against the statistical
one's on the same frames (4 blocks of 64 frames of 512x640 after one warm block; medians of 5),
and the block-end kernels alone (``finish_block`` vs ``update_kalman_block``); the adaptive
filter's (``--model-from adaptive``: its block end adds the statistical estimate and the history),
one refit, and its cost per frame with a refit every ADAPT_EVERY blocks; and the first pass of
``--model-from self`` (``fit_self_model`` over the same frames: statistical pass, history, fit)
per frame, which the two-pass filter adds to the Kalman pass.

Methods: statistical; kf_true (the true model); kf_diagonal, kf_generalized
(fitted to the statistical history by the first pass of ``--model-from self``,
eiv; ``_no_eiv``: centred); kf_adaptive (``--model-from adaptive``: one pass,
the generalized eiv model refitted every ADAPT_EVERY blocks, the statistical
method before the first refit).

Per regime (driving std, L) and method, after the burn-in (blocks >= 5):
- RMSE over pixels and blocks of the filtered (a, b) of each block vs the
  truth of that block;
- PSNR of the corrected frames (causal correction) against the true
  irradiance frames: ``nuc_warp.metrics.mean_psnr``, the project's convention
  (per frame, after the least-squares affine fit of the frame to the truth;
  peak = the true frame's max - min, about 0.5 here), mean over frames;
- the mean roughness of the corrected frames (all frames);
- the a priori prediction MSE of a and b: X-_k = m + Phi (X^_{k-1} - m) vs the
  true X_k (``nuc_warp.metrics.prediction_mse``), with each filter's own model;
  the statistical method's with the generalized eiv model fitted to its own
  history (the model of ``kf_generalized``). For the filters also
  ``pred_var_a/b``, the filter's own expected value: the mean P- over pixels;
- ``psnr`` is that of the estimator's own causal correction: for the
  statistical method the previous block's estimate X^_{k-1}, for the Kalman
  filter (its default ``correction="predicted"``) the prediction X-_k;
  ``psnr_predicted`` and ``psnr_filtered`` correct the frames of block k with
  X-_k and with X^_{k-1} in NumPy, for every method.
The raw frames' PSNR and roughness are given per case.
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
from nuc_warp.kalman_adaptive import ADAPT_EVERY, AdaptiveKalmanEstimator  # noqa: E402
from nuc_warp.metrics import mean_psnr, one_step_prediction, prediction_mse, roughness, roughness_numpy  # noqa: E402
from nuc_warp.simulate import simulate_sequence  # noqa: E402
from nuc_warp.statistical import StatisticalEstimator  # noqa: E402

T_MIN, T_MAX, READ_NOISE, MEAN = 0.2, 0.7, 0.002, (1.0, 0.05)
REGIMES = {"slow": ((0.9, -0.3), (0.1, 0.8)), "fast": ((0.5, -0.2), (0.1, 0.4))}


def run(est, frames, burn, sim, h, w, model):
    """Run ``est`` over ``frames``; its metrics after the burn-in (module docstring).
    ``model`` = (phi, m) predicts each block from the previous block's estimate."""
    history = collect_history(est)
    posterior = []  # a Kalman filter's P_k, pixel means (2, 2): P_{-1} the initial covariance
    if isinstance(est, KalmanEstimator):
        posterior.append(est.covariance().mean(axis=0))
        est.observers.append(lambda k, a, b: posterior.append(est.covariance().mean(axis=0)))
    dev = to_device_frames(frames, est.device)
    corrected = est.process(dev)
    est.finish()
    out = corrected.numpy().reshape(frames.shape)
    rough = float(np.mean(roughness(corrected, h, w)))
    a = np.array([x[0][0] for x in history])
    b = np.array([x[1][0] for x in history])
    k = len(a)
    start = burn * sim.block_length
    res = {"rmse_a": float(np.sqrt(((a - sim.gain[:k]) ** 2)[burn:].mean())),
           "rmse_b": float(np.sqrt(((b - sim.offset[:k]) ** 2)[burn:].mean())), "roughness": rough,
           "psnr": mean_psnr(out[start:], sim.scene[start:])}
    res["pred_mse_a"], res["pred_mse_b"] = prediction_mse(a, b, sim.gain, sim.offset, *model, burn=burn)
    # the frames of block k corrected with the prediction X-_k instead of X^_{k-1}
    pa, pb = one_step_prediction(a, b, *model)
    blk = np.arange(start, len(frames)) // sim.block_length
    res["psnr_predicted"] = mean_psnr((frames[start:] - pb[blk]) / pa[blk], sim.scene[start:])
    # ... and with the previous block's estimate X^_{k-1} (the statistical method's causal correction,
    # the Kalman filter's with --kalman-correction filtered)
    res["psnr_filtered"] = mean_psnr((frames[start:] - b[blk - 1]) / a[blk - 1], sim.scene[start:])
    if posterior:
        # the filter's own expected prediction MSE: the mean over pixels of P-_k = Phi P_{k-1} Phi' + Q
        phi, q = est.phi[0], est.q[0]  # image 0's model (one image here)
        prior = np.array([phi @ p @ phi.T + q for p in posterior[burn:k]])
        res["pred_var_a"], res["pred_var_b"] = float(prior[:, 0, 0].mean()), float(prior[:, 1, 1].mean())
    return res


def evaluate(drive, block, regime="slow", blocks=30, height=32, width=40, seed=0, burn=5, device="cpu",
             adapt_every=ADAPT_EVERY):
    """{method: {"rmse_a", "rmse_b", "roughness", "psnr", "pred_mse_a", "pred_mse_b", ...}} and the raw
    frames' {"psnr", "roughness"} for one simulated sequence."""
    phi = REGIMES[regime]
    sim = simulate_sequence(blocks * block, height, width, block_length=block, phi=phi, drive_std=(drive, drive),
                            mean=MEAN, scene="uniform", scene_range=(T_MIN, T_MAX), read_noise=READ_NOISE,
                            bits=None, seed=seed)
    frames = sim.frames.astype(np.float32)
    common = dict(block=block, t_min=T_MIN, t_max=T_MAX, noise_var=READ_NOISE**2)
    models = {"kf_true": (np.asarray(phi), np.diag([drive**2, drive**2]), np.asarray(MEAN))}
    for name, kind, estimator in (("kf_diagonal", "diagonal", "eiv"), ("kf_generalized", "generalized", "eiv"),
                                  ("kf_diagonal_no_eiv", "diagonal", "centered"),
                                  ("kf_generalized_no_eiv", "generalized", "centered")):
        fit = fit_self_model([frames], 1, height, width, device, kind=kind, estimator=estimator, **common)
        models[name] = (fit["phi"], fit["q"], fit["mean"])
    # the statistical method's prediction: the generalized eiv model fitted to its own history
    p, _, m = models["kf_generalized"]
    out = {"statistical": run(StatisticalEstimator(1, height, width, device, **common), frames, burn, sim,
                              height, width, (p, m))}
    for name, (p, q, m) in models.items():
        est = KalmanEstimator(1, height, width, device, phi=p, q=q, mean=m, **common)
        out[name] = run(est, frames, burn, sim, height, width, (p, m))
        out[name]["phi"] = np.asarray(p).reshape(2, 2).tolist()  # a fit's is (1, 2, 2): one per image
    # one pass, its model refitted every ADAPT_EVERY blocks; at the end it is kf_generalized's, whose
    # model predicts (pred_var: the mean P- with the model at the end)
    est = AdaptiveKalmanEstimator(1, height, width, device, adapt_every=adapt_every, **common)
    p, _, m = models["kf_generalized"]
    out["kf_adaptive"] = run(est, frames, burn, sim, height, width, (p, m))
    out["kf_adaptive"]["phi"] = est.phi[0].tolist()
    out["kf_adaptive"]["refits"] = int(est.refits[0])
    start = burn * block
    raw = {"psnr": mean_psnr(frames[start:], sim.scene[start:]),
           "roughness": float(np.mean(roughness_numpy(frames)))}
    return out, raw


def timing(device="cpu", height=512, width=640, block=64, blocks=4, repeats=5):
    import warp as wp

    rng = np.random.default_rng(0)
    frames = to_device_frames(rng.uniform(0.2, 0.7, (block * blocks, height, width)).astype(np.float32), device)
    common = dict(block=block, t_min=T_MIN, t_max=T_MAX, noise_var=READ_NOISE**2)
    out = {}
    for name in ("statistical", "kalman", "kalman_adaptive"):
        times = []
        for _ in range(repeats):
            if name == "statistical":
                est = StatisticalEstimator(1, height, width, device, **common)
            elif name == "kalman":
                est = KalmanEstimator(1, height, width, device, phi=REGIMES["slow"], q=np.diag([4e-4, 4e-4]),
                                      mean=MEAN, **common)
            else:  # its per-block accumulation; no refit in these blocks (ADAPT_EVERY > 1 + blocks), timed below
                est = AdaptiveKalmanEstimator(1, height, width, device, **common)
            est.process(frames[:height * width * block])  # warm: compiled, caches
            wp.synchronize_device(device)
            t = time.perf_counter()
            est.process(frames)
            wp.synchronize_device(device)
            times.append((time.perf_counter() - t) / (block * blocks))
        out[name] = {"seconds_per_frame": float(np.median(times)), "frames_per_s": float(1 / np.median(times))}
        # the block end alone (the adaptive one: with its statistical estimate and accumulation)
        ends = []
        for _ in range(repeats):
            t = time.perf_counter()
            est.launch_block_end(float(block), 0)
            wp.synchronize_device(device)
            ends.append(time.perf_counter() - t)
        out[name]["block_end_seconds"] = float(np.median(ends))
        if name == "kalman_adaptive":  # one refit (host read and fit) and its cost per frame every N blocks
            refits = []
            for _ in range(repeats):
                t = time.perf_counter()
                est.refit()
                wp.synchronize_device(device)
                refits.append(time.perf_counter() - t)
            out[name]["refit_seconds"] = float(np.median(refits))
            out[name]["adapt_every"] = ADAPT_EVERY
            out[name]["seconds_per_frame_with_refits"] = (out[name]["seconds_per_frame"]
                                                          + out[name]["refit_seconds"] / (ADAPT_EVERY * block))
    passes = []
    for _ in range(repeats):
        t = time.perf_counter()
        fit_self_model([frames], 1, height, width, device, **common)
        wp.synchronize_device(device)
        passes.append((time.perf_counter() - t) / (block * blocks))
    out["self_first_pass"] = {"seconds_per_frame": float(np.median(passes))}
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
    ap.add_argument("--adapt-every", type=int, default=ADAPT_EVERY, help="kf_adaptive's refit interval (blocks)")
    args = ap.parse_args()
    if args.timing:
        print(json.dumps(timing(args.device), indent=1))
        return
    cases = [("slow", 0.02, 100), ("slow", 0.02, 25), ("slow", 0.02, 400),
             ("fast", 0.08, 25), ("fast", 0.08, 100), ("fast", 0.08, 400)]
    results = []
    t0 = time.perf_counter()
    for regime, drive, block in cases:
        runs = [evaluate(drive, block, regime, args.blocks, *args.size, seed=s, device=args.device,
                         adapt_every=args.adapt_every)
                for s in range(args.seeds)]
        per_seed = [r for r, _ in runs]
        mean = {m: {k: float(np.mean([r[m][k] for r in per_seed])) for k in per_seed[0][m]
                    if k not in ("phi", "refits")}
                for m in per_seed[0]}
        raw = {k: float(np.mean([r[k] for _, r in runs])) for k in runs[0][1]}
        results.append({"regime": regime, "phi": REGIMES[regime], "drive_std": drive, "block": block,
                        "seeds": args.seeds, "raw": raw, "methods": mean})
        print(f"{regime} drive {drive} L {block} (raw PSNR {raw['psnr']:.2f} dB): " + ", ".join(
            f"{m} a {v['rmse_a']:.4f} b {v['rmse_b']:.4f} psnr {v['psnr']:.2f} pred {v['pred_mse_a']:.3g}"
            f"/{v['pred_mse_b']:.3g}" for m, v in mean.items()), flush=True)
    print(f"{time.perf_counter() - t0:.0f} s", flush=True)
    with open(args.out, "w") as f:
        json.dump({"device": args.device, "size": args.size, "blocks": args.blocks, "burn_in": 5,
                   "adapt_every": args.adapt_every,
                   "read_noise": READ_NOISE,
                   "psnr": "nuc_warp.metrics.mean_psnr over the frames of blocks >= burn_in: per frame 20 log10(peak /"
                           " RMSE) after the least-squares affine fit to the true scene, peak = the true frame's"
                           " max - min",
                   "prediction": "m + Phi (X^_{k-1} - m) vs the true X_k, blocks >= burn_in (nuc_warp.metrics."
                                 "prediction_mse); statistical: Phi, m of the generalized eiv fit (kf_generalized's"
                                 " model); pred_var: the filter's own mean P-",
                   "irradiance": [T_MIN, T_MAX], "mean": MEAN, "date": time.strftime("%Y-%m-%d"),
                   "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
