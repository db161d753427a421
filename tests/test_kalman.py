"""Kalman-filter NUC (issue 11): the kernel vs the float64 NumPy reference,
the observation noise vs a Monte Carlo, the P- -> infinity limit."""

import numpy as np
import pytest
import warp as wp

from nuc_warp import InputError, StatisticalEstimator
from nuc_warp.estimator import collect_history, to_device_frames
from nuc_warp.kalman import KalmanEstimator, diagonal_model, stationary_model_covariance
from nuc_warp.reference import kalman_filter, kalman_observation_noise
from nuc_warp.simulate import simulate_sequence

PHI = ((0.9, -0.3), (0.1, 0.8))
T_MIN, T_MAX, NOISE = 0.2, 0.7, 0.002


def drift_sequence(blocks=30, block=100, drive=0.02, height=16, width=20, seed=5):
    sim = simulate_sequence(blocks * block, height, width, block_length=block, phi=PHI, drive_std=(drive, drive),
                            mean=(1.0, 0.05), scene="uniform", scene_range=(T_MIN, T_MAX), read_noise=NOISE,
                            bits=None, seed=seed)
    return sim, sim.frames.astype(np.float32)


def saved_drift_sequence(tmp_path, frames=600):
    """The CLI tests' input: slow drift (PHI) in blocks of 50 frames, 16x20,
    14-bit counts, uniform irradiance in [T_MIN, T_MAX], saved as
    tmp_path/sim.npy; returns the simulation."""
    sim = simulate_sequence(frames, 16, 20, block_length=50, phi=PHI, drive_std=(0.02, 0.02), mean=(1.0, 0.05),
                            scene="uniform", scene_range=(T_MIN, T_MAX), read_noise=NOISE, bits=14, seed=3)
    np.save(tmp_path / "sim.npy", sim.frames)
    return sim


def true_q(drive):
    return np.diag([drive**2, drive**2])


@pytest.mark.parametrize("block", [25, 100])
def test_observation_noise_matches_monte_carlo(block):
    # z1 = sqrt(s^2 - s_v^2)/s_T over L uniform samples plus read noise:
    # its variance vs R11, and ybar's vs R22 (200 000 blocks: 0.3 % sampling error)
    rng = np.random.default_rng(7)
    a, b, noise = 1.1, 0.05, 0.02
    y = a * rng.uniform(T_MIN, T_MAX, (block, 200_000)) + b + rng.normal(0.0, noise, (block, 200_000))
    st = (T_MAX - T_MIN) / np.sqrt(12.0)
    z1 = np.sqrt(np.maximum(y.var(axis=0, ddof=1) - noise**2, 0.0)) / st
    r = kalman_observation_noise(a, block, T_MIN, T_MAX, noise**2)
    assert z1.var() == pytest.approx(r[0], rel=0.03)
    assert y.mean(axis=0).var() == pytest.approx(r[1], rel=0.02)
    # Cov(z1, ybar) ~ 0 (the uniform's third central moment is 0)
    assert abs(np.corrcoef(z1, y.mean(axis=0))[0, 1]) < 0.01


def test_kernel_matches_numpy_reference_over_30_blocks(device):
    sim, frames = drift_sequence()
    q = true_q(0.02)
    est = KalmanEstimator(1, 16, 20, device, phi=PHI, q=q, mean=(1.0, 0.05), block=100, t_min=T_MIN, t_max=T_MAX,
                          noise_var=NOISE**2)
    history = collect_history(est)
    est.process(to_device_frames(frames, device))
    assert len(history) == 30
    ref = kalman_filter(frames.reshape(frames.shape[0], -1), 100, PHI, q, (1.0, 0.05), T_MIN, T_MAX, NOISE**2)
    got_a = np.array([h[0].ravel() for h in history])
    got_b = np.array([h[1].ravel() for h in history])
    np.testing.assert_allclose(got_a, ref[:, :, 0], rtol=0, atol=1e-5)
    np.testing.assert_allclose(got_b, ref[:, :, 1], rtol=0, atol=1e-5)
    p = est.covariance()
    assert (p[:, 0, 0] > 0).all() and (np.linalg.det(p) > 0).all()
    # the filter beats the block estimate vs the truth
    assert np.abs(got_a[5:] - sim.gain[5:].reshape(25, -1)).mean() < 0.05


def test_kernel_tail_and_images_across_a_thread_match_the_reference(device):
    # 3 images of 5x7: 105 pixels (not a multiple of the kernel's 4 per thread) and
    # threads whose 4 pixels belong to two images with different ranges and models
    frames = drift_sequence(blocks=4, height=15, width=7)[1]
    frames[:, 5:10] = 0.8 * frames[:, 5:10] + 0.1  # image 1: another range
    t_min, t_max = np.array([T_MIN, 0.8 * T_MIN + 0.1, T_MIN]), np.array([T_MAX, 0.8 * T_MAX + 0.1, T_MAX])
    phis = [PHI, ((0.8, 0.0), (0.0, 0.7)), PHI]
    qs = [true_q(0.02), true_q(0.03), true_q(0.01)]
    est = KalmanEstimator(3, 5, 7, device, phi=phis, q=qs, mean=(1.0, 0.05), block=100, t_min=t_min, t_max=t_max,
                          noise_var=NOISE**2)
    history = collect_history(est)
    est.process(to_device_frames(frames.reshape(-1, 3, 5, 7), device))
    got_a = np.array([h[0].reshape(3, -1) for h in history])
    for k in range(3):
        rows = slice(5 * k, 5 * k + 5)
        ref = kalman_filter(frames[:, rows].reshape(frames.shape[0], -1), 100, phis[k], qs[k], (1.0, 0.05), t_min[k],
                            t_max[k], NOISE**2)
        np.testing.assert_allclose(got_a[:, k], ref[:, :, 0], rtol=0, atol=1e-5)


def test_misaligned_state_takes_the_scalar_path_with_the_same_result(device):
    # state arrays that are views 4 bytes into their buffer: no 16-byte access,
    # the same arithmetic pixel by pixel, so the same bits
    frames = to_device_frames(drift_sequence(blocks=3)[1], device)
    common = dict(phi=PHI, q=true_q(0.02), mean=(1.0, 0.05), block=100, t_min=T_MIN, t_max=T_MAX, noise_var=NOISE**2)
    aligned, shifted = (KalmanEstimator(1, 16, 20, device, **common) for _ in range(2))
    for name in KalmanEstimator.state_arrays:
        arr = getattr(shifted, name)
        view = wp.zeros(arr.shape[0] + 1, dtype=arr.dtype, device=arr.device)[1:]
        wp.copy(view, arr)
        assert view.ptr % 16 != 0
        setattr(shifted, name, view)
    for est in (aligned, shifted):
        est.process(frames)
    for name in ("detector_gain", "detector_offset", "p_aa", "p_ab", "p_bb", "gain", "offset"):
        np.testing.assert_array_equal(getattr(shifted, name).numpy(), getattr(aligned, name).numpy(), err_msg=name)


def test_infinite_prior_returns_the_statistical_estimate(device):
    # P- -> infinity: K -> H^-1, a = sqrt(s^2 - s_v^2)/s_T and b = ybar - a Tbar
    _, frames = drift_sequence(blocks=3)
    big = np.diag([1e12, 1e12])
    kal = KalmanEstimator(1, 16, 20, device, phi=PHI, q=big, mean=(1.0, 0.05), p0=big, block=100, t_min=T_MIN,
                          t_max=T_MAX, noise_var=NOISE**2)
    stat = StatisticalEstimator(1, 16, 20, device, block=100, t_min=T_MIN, t_max=T_MAX, noise_var=NOISE**2)
    hk, hs = collect_history(kal), collect_history(stat)
    kal.process(to_device_frames(frames, device))
    stat.process(to_device_frames(frames, device))
    assert len(hk) == len(hs) == 3
    for (ka, kb), (sa, sb) in zip(hk, hs):
        np.testing.assert_allclose(ka, sa, rtol=0, atol=1e-6)
        np.testing.assert_allclose(kb, sb, rtol=0, atol=1e-6)


def test_invalid_pixels_keep_the_prediction(device):
    _, frames = drift_sequence(blocks=2)
    frames[:, 3, 4] = 0.0  # dead
    m = (1.0, 0.05)
    est = KalmanEstimator(1, 16, 20, device, phi=PHI, q=true_q(0.02), mean=m, block=100, t_min=T_MIN, t_max=T_MAX,
                          noise_var=NOISE**2)
    corrected = est.process(to_device_frames(frames, device)).numpy()
    assert np.isfinite(corrected).all()
    assert [c.tolist() for c in est.invalid_counts] == [[1], [1]]
    a, b = est.parameter_maps()
    # the prediction from X = m stays m
    assert a[0, 3, 4] == pytest.approx(m[0], abs=1e-6) and b[0, 3, 4] == pytest.approx(m[1], abs=1e-6)
    assert est.invalid_mask()[0, 3, 4] == 1 and est.invalid_mask().sum() == 1


def test_noncausal_uses_the_blocks_own_estimate_and_state_round_trips(device):
    _, frames = drift_sequence(blocks=2)
    est = KalmanEstimator(1, 16, 20, device, phi=PHI, q=true_q(0.02), mean=(1.0, 0.05), block=100, t_min=T_MIN,
                          t_max=T_MAX, noise_var=NOISE**2, causal=False)
    history = collect_history(est)
    assert est.lookahead == 100
    est.accumulate(to_device_frames(frames[:100], device))
    corrected = est.correct(to_device_frames(frames[:100], device)).numpy().reshape(100, 16, 20)
    a, b = history[-1]
    np.testing.assert_allclose(corrected[0], (frames[0] - b[0]) / a[0], rtol=1e-5, atol=1e-6)
    state = est.state_dict()
    assert {"p_aa", "p_ab", "p_bb"} <= set(state)
    other = KalmanEstimator(1, 16, 20, device, phi=PHI, q=true_q(0.02), mean=(1.0, 0.05), block=100, t_min=T_MIN,
                            t_max=T_MAX, noise_var=NOISE**2, causal=False)
    other.load_state_dict(state)
    for e in (est, other):
        e.accumulate(to_device_frames(frames[100:], device))
    np.testing.assert_array_equal(est.detector_gain.numpy(), other.detector_gain.numpy())
    np.testing.assert_array_equal(est.p_ab.numpy(), other.p_ab.numpy())


def test_diagonal_model_and_bad_models():
    phi, q = diagonal_model(np.array([[0.04, 0.01], [0.01, 0.09]]), 0.9, 0.5)
    np.testing.assert_allclose(phi, np.diag([0.9, 0.5]))
    np.testing.assert_allclose(q, np.diag([0.19 * 0.04, 0.75 * 0.09]))
    np.testing.assert_allclose(stationary_model_covariance(phi, q), np.diag([0.04, 0.09]))
    with pytest.raises(InputError, match="spectral radius"):
        KalmanEstimator(1, 4, 4, "cpu", phi=((1.0, 0.0), (0.0, 0.5)), q=(1e-4, 0, 1e-4))
    with pytest.raises(InputError, match="positive semi-definite"):
        KalmanEstimator(1, 4, 4, "cpu", q=(1e-4, 1e-3, 1e-4))
    with pytest.raises(InputError, match="mean gain"):
        KalmanEstimator(1, 4, 4, "cpu", mean=(0.0, 0.0))


def test_slow_drift_generalized_beats_diagonal_beats_statistical():
    # the slow drift (driving std 0.02, Phi [[0.9, -0.3], [0.1, 0.8]], L = 100), models fitted
    # to the statistical history with eiv (bench/kalman_eval.py: 0.0455, 0.0278, 0.0255; true model 0.0255)
    from nuc_warp.kalman import fit_self_model

    sim, frames = drift_sequence(height=32, width=40, seed=0)
    common = dict(block=100, t_min=T_MIN, t_max=T_MAX, noise_var=NOISE**2)
    truth = sim.gain[5:].reshape(25, -1)
    rmse = {}
    for name in ("statistical", "diagonal", "generalized"):
        if name == "statistical":
            est = StatisticalEstimator(1, 32, 40, "cpu", **common)
        else:
            fit = fit_self_model([frames], 1, 32, 40, "cpu", kind=name, **common)
            assert fit["blocks"] == 30 and fit["estimator"] == "eiv"
            est = KalmanEstimator(1, 32, 40, "cpu", phi=fit["phi"], q=fit["q"], mean=fit["mean"], **common)
            if name == "generalized":
                np.testing.assert_allclose(fit["phi"][0], PHI, atol=0.03)  # one model per image
        history = collect_history(est)
        est.process(to_device_frames(frames, "cpu"))
        a = np.array([h[0].ravel() for h in history])[5:]
        rmse[name] = float(np.sqrt(((a - truth) ** 2).mean()))
    assert rmse["generalized"] < 0.97 * rmse["diagonal"] < 0.97 * 0.7 * rmse["statistical"], rmse


def test_cli_kalman_model_from_self_end_to_end(tmp_path, capsys):
    import json

    from nuc_warp.cli import main
    from nuc_warp.exr import read_exr
    from nuc_warp.kalman import fit_self_model

    sim = saved_drift_sequence(tmp_path)
    out = tmp_path / "out"
    argv = ["correct", str(tmp_path / "sim.npy"), "--bits", "14", "-o", str(out), "--quiet", "--device", "cpu",
            "--method", "kalman", "--block", "50", "--tmin", "0.2", "--tmax", "0.7", "--noise-var", str(NOISE**2),
            "--units", "normalized", "--float"]
    assert main(argv) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["method"] == "kalman" and run["status"] == "complete"
    assert run["parameters"]["model"] == "self (generalized, eiv)"
    maps, attrs = read_exr(str(out / "parameters.exr"))
    assert sorted(attrs["channelnames"]) == ["gain", "invalid", "offset"]
    gain = maps[:, :, attrs["channelnames"].index("gain")]
    # the same as the library's two passes
    frames = sim.frames.astype(np.float32) / np.float32(sim.full_scale)
    common = dict(block=50, t_min=T_MIN, t_max=T_MAX, noise_var=NOISE**2)
    fit = fit_self_model([frames], 1, 16, 20, "cpu", **common)
    # (the reader normalises in float64: the moments differ in the last float32 bits)
    np.testing.assert_allclose(run["parameters"]["phi"], fit["phi"][0], rtol=0, atol=1e-5)
    est = KalmanEstimator(1, 16, 20, "cpu", phi=fit["phi"], q=fit["q"], mean=fit["mean"], **common)
    est.process(to_device_frames(frames, "cpu"))
    np.testing.assert_allclose(gain, est.parameter_maps()[0][0], rtol=0, atol=1e-5)
    assert np.sqrt(((gain - sim.gain[-1]) ** 2).mean()) < 0.05
    corrected, _ = read_exr(str(out / "frame_000599.exr"))
    assert corrected.shape[:2] == (16, 20) and np.isfinite(corrected).all()
    # a diagonal model given directly runs too, and the options are checked
    assert main(argv + ["--phi", "0.9", "0", "0", "0.8", "--q", "1e-4", "0", "1e-4", "--mean", "1", "0.05",
                        "--overwrite"]) == 0
    assert json.loads((out / "run.json").read_text())["parameters"]["phi"] == [[0.9, 0.0], [0.0, 0.8]]
    # the model of a nuc-warp model report: the same fit as the first pass
    assert main(["model", str(tmp_path / "sim.npy"), "--bits", "14", "-o", str(tmp_path / "rep"), "--quiet",
                 "--device", "cpu", "--methods", "statistical", "--block", "50", "--tmin", "0.2", "--tmax", "0.7",
                 "--noise-var", str(NOISE**2), "--estimator", "eiv"]) == 0
    report = str(tmp_path / "rep" / "report.json")
    assert main(argv[:9] + ["--method", "kalman", "--block", "50", "--noise-var", str(NOISE**2), "--model-from",
                            report, "--overwrite"]) == 0
    params = json.loads((out / "run.json").read_text())["parameters"]
    assert params["model"] == f"{report} (statistical, generalized)" and params["t_min"] == T_MIN
    np.testing.assert_allclose(params["phi"], fit["phi"][0], rtol=0, atol=1e-5)
    np.testing.assert_allclose(params["q"], fit["q"][0], rtol=0, atol=1e-6)
    assert main(argv + ["--model-from", report, "--kalman-model", "diagonal", "--overwrite"]) == 0
    params = json.loads((out / "run.json").read_text())["parameters"]
    assert params["phi"][0][1] == params["phi"][1][0] == 0.0
    given = ["--phi", "0.9", "0", "0", "0.8", "--q", "1e-4", "0", "1e-4", "--mean", "1", "0"]
    for bad, message in ((["--phi", "0.9", "0", "0", "0.8"], "give all three"),
                         (["--model-from", report, "--tmax", "0.8"], "irradiance range 0.2..0.7"),
                         (["--model-from", report, "--model-method", "lms"], "has no fit of 'lms'"),
                         (["--smoothing", "0.5"], "--smoothing applies to --method statistical only"),
                         (["--model-from", "x.json"], "--model-from takes 'self'"),
                         # a given model with the options that choose a fitted one: not silently ignored
                         (["--model-from", report, *given], "--model-from would choose otherwise"),
                         (["--kalman-model", "diagonal", *given], "--kalman-model would choose otherwise"),
                         (["--model-method", "lms", *given], "--model-method would choose otherwise"),
                         (["--model-method", "lms"], "not of --model-from self"),
                         # the report's model is per block of 50 frames, in units of the 14-bit full scale
                         (["--model-from", report, "--block", "25"], "give --block 50"),
                         (["--model-from", report, "--bits", "16"], "full scale 16383 counts")):
        assert main(argv + ["--overwrite"] + bad) == 2
        assert message in capsys.readouterr().err


def test_cli_kalman_option_needs_the_method():
    from nuc_warp.cli import build_parser, check_method_options

    args = build_parser().parse_args(["correct", "x.npy", "--method", "statistical", "--kalman-model", "diagonal"])
    with pytest.raises(InputError, match="--kalman-model applies to --method kalman only"):
        check_method_options(args)


def test_model_report_of_the_filter(tmp_path):
    import json

    from nuc_warp.cli import main

    saved_drift_sequence(tmp_path)
    assert main(["model", str(tmp_path / "sim.npy"), "--bits", "14", "-o", str(tmp_path / "rep"), "--quiet",
                 "--device", "cpu", "--methods", "statistical,kalman", "--block", "50", "--tmin", "0.2", "--tmax",
                 "0.7", "--noise-var", str(NOISE**2), "--estimator", "eiv"]) == 0
    report = json.loads((tmp_path / "rep" / "report.json").read_text())
    stat, kal = report["methods"]["statistical"], report["methods"]["kalman"]
    assert stat["estimator"] == "eiv" and kal["estimator"] == "centered"  # the filtered history is not white noise
    assert kal["samples"] == stat["samples"] == 12
    assert kal["parameters"]["model"] == "self (generalized, eiv)"
    # the filtered history is smoother than the block estimates: its a priori prediction error is smaller
    assert kal["mse"]["generalized"] < stat["mse"]["generalized"]


def test_prediction_mse_against_the_truth(device):
    # bench/kalman_eval.py's prediction-MSE column (nuc_warp.metrics.prediction_mse) on a small slow-drift case:
    # (1) predicting each block from the previous block's true X leaves only the driving noise, MSE = Q = drive^2;
    # (2) the true-model filter's empirical MSE equals its own expected one, the mean of P- = Phi P Phi' + Q,
    #     is above Q and below the statistical estimate's prediction with the same (true) model
    from nuc_warp.metrics import one_step_prediction, prediction_mse

    drive, burn = 0.02, 5
    sim, frames = drift_sequence(blocks=30, block=50, drive=drive, seed=2)
    mse = prediction_mse(sim.gain, sim.offset, sim.gain, sim.offset, PHI, (1.0, 0.05), burn=burn)
    np.testing.assert_allclose(mse, [drive**2, drive**2], rtol=0.08)  # 8000 samples: 1.6 % sampling error
    pa, pb = one_step_prediction(sim.gain, sim.offset, PHI, (1.0, 0.05))
    np.testing.assert_allclose([pa[0], pb[0]], [np.full((16, 20), 1.0), np.full((16, 20), 0.05)])  # the prior m
    common = dict(block=50, t_min=T_MIN, t_max=T_MAX, noise_var=NOISE**2)
    est = KalmanEstimator(1, 16, 20, device, phi=PHI, q=true_q(drive), mean=(1.0, 0.05), **common)
    posterior = [est.covariance().mean(axis=0)]
    history = collect_history(est)
    est.observers.append(lambda k, a, b: posterior.append(est.covariance().mean(axis=0)))
    est.process(to_device_frames(frames, device))
    a, b = (np.array([h[i][0] for h in history]) for i in (0, 1))
    kf = prediction_mse(a, b, sim.gain, sim.offset, PHI, (1.0, 0.05), burn=burn)
    phi = np.asarray(PHI)
    expected = np.mean([phi @ p @ phi.T + true_q(drive) for p in posterior[burn:30]], axis=0)
    np.testing.assert_allclose(kf, np.diag(expected), rtol=0.1)
    assert kf[0] > 1.5 * drive**2 and kf[1] > 1.05 * drive**2
    st = StatisticalEstimator(1, 16, 20, device, **common)
    history = collect_history(st)
    st.process(to_device_frames(frames, device))
    a, b = (np.array([h[i][0] for h in history]) for i in (0, 1))
    stat = prediction_mse(a, b, sim.gain, sim.offset, PHI, (1.0, 0.05), burn=burn)
    assert stat[0] > 1.5 * kf[0] and stat[1] > kf[1], (stat, kf)


def test_kalman_eval_columns_against_the_truth(device):
    # the bench's own columns (bench/kalman_eval.py evaluate) on a small slow-drift case
    import importlib.util
    import os

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench", "kalman_eval.py")
    spec = importlib.util.spec_from_file_location("kalman_eval", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out, raw = bench.evaluate(0.02, 50, "slow", blocks=30, height=16, width=20, seed=2,
                               device=device)
    q = 0.02**2
    kf, st = out["kf_true"], out["statistical"]
    # the true-model filter: measured prediction MSE = its own mean P- (test above), above the floor Q
    np.testing.assert_allclose([kf["pred_mse_a"], kf["pred_mse_b"]], [kf["pred_var_a"], kf["pred_var_b"]], rtol=0.1)
    for m in out.values():
        assert m["pred_mse_a"] > q and m["pred_mse_b"] > 0.95 * q
    assert st["pred_mse_a"] > 1.5 * out["kf_generalized"]["pred_mse_a"]
    assert out["kf_generalized"]["pred_mse_a"] < out["kf_diagonal"]["pred_mse_a"]
    # PSNR: the filter's correction beats the statistical one's, which beats the raw frames at slow drift
    assert kf["psnr"] > st["psnr"] + 0.3 and st["psnr"] > raw["psnr"] + 0.5, (kf["psnr"], st["psnr"], raw["psnr"])


@pytest.mark.parametrize("correction", ["predicted", "filtered"])
def test_causal_correction_of_the_next_block(device, correction):
    """Causal: block k+1 is corrected with the a priori estimate
    m + Phi (X^_k - m) (default) or with X^_k (``filtered``); the first block with m."""
    _, frames = drift_sequence(blocks=3)
    m = np.array([1.0, 0.05])
    kw = {} if correction == "predicted" else {"correction": "filtered"}
    est = KalmanEstimator(1, 16, 20, device, phi=PHI, q=true_q(0.02), mean=m, block=100, t_min=T_MIN, t_max=T_MAX,
                          noise_var=NOISE**2, **kw)
    assert est.correction == correction and est.parameters["correction"] == correction
    history = collect_history(est)
    corrected = est.process(to_device_frames(frames, device)).numpy().reshape(frames.shape)
    np.testing.assert_allclose(corrected[:100], (frames[:100] - m[1]) / m[0], rtol=1e-5, atol=1e-6)
    for k in (1, 2):
        x = np.stack([history[k - 1][0].ravel(), history[k - 1][1].ravel()], -1).astype(np.float64)
        if correction == "predicted":
            x = m + (x - m) @ np.asarray(PHI).T
        a, b = (v.reshape(16, 20) for v in x.T)
        np.testing.assert_allclose(corrected[100 * k:100 * (k + 1)], (frames[100 * k:100 * (k + 1)] - b) / a,
                                   rtol=1e-5, atol=1e-5)


def test_predicted_correction_needs_the_causal_filter():
    with pytest.raises(InputError, match="causal"):
        KalmanEstimator(1, 4, 4, "cpu", causal=False, correction="predicted")
    with pytest.raises(InputError, match="kalman-correction"):
        KalmanEstimator(1, 4, 4, "cpu", correction="smoothed")
    assert KalmanEstimator(1, 4, 4, "cpu", causal=False).correction == "filtered"


def blackbody_sequence(seed, frames=400, height=16, width=20, block=25):
    """One irradiance per frame shared by every pixel (a blackbody at varying
    temperature), fixed pattern drifting with Phi = 0.9 I per block: the
    blocks' estimation errors are common to all pixels."""
    r = np.random.default_rng(seed)
    a, b = 1 + 0.05 * r.standard_normal((height, width)), 0.03 * r.standard_normal((height, width))
    gains, offsets = [], []
    for _ in range(frames // block):
        gains.append(a.copy())
        offsets.append(b.copy())
        a = 1 + 0.9 * (a - 1) + 0.0087 * r.standard_normal((height, width))
        b = 0.9 * b + 0.0087 * r.standard_normal((height, width))
    k = np.arange(frames) // block
    t = r.uniform(T_MIN, T_MAX, (frames, 1, 1))
    y = np.array(gains)[k] * t + np.array(offsets)[k] + NOISE * r.standard_normal((frames, height, width))
    return y.astype(np.float32)


def test_degenerate_self_fit_is_an_error_not_a_zero_phi(tmp_path, capsys):
    # the history varies less than its estimation noise: after eiv's noise removal the
    # averaged R(0) is indefinite and there is no Phi (the fit's outputs are 0). That was
    # used as Phi = 0 (a filter that hardly corrects) with exit 0; now each route refuses it
    import json

    from nuc_warp.cli import main
    from nuc_warp.kalman import fit_self_model, model_from_report

    frames = blackbody_sequence(seed=1)
    with pytest.raises(InputError, match="is degenerate: the pixel-averaged R\\(0\\) less the estimation noise is not "
                                         "positive definite.*give --phi/--q/--mean"):
        fit_self_model([frames], 1, 16, 20, "cpu", block=25, t_min=T_MIN, t_max=T_MAX, noise_var=NOISE**2)
    np.save(tmp_path / "bb.npy", frames)
    common = [str(tmp_path / "bb.npy"), "--full-scale", "1", "--quiet", "--device", "cpu", "--block", "25", "--tmin",
              str(T_MIN), "--tmax", str(T_MAX), "--noise-var", str(NOISE**2)]
    assert main(["correct", *common, "-o", str(tmp_path / "out"), "--method", "kalman"]) == 2
    assert "is degenerate" in capsys.readouterr().err
    assert not (tmp_path / "out" / "frame_000000.exr").exists()
    # the model report says so, and its fit is not taken
    assert main(["model", *common, "-o", str(tmp_path / "rep"), "--methods", "statistical", "--estimator", "eiv"]) == 0
    fit = json.loads((tmp_path / "rep" / "report.json").read_text())["methods"]["statistical"]
    assert fit["degenerate"] and not fit["stable"] and not fit["q_psd"] and "no array-level fit" in fit["warning"]
    with pytest.raises(InputError, match="the statistical fit is degenerate"):
        model_from_report(str(tmp_path / "rep" / "report.json"))
    (tmp_path / "other.json").write_text('{"a": 1}')
    with pytest.raises(InputError, match="other.json is not one \\(it has no 'methods'\\)"):
        model_from_report(str(tmp_path / "other.json"))


def test_self_fit_of_few_blocks_warns_and_frames_carry_the_model(tmp_path, caplog):
    import json

    from nuc_warp.cli import main
    from nuc_warp.exr import read_exr

    sim = saved_drift_sequence(tmp_path, 300)
    out = tmp_path / "out"
    with caplog.at_level("WARNING"):
        assert main(["correct", str(tmp_path / "sim.npy"), "--bits", "14", "-o", str(out), "--quiet", "--device",
                     "cpu", "--method", "kalman", "--block", "50", "--tmin", "0.2", "--tmax", "0.7", "--noise-var",
                     str(NOISE**2)]) == 0
    assert any("fitted to 6 blocks of the statistical method only" in r.getMessage() for r in caplog.records)
    # every frame names the model that corrected it: the fitted one, not the options' None
    run = json.loads((out / "run.json").read_text())["parameters"]
    frame = json.loads(read_exr(str(out / "frame_000123.exr"))[1]["nucwarp:parameters"])
    assert frame["phi"] == run["phi"] and frame["q"] == run["q"] and frame["mean"] == run["mean"]
    assert frame["model"] == "self (generalized, eiv)" and frame["t_min"] == T_MIN


@pytest.mark.parametrize("phi, refused", [(-0.5, True), (0.5, False)])
def test_a_fitted_phi_with_a_negative_eigenvalue_is_refused(phi, refused):
    # a history whose deviations flip sign from block to block (the fit of estimation noise on short blocks
    # of a blackbody, measured: its predicted correction puts the pattern back reversed, worse than raw)
    from nuc_warp.kalman import _fit_image
    from nuc_warp.model import CorrelationAccumulator

    rng = np.random.default_rng(4)
    n = 2000
    acc = CorrelationAccumulator(n, "cpu")
    x = rng.normal(0, 0.05, (n, 2))
    for _ in range(40):
        x = phi * x + rng.normal(0, 0.02, (n, 2))
        acc.add(wp.array((1 + x[:, 0]).astype(np.float32), device="cpu"),
                wp.array(x[:, 1].astype(np.float32), device="cpu"))
    if refused:
        with pytest.raises(InputError, match=r"is implausible: Phi's eigenvalues .* real part <= 0"):
            _fit_image(acc, None, "generalized", "centered", "")
    else:
        fitted = _fit_image(acc, None, "generalized", "centered", "")[0]
        np.testing.assert_allclose(np.diag(fitted), [phi, phi], atol=0.05)
