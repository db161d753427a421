"""The generalized Gauss-Markov model: accumulation, fitting, bias, the paper's numbers."""

import json
import os

import numpy as np
import pytest
import warp as wp

from nuc_warp import StatisticalEstimator
from nuc_warp.errors import InputError
from nuc_warp.estimator import to_device_frames
from nuc_warp.model import FLAGS, CorrelationAccumulator, fit_model, fit_transition, reconstruct_q
from nuc_warp.simulate import gauss_markov_parameters, simulate_sequence

PAPER_PHI = {"lms": [[0.5026, -0.5026], [-0.5026, 0.5026]], "rls": [[0.8834, -0.7384], [-0.7384, 0.8835]],
             "statistical": [[0.6031, -0.5505], [-0.1252, 0.1548]]}
PAPER_ABS_DET = {"lms": 7.59e-9, "rls": 0.2353, "statistical": 0.0244}


def accumulate(a, b, device, chunk=None):
    """Feed a history (K, ...) of a and b to an accumulator, ``chunk`` samples per call."""
    k = a.shape[0]
    acc = CorrelationAccumulator(a[0].size, device)
    chunk = chunk or k
    for s in range(0, k, chunk):
        acc.add(wp.array(a[s:s + chunk].astype(np.float32).ravel(), dtype=wp.float32, device=device),
                wp.array(b[s:s + chunk].astype(np.float32).ravel(), dtype=wp.float32, device=device))
    return acc


def test_phi_from_the_true_history_of_a_full_phi(device):
    phi = np.array([[0.8, 0.15], [-0.2, 0.6]])
    rng = np.random.default_rng(21)
    a, b = gauss_markov_parameters(200, 40, 50, rng, phi=phi, g12=0.3, drive_std=(0.01, 0.02), mean=(1.0, 0.05),
                                   spread=(0.03, 0.05))
    fit = fit_model(accumulate(a, b, device, chunk=7), "centered", "population")
    np.testing.assert_allclose(fit["array"]["phi"], phi, atol=0.03)
    # G and the driving noise: Q = G diag(s^2) G' with g12 = 0.3, s = (0.01, 0.02)
    assert fit["array"]["g12"] == pytest.approx(0.3, abs=0.05)
    np.testing.assert_allclose(np.sqrt(fit["array"]["noise_var"]), [0.01, 0.02], rtol=0.1)
    assert fit["array"]["spectral_radius"] < 1 and fit["array"]["flags"] == 0


def test_raw_vs_centered_bias_on_an_ar1(device):
    """True alpha = 0.9, mean [1, 0], 30 blocks: raw ~ 1.00, population-centred
    ~ 0.90, pixel-centred ~ 0.80 (short-history bias)."""
    rng = np.random.default_rng(5)
    a, b = gauss_markov_parameters(30, 64, 64, rng, phi=[[0.9, 0.0], [0.0, 0.9]], drive_std=(0.02, 0.02),
                                   mean=(1.0, 0.0), spread=(0.046, 0.046))
    acc = accumulate(a, b, device)
    raw = fit_model(acc, "raw")["array"]["phi"][0, 0]
    population = fit_model(acc, "centered", "population")["array"]["phi"][0, 0]
    pixel = fit_model(acc, "centered", "pixel")["array"]["phi"][0, 0]
    assert raw == pytest.approx(1.0, abs=0.01)
    assert population == pytest.approx(0.90, abs=0.02)
    assert pixel == pytest.approx(0.80, abs=0.03)


def test_accumulation_stays_accurate_over_1e5_steps(device):
    """Float64 shifted moments vs float64 NumPy over 100 000 samples."""
    rng = np.random.default_rng(8)
    k, n = 100_000, 8
    x = np.empty((k, 2, n))
    x[0] = rng.normal(0, 0.05, (2, n))
    for t in range(1, k):
        x[t] = 0.95 * x[t - 1] + rng.normal(0, 0.01, (2, n))
    x[:, 0] += 1.0  # gain around 1: large mean, small spread
    x = x.astype(np.float32).astype(np.float64)
    acc = accumulate(x[:, 0], x[:, 1], device, chunk=5000)
    assert acc.count == k
    for est, centre in (("raw", "population"), ("centered", "pixel")):
        r0, r1, mean, _ = acc.correlations(est, centre)
        xc = x - (x.mean(axis=0) if est == "centered" else 0.0)
        ref0 = np.einsum("kin,kjn->nij", xc, xc) / k
        ref1 = np.einsum("kin,kjn->nij", xc[:-1], xc[1:]) / (k - 1)
        np.testing.assert_allclose(r0, ref0, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(r1, ref1, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(mean, x.mean(axis=0).T, rtol=1e-12)


def test_phi_from_the_statistical_estimators_history(device):
    """Uniform irradiance, per-block drift by a full Phi: the statistical
    estimator's history gives Phi within +-0.1."""
    phi = np.array([[0.7, 0.2], [-0.3, 0.5]])
    block, blocks = 1000, 40
    sim = simulate_sequence(block * blocks, 12, 16, block_length=block, phi=phi, drive_std=(0.08, 0.08),
                            mean=(1.0, 0.3), gain_spread=0.1, offset_spread=0.1, read_noise=0.0, bits=None,
                            scene="uniform", scene_range=(0.2, 0.5), seed=13)
    est = StatisticalEstimator(1, 12, 16, device, block=block, t_min=0.2, t_max=0.5)
    acc = CorrelationAccumulator(est.num_pixels, device)
    est.observers.append(acc.observer)
    for s in range(0, sim.frames.shape[0], 4000):
        est.process(to_device_frames(sim.frames[s:s + 4000], device))
    assert acc.count == blocks
    fit = fit_model(acc, "centered", "population")
    np.testing.assert_allclose(fit["array"]["phi"], phi, atol=0.1)


def test_paper_table1_abs_det_and_stability():
    n = len(PAPER_PHI)
    eye = np.tile(np.eye(2), (n, 1, 1))
    phis = np.array(list(PAPER_PHI.values()))
    fit = fit_transition(eye, phis.transpose(0, 2, 1), np.zeros((n, 2)))  # R(0) = I: Phi = R(1)'
    np.testing.assert_allclose(fit["phi"], phis, atol=1e-15)
    for k, name in enumerate(PAPER_PHI):
        # The printed entries carry 4 decimals (+-5e-5 each), so det from them is
        # known to 5e-5 * sum|entries| (RLS: 0.235249 from the printed digits).
        bound = 5e-5 * np.abs(PAPER_PHI[name]).sum()
        assert abs(abs(fit["determinant"][k]) - PAPER_ABS_DET[name]) <= bound
    assert fit["spectral_radius"][0] > 1.0  # Phi of LMS: eigenvalue 1.0052, unstable despite det ~ 0
    assert fit["flags"][0] & FLAGS["unstable"]
    assert fit["spectral_radius"][1] == pytest.approx(0.8834 + 0.7384, abs=1e-3)


def test_per_pixel_algebra_matches_numpy(device, rng):
    n = 500
    a = rng.normal(0, 1, (n, 2, 2))
    r0 = a @ a.transpose(0, 2, 1) + 0.5 * np.eye(2)  # well-conditioned SPD
    r1 = rng.normal(0, 0.5, (n, 2, 2))
    mean = rng.normal(0, 1, (n, 2))
    fit = fit_transition(r0, r1, mean, device)
    phi = r1.transpose(0, 2, 1) @ np.linalg.inv(r0)  # R(1) = E[X(k) X(k+1)'] = R(0) Phi'

    np.testing.assert_allclose(fit["phi"], phi, rtol=1e-10, atol=1e-12)
    ev = np.sort_complex(np.linalg.eigvals(phi))
    np.testing.assert_allclose(np.sort_complex(fit["eigenvalues"]), ev, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fit["spectral_radius"], np.abs(ev).max(axis=1), rtol=1e-10)
    np.testing.assert_allclose(fit["determinant"], np.linalg.det(phi), rtol=1e-9, atol=1e-12)
    q = r0 - phi @ r0 @ phi.transpose(0, 2, 1)
    np.testing.assert_allclose(fit["q"], q, rtol=1e-9, atol=1e-12)
    psd = (fit["flags"] & FLAGS["q_not_psd"]) == 0
    for k in np.flatnonzero(psd)[:50]:  # G diag(s^2) G' reproduces Q
        np.testing.assert_allclose(reconstruct_q(fit["g12"][k], fit["noise_var"][k]), q[k], atol=1e-6)
    assert psd.any() and (~psd).any()
    eq = (np.linalg.eigvalsh(q) >= 0).all(axis=1)
    np.testing.assert_array_equal(psd, eq)
    g = np.stack([np.array([[1.0, -g], [0.0, 1.0]]) for g in fit["g12"]])
    drive = np.einsum("nij,nj->ni", g, mean - np.einsum("nij,nj->ni", phi, mean))
    np.testing.assert_allclose(fit["drive_mean"], drive, rtol=1e-9, atol=1e-12)


def test_singular_pixels_are_flagged(device):
    r0 = np.array([[[1.0, 1.0], [1.0, 1.0]], [[1.0, 0.0], [0.0, 1e-14]], [[2.0, 0.1], [0.1, 1.0]]])
    r1 = np.full((3, 2, 2), 0.3)
    fit = fit_transition(r0, r1, np.zeros((3, 2)), device)
    singular = (fit["flags"] & FLAGS["singular"]) != 0
    np.testing.assert_array_equal(singular, [True, True, False])
    assert (fit["phi"][:2] == 0).all()


def test_model_cli_report(tmp_path):
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-m", "nuc_warp", "simulate", "sim.npy", "--frames", "60", "--shape",
                             "24", "32"], cwd=tmp_path, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    result = subprocess.run([sys.executable, "-m", "nuc_warp", "model", "sim.npy", "--truth",
                             "sim_truth.npz", "--block", "10", "-o", "rep", "--quiet", "--device", "cpu"],
                            cwd=tmp_path, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    files = set(os.listdir(tmp_path / "rep"))
    assert {"report.json", "report.md", "figure_corrected.png", "roughness.png", "model_lms.exr",
            "model_rls.exr", "model_statistical.exr"} <= files
    report = json.load(open(tmp_path / "rep" / "report.json"))
    for name in ("lms", "rls", "statistical"):
        r = report["methods"][name]
        phi = np.array(r["phi"])
        assert r["abs_det"] == pytest.approx(abs(np.linalg.det(phi)), rel=1e-9)
        assert r["spectral_radius"] == pytest.approx(np.abs(np.linalg.eigvals(phi)).max(), rel=1e-9)
        assert r["mse"]["generalized"] > 0 and 0 < r["nmse"]["generalized"] < 10  # 14-bit scale from the truth
        assert set(r["mse"]) == set(r["nmse"]) == {"generalized", "diagonal", "identity"}
    assert report["methods"]["statistical"]["samples"] == 6
    assert report["full_scale"] == 16383 and report["irradiance"] == "truth" and "16383" in report["units"]
    text = open(tmp_path / "rep" / "report.md").read()
    assert "| lms |" in text and "a and b are defined for T uniform in" in text
    again = subprocess.run([sys.executable, "-m", "nuc_warp", "model", "sim.npy", "-o", "rep", "--quiet"],
                           cwd=tmp_path, capture_output=True, text=True)
    assert again.returncode == 2 and "exists already" in again.stderr


def test_prediction_kernels_match_numpy(device, rng):
    """Block moments and the three predictors' error sums vs NumPy, with T
    from the truth and from the block's own estimate; the moments are reset."""
    from nuc_warp.kernels import prediction as kp
    from nuc_warp.reference import block_prediction_sums

    h, w, n = 5, 6, 7
    npix = h * w
    y = rng.uniform(0.2, 0.8, (n, npix)).astype(np.float32)
    truth = rng.uniform(0.1, 0.9, (n, npix)).astype(np.float32)
    a, b = rng.uniform(0.8, 1.2, npix).astype(np.float32), rng.normal(0, 0.05, npix).astype(np.float32)
    a0, b0 = rng.uniform(0.8, 1.2, npix).astype(np.float32), rng.normal(0, 0.05, npix).astype(np.float32)
    phi, diagonal, centre = np.array([[0.7, 0.2], [-0.1, 0.5]]), np.array([0.8, 0.6]), np.array([1.0, 0.02])
    arr = lambda v: wp.array(v, dtype=wp.float32, device=device)  # noqa: E731
    for use_truth in (1, 0):
        moments = wp.zeros((npix, kp.NUM_MOMENTS), dtype=wp.float64, device=device)
        sums = wp.zeros((h, kp.NUM_SUMS), dtype=wp.float64, device=device)
        for t in range(n):
            wp.launch(kp.accumulate_block_moments, npix, inputs=[arr(y[t]), arr(truth[t]), use_truth],
                      outputs=[moments], device=device)
        wp.launch(kp.sum_block_prediction_error, h,
                  inputs=[moments, float(n), use_truth, w, arr(a), arr(b), arr(a0), arr(b0),
                          wp.mat22d(*phi.ravel()), wp.vec2d(*diagonal), wp.vec2d(*centre)], outputs=[sums],
                  device=device)
        ref = block_prediction_sums(y, a, b, a0, b0, phi, diagonal, centre,
                                    truth if use_truth else None)
        np.testing.assert_allclose(sums.numpy().sum(axis=0), ref, rtol=1e-9)
        assert (moments.numpy() == 0).all()
        assert ref[0] != ref[1] != ref[2]


def _drift_sim(block, blocks, shape, phi, drive, seed, start=None):
    return simulate_sequence(block * blocks, *shape, block_length=block, phi=phi, drive_std=drive,
                             mean=(1.0, 0.05), read_noise=0.001, bits=14, scene="uniform", scene_range=(0.2, 0.7),
                             seed=seed, start=start)


def test_prediction_mse_ranks_the_models(device):
    """A full Phi, little estimation noise: with the truth, generalized <
    diagonal < identity; without it (T from each block's own estimate)
    persistence does not score 0 and the ranking holds too."""
    from nuc_warp.io import ArrayReader
    from nuc_warp.model import run_model

    phi = [[0.6, 0.35], [-0.35, 0.6]]
    sim = _drift_sim(400, 24, (12, 16), phi, (0.03, 0.01), seed=4)
    reader = ArrayReader(sim.frames, bits=14)
    params = {"statistical": {"block": 400, "t_min": 0.2, "t_max": 0.7, "noise_var": 1e-6}}
    for scene in (sim.scene, None):
        rep = run_model(reader, methods=["statistical"], device=device, method_params=params, scene=scene,
                        chunk_frames=400)
        r = rep["methods"]["statistical"]
        mse = r["mse"]
        assert r["predicted_frames"] == 23 * 400
        assert 0 < mse["generalized"] < 0.9 * mse["diagonal"] < 0.9 * mse["identity"], mse
        assert mse["identity"] > 1e-6
    assert rep["irradiance"] == "own block estimate"
    from nuc_warp.report import units_text

    assert r["irradiance_range_source"] == "given" and "(given)" in units_text(rep)
    estimated = {"statistical": {"block": 400, "noise_var": 1e-6}}
    rep = run_model(reader, methods=["statistical"], device=device, method_params=estimated, chunk_frames=400)
    assert rep["methods"]["statistical"]["irradiance_range_source"] == "estimated"
    assert "(given)" not in units_text(rep) and "estimated from the first block" in units_text(rep)


def test_statistical_noise_covariance_against_monte_carlo(device):
    """Var a^, Var b^, Cov(a^, b^) of one block over 20 000 pixels with the
    same (a, b) vs the formula (read noise large enough that its terms matter)."""
    from nuc_warp.model import statistical_noise
    from nuc_warp.reference import statistical_noise_covariance

    rng = np.random.default_rng(3)
    n_pix, block, a, b, sv = 20000, 100, 1.2, 0.1, 0.05
    t = rng.uniform(0.2, 0.7, (block, 1, n_pix))
    y = (a * t + b + rng.normal(0, sv, t.shape)).astype(np.float32)
    est = StatisticalEstimator(1, 1, n_pix, device, block=block, t_min=0.2, t_max=0.7, noise_var=sv**2)
    est.process(to_device_frames(y, device))
    ah, bh = est.detector_gain.numpy().astype(np.float64), est.detector_offset.numpy().astype(np.float64)
    mc = np.cov(np.stack([ah, bh]))
    formula = statistical_noise(ah, block, 0.2, 0.7, sv**2, device).mean(axis=0)
    np.testing.assert_allclose(formula, mc, rtol=0.05)
    np.testing.assert_allclose(formula, statistical_noise_covariance(ah, block, 0.2, 0.7, sv**2).mean(axis=0),
                               rtol=1e-6)
    without_read_noise = statistical_noise_covariance(a, block, 0.2, 0.7, 0.0)
    assert abs(without_read_noise[0, 0] / mc[0, 0] - 1) > 0.2  # the read-noise terms matter here


def test_eiv_recovers_phi_where_centered_is_attenuated(device):
    """The statistical history's noise about equals its signal: centred
    Yule-Walker is off by > 0.1, eiv within 0.03."""
    phi = np.array([[0.9, -0.3], [0.1, 0.8]])
    block = 200
    sim = _drift_sim(block, 30, (48, 64), phi, (0.01, 0.01), seed=7)
    est = StatisticalEstimator(1, 48, 64, device, block=block, t_min=0.2, t_max=0.7, noise_var=1e-6)
    acc = CorrelationAccumulator(est.num_pixels, device)
    from nuc_warp.model import StatisticalNoise

    noise = StatisticalNoise(est)
    est.observers += [acc.observer, noise.observer]
    for s in range(0, sim.frames.shape[0], 1000):
        est.process(to_device_frames(sim.frames[s:s + 1000] / sim.full_scale, device))
    centered = fit_model(acc, "centered", noise=noise)
    eiv = fit_model(acc, "eiv", noise=noise)
    assert np.abs(centered["array"]["phi"] - phi).max() > 0.1
    np.testing.assert_allclose(eiv["array"]["phi"], phi, atol=0.03)
    assert 0.5 < centered["noise_ratio"][0] < 3 and centered["noise_ratio"] == eiv["noise_ratio"]
    with pytest.raises(InputError, match="eiv"):
        fit_model(acc, "eiv")


def test_collect_history_keeps_every_sample(device):
    from nuc_warp.estimator import collect_history

    sim = simulate_sequence(40, 8, 12, block_length=10, bits=None, scene="uniform", seed=2)
    est = StatisticalEstimator(1, 8, 12, device, block=10, t_min=0.2, t_max=0.7)
    history = collect_history(est)
    expected = []
    for s in range(0, 40, 10):
        est.process(to_device_frames(sim.frames[s:s + 10], device))
        expected.append(tuple(m.copy() for m in est.parameter_maps()))  # numpy() views the live buffer
    assert len(history) == 4
    for (a, b), (ea, eb) in zip(history, expected):
        np.testing.assert_array_equal(a, ea)
        np.testing.assert_array_equal(b, eb)
    assert not np.array_equal(history[0][0], history[-1][0])


def test_model_takes_every_estimator_option_and_checks_the_truths_scale(tmp_path):
    from nuc_warp.cli import build_parser, main, method_parameters

    args = build_parser().parse_args(["model", "--tmin", "0.2", "--tmax", "0.7", "--noise-var", "1e-6", "--smoothing",
                                      "0.1", "--noncausal", "--window", "5", "--neighbourhood", "cross", "--adaptive",
                                      "--delta", "2", "--filter", "gaussian", "--sigma", "1.5", "--gate", "14",
                                      "--constraint", "none", "--estimator", "eiv"])
    assert method_parameters(args, 14.0, "statistical") == {"block": 16, "t_min": 0.2, "t_max": 0.7,
                                                             "noise_var": 1e-6, "smoothing": 0.1, "causal": False}
    lms = method_parameters(args, 14.0, "lms")
    assert lms["neighbourhood"] == "cross" and lms["adaptive"] and lms["gate"] == 1.0 and lms["window"] == 5
    rls = method_parameters(args, 14.0, "rls")
    assert rls["filter"] == "gaussian" and rls["sigma"] == 1.5 and rls["delta"] == 2 and rls["constraint"] == "none"
    sim, truth = str(tmp_path / "s.npy"), str(tmp_path / "s_truth.npz")
    assert main(["simulate", sim, "--frames", "8", "--shape", "8", "8", "--bits", "14"]) == 0
    assert main(["model", sim, "--truth", truth, "--bits", "16", "-o", str(tmp_path / "r"), "--quiet"]) == 2
    assert not os.path.exists(tmp_path / "r")
    # --phi or --drive-std without --block: one block, nothing would drift
    assert main(["simulate", str(tmp_path / "p.npy"), "--phi", "0.9", "0", "0", "0.9"]) == 2
    assert main(["simulate", str(tmp_path / "p.npy"), "--drive-std", "0.01", "0.01"]) == 2
