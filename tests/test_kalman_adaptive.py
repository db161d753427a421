"""The single-pass adaptive Kalman filter (--model-from adaptive): its model
after all blocks is the one --model-from self fits to the same blocks, it
starts as the statistical method, a failed refit keeps the model, and its
state round-trips."""

import json

import numpy as np
import pytest

from nuc_warp import StatisticalEstimator
from nuc_warp.estimator import collect_history, to_device_frames
from nuc_warp.kalman import KalmanEstimator, fit_self_model
from nuc_warp.kalman_adaptive import ADAPT_EVERY, PRIOR_VARIANCE, AdaptiveKalmanEstimator

from test_kalman import NOISE, PHI, T_MAX, T_MIN, drift_sequence, saved_drift_sequence

COMMON = dict(block=100, t_min=T_MIN, t_max=T_MAX, noise_var=NOISE**2)


def gains(history, start=0):
    return np.array([h[0].ravel() for h in history])[start:]


def rmse(history, truth, start):
    return float(np.sqrt(((gains(history, start) - truth[start:len(history)].reshape(len(history) - start, -1)) ** 2)
                         .mean()))


def test_adaptive_model_is_the_self_fit_and_filters_nearly_as_well(device):
    # slow drift (driving std 0.02, Phi [[0.9, -0.3], [0.1, 0.8]], L = 100), 30 blocks of 32x40.
    # Measured (CPU): gain RMSE vs truth over blocks >= 5: statistical 0.0456, adaptive 0.0291, self-fitted 0.0255;
    # over blocks >= 8 (after the first refit): 0.0456, 0.0261, 0.0255
    sim, frames = drift_sequence(height=32, width=40, seed=0)
    fit = fit_self_model([frames], 1, 32, 40, device, **COMMON)
    adaptive = AdaptiveKalmanEstimator(1, 32, 40, device, adapt_every=8, **COMMON)
    self_fitted = KalmanEstimator(1, 32, 40, device, phi=fit["phi"], q=fit["q"], mean=fit["mean"], **COMMON)
    statistical = StatisticalEstimator(1, 32, 40, device, **COMMON)
    histories = {}
    for name, est in (("adaptive", adaptive), ("self", self_fitted), ("statistical", statistical)):
        histories[name] = collect_history(est)
        est.process(to_device_frames(frames, device))
        est.finish()
    # after all 30 blocks: the model --model-from self fits to them (refits at 8, 16, 24 and the end)
    np.testing.assert_allclose(adaptive.phi, fit["phi"], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(adaptive.q, fit["q"], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(adaptive.mean_x, fit["mean"], rtol=1e-12, atol=1e-15)
    final = adaptive.adaptive_model(0)
    assert (final["refits"], final["refit_failures"], final["blocks"]) == (4, 0, 30)
    np.testing.assert_allclose(final["phi"], PHI, atol=0.03)
    # the device model is the host's
    packed = adaptive.model.numpy()[0]
    np.testing.assert_array_equal(packed[:4], adaptive.phi[0].ravel())
    # until the first refit (the prior: Phi = I, Q -> infinity) it is the statistical method; the refit at
    # the 8th block end comes before that block's update, so the 8th estimate is the filter's
    np.testing.assert_allclose(gains(histories["adaptive"])[:7], gains(histories["statistical"])[:7], rtol=0,
                               atol=1e-6)
    assert abs(gains(histories["adaptive"])[7] - gains(histories["statistical"])[7]).max() > 1e-3
    truth = sim.gain
    got = {name: rmse(h, truth, 5) for name, h in histories.items()}
    after = {name: rmse(h, truth, 8) for name, h in histories.items()}
    assert got["adaptive"] < 0.7 * got["statistical"], got
    assert got["self"] < got["adaptive"] < 1.2 * got["self"], got
    assert after["adaptive"] < 1.05 * after["self"], after


def test_batch_images_get_their_own_models_and_estimated_range(device):
    # two images, the second another drift in another range; the range estimated from each one's first block
    frames = [drift_sequence(blocks=12, block=50, height=8, width=10, seed=s)[1] for s in (2, 3)]
    batch = np.stack([frames[0], 0.7 * frames[1] + 0.2], axis=1)
    params = dict(block=50, noise_var=NOISE**2)
    fit = fit_self_model([batch], 2, 8, 10, device, **params)
    est = AdaptiveKalmanEstimator(2, 8, 10, device, adapt_every=5, **params)
    est.process(to_device_frames(batch, device))
    est.finish()
    np.testing.assert_allclose(est.t_min, fit["t_min"], rtol=1e-12)
    np.testing.assert_allclose(est.phi, fit["phi"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(est.mean_x, fit["mean"], rtol=1e-9, atol=1e-12)
    assert not np.allclose(est.t_min[0], est.t_min[1], atol=0.05)
    assert not np.allclose(est.phi[0], est.phi[1], atol=0.01)
    assert est.refits.tolist() == [3, 3] and est.model_blocks.tolist() == [12, 12]


def test_a_failed_refit_keeps_the_model_and_is_counted(device, monkeypatch):
    import nuc_warp.kalman_adaptive as adaptive_module

    sim, frames = drift_sequence(blocks=8, block=50, height=8, width=10, seed=4)
    est = AdaptiveKalmanEstimator(1, 8, 10, device, adapt_every=1, block=50, t_min=T_MIN, t_max=T_MAX,
                                  noise_var=NOISE**2)
    dev = to_device_frames(frames, device)
    pixels = 8 * 10
    # blocks 1 and 2: fewer than the 3 the fit needs; block 3: the fit of 3 blocks of 80 pixels is unstable
    # (phi ~ [[1.18, -0.70], [0.02, 1.01]]): the prior stays
    est.process(dev[:3 * 50 * pixels])
    assert est.refit_failures.tolist() == [3] and est.refits.tolist() == [0]
    assert "block 3: the model fitted to the statistical history is not stable" in est.last_failure[0]
    np.testing.assert_array_equal(est.phi[0], np.eye(2))
    np.testing.assert_array_equal(est.q[0], PRIOR_VARIANCE * np.eye(2))
    est.process(dev[3 * 50 * pixels:4 * 50 * pixels])
    assert est.refits.tolist() == [1] and est.model_blocks.tolist() == [4]
    assert np.abs(np.linalg.eigvals(est.phi[0])).max() < 1
    good = est.phi[0].copy(), est.q[0].copy(), est.mean_x[0].copy(), est.model.numpy().copy()
    # an unstable Phi that passes the fit's own check, then a non-finite model: both kept out
    models = iter([(np.array([[1.05, 0.0], [0.0, 0.5]]), 1e-4 * np.eye(2), np.array([1.0, 0.05]), False, None),
                   (np.full((2, 2), np.nan), 1e-4 * np.eye(2), np.array([1.0, 0.05]), False, None)])
    monkeypatch.setattr(adaptive_module, "_fit_image", lambda *a: next(models))
    est.process(dev[4 * 50 * pixels:5 * 50 * pixels])
    assert "spectral radius" in est.last_failure[0]
    est.process(dev[5 * 50 * pixels:6 * 50 * pixels])
    assert est.refit_failures.tolist() == [5] and est.refits.tolist() == [1] and est.model_blocks.tolist() == [4]
    assert "finite" in est.last_failure[0]
    for kept, now in zip(good, (est.phi[0], est.q[0], est.mean_x[0], est.model.numpy())):
        np.testing.assert_array_equal(kept, now)
    assert np.isfinite(est.detector_gain.numpy()).all() and np.isfinite(est.gain.numpy()).all()
    monkeypatch.undo()
    est.process(dev[6 * 50 * pixels:])
    est.finish()
    assert est.refits.tolist() == [3] and est.model_blocks.tolist() == [8]
    assert est.adaptive_model(0)["refit_failures"] == 5
    assert np.abs(est.gain.numpy() - 1 / sim.gain[-1].ravel()).mean() < 0.05


def test_state_round_trip_resumes_identically(device):
    # a checkpoint mid-block, after two refits: the resumed filter equals the uninterrupted one
    _, frames = drift_sequence(blocks=10, block=40, height=16, width=20, seed=6)
    params = dict(adapt_every=3, block=40, noise_var=NOISE**2)  # the range estimated (in the state)
    dev = to_device_frames(frames, device)
    cut = (7 * 40 + 13) * 320
    whole = AdaptiveKalmanEstimator(1, 16, 20, device, **params)
    out_whole = whole.process(dev).numpy()
    whole.finish()
    first = AdaptiveKalmanEstimator(1, 16, 20, device, **params)
    out_first = first.process(dev[:cut]).numpy()
    state = first.state_dict()
    assert first.refits.tolist() == [2] and {"model", "adapt_sum_zz", "adapt_noise", "adapt_count"} <= set(state)
    resumed = AdaptiveKalmanEstimator(1, 16, 20, device, **params)
    resumed.load_state_dict(state)
    out_rest = resumed.process(dev[cut:]).numpy()
    resumed.finish()
    np.testing.assert_array_equal(np.concatenate([out_first, out_rest]), out_whole)
    for name in ("detector_gain", "detector_offset", "p_ab", "gain", "model", "stat_gain"):
        np.testing.assert_array_equal(getattr(resumed, name).numpy(), getattr(whole, name).numpy(), err_msg=name)
    assert resumed.adaptive_model(0) == whole.adaptive_model(0)
    assert whole.adaptive_model(0)["refits"] == 4  # blocks 3, 6, 9 and the end (10)


def test_cli_model_from_adaptive_end_to_end(tmp_path, capsys):
    from nuc_warp.cli import build_parser, main
    from nuc_warp.exr import read_exr

    sim = saved_drift_sequence(tmp_path)
    out = tmp_path / "out"
    argv = ["correct", str(tmp_path / "sim.npy"), "--bits", "14", "-o", str(out), "--quiet", "--device", "cpu",
            "--method", "kalman", "--block", "50", "--tmin", "0.2", "--tmax", "0.7", "--noise-var", str(NOISE**2),
            "--units", "normalized", "--float", "--model-from", "adaptive"]
    assert main(argv + ["--adapt-every", "4"]) == 0
    assert "kalman model refitted 3 time(s)" in capsys.readouterr().out
    run = json.loads((out / "run.json").read_text())
    assert run["parameters"]["model"] == "adaptive (generalized, eiv, every 4 blocks)"
    assert run["parameters"]["phi"] == [[1.0, 0.0], [0.0, 1.0]] and run["parameters"]["adapt_every"] == 4
    model = run["kalman_model"]
    assert (model["refits"], model["refit_failures"], model["blocks"]) == (3, 0, 12)
    # the library's filter of the same frames
    frames = sim.frames.astype(np.float32) / np.float32(sim.full_scale)
    est = AdaptiveKalmanEstimator(1, 16, 20, "cpu", adapt_every=4, block=50, t_min=T_MIN, t_max=T_MAX,
                                  noise_var=NOISE**2)
    est.process(to_device_frames(frames, "cpu"))
    est.finish()
    np.testing.assert_allclose(model["phi"], est.phi[0], rtol=0, atol=1e-5)  # the reader normalises in float64
    maps, attrs = read_exr(str(out / "parameters.exr"))
    np.testing.assert_allclose(maps[:, :, attrs["channelnames"].index("gain")], est.parameter_maps()[0][0], rtol=0,
                               atol=1e-5)
    assert json.loads(attrs["nucwarp:kalman_model"])["refits"] == 3
    assert f"(default {ADAPT_EVERY})" in build_parser()._subparsers._group_actions[0].choices["correct"].format_help()
    for bad, message in ((["--adapt-every", "0"], "--adapt-every is a number of blocks >= 1"),
                         (["--phi", "0.9", "0", "0", "0.8", "--q", "1e-4", "0", "1e-4", "--mean", "1", "0"],
                          "--model-from would choose otherwise"),
                         (["--model-method", "statistical"], "not of --model-from adaptive")):
        assert main(argv + ["--overwrite"] + bad) == 2
        assert message in capsys.readouterr().err
    assert main(argv[:-2] + ["--adapt-every", "4", "--overwrite"]) == 2
    assert "--adapt-every is the refit interval of --model-from adaptive" in capsys.readouterr().err
    # no refit succeeds (2 blocks: the fit needs 3): the summary says the frames are the statistical method's
    np.save(tmp_path / "short.npy", sim.frames[:100])
    argv[1] = str(tmp_path / "short.npy")
    assert main(argv + ["--overwrite"]) == 0
    assert "WARNING: no refit of the Kalman model succeeded" in capsys.readouterr().out
    assert json.loads((out / "run.json").read_text())["kalman_model"]["refits"] == 0
