"""Gated LMS (Hardie et al. 2009) keeps a static scene's contrast where plain LMS burns it in."""

import json

import numpy as np
import pytest

from nuc_warp import LMSEstimator
from nuc_warp.estimator import to_device_frames
from nuc_warp.metrics import mean_psnr
from nuc_warp.reference import window_sum
from nuc_warp.simulate import simulate_sequence

from conftest import shared_data

FULL_SCALE_14 = 16383.0  # Lepton counts are 14-bit


def local_contrast(frame):
    """RMS of a frame (H, W) less its 3x3 box mean: the detail that LMS,
    whose desired image is that mean, erases from a static scene."""
    total, count = window_sum(frame[None].astype(np.float64), 1)
    return float(np.sqrt(np.mean((frame - total[0] / count[0]) ** 2)))


def run(frames, device, **params):
    n, h, w = frames.shape
    est = LMSEstimator(1, h, w, device, step=0.05, **params)
    return est.process(to_device_frames(frames, device)).numpy().reshape(frames.shape)


@pytest.fixture(scope="module")
def lepton():
    return np.load(shared_data("lepton_static_160x120.npy")).astype(np.float32) / FULL_SCALE_14


def test_gate_keeps_the_contrast_of_a_real_static_scene(device, lepton):
    """The real Lepton sequence (100 frames: dark field, a small warm animal
    moving), then its last frame held for 500 frames with read noise of
    2.9 counts (the sequence's own temporal noise): gate 20 counts."""
    rng = np.random.default_rng(3)
    still = lepton[-1]
    noise = rng.normal(0.0, 2.9 / FULL_SCALE_14, (500, *still.shape)).astype(np.float32)
    frames = np.concatenate([lepton, still + noise])
    raw = local_contrast(still)
    plain = local_contrast(run(frames, device)[-50:].mean(axis=0))
    gated_out = run(frames, device, gate=20.0 / FULL_SCALE_14)
    gated = local_contrast(gated_out[-50:].mean(axis=0))  # the noise averaged out
    # measured on CPU: 0.11 (plain) and 0.99 (gated) of the raw local contrast
    assert plain < 0.3 * raw, (plain, raw)
    assert gated >= 0.9 * raw, (gated, raw)
    # the warm animal (the frame's peak above its median) survives too
    peak = still.max() - np.median(still)
    assert gated_out[-1].max() - np.median(gated_out[-1]) >= 0.9 * peak


def test_gate_keeps_a_repeated_real_frame(device, lepton):
    frames = np.repeat(lepton[:1], 500, axis=0)
    raw = local_contrast(lepton[0])
    assert local_contrast(run(frames, device)[-1]) < 0.1 * raw  # measured 0.03
    np.testing.assert_array_equal(run(frames, device, gate=20.0 / FULL_SCALE_14)[-1], lepton[0])


def test_gate_keeps_a_simulated_scene_that_stops_moving(device):
    """A panned texture with FPN (gain and offset spread 5 %) for 300 frames,
    then the scene stands still for 500 frames; read noise 0.001."""
    sim = simulate_sequence(300, 48, 64, gain_spread=0.05, offset_spread=0.05, drive_std=(0.0, 0.0), read_noise=0.0,
                            bits=None, seed=7)
    scene = np.concatenate([sim.scene, np.repeat(sim.scene[-1:], 500, axis=0)])
    rng = np.random.default_rng(5)
    frames = (sim.gain[0] * scene + sim.offset[0] + rng.normal(0.0, 0.001, scene.shape)).astype(np.float32)
    plain = run(frames, device)
    gated = run(frames, device, gate=0.005)
    moving = slice(250, 300)
    # while the scene moves the gated LMS corrects the FPN as well as plain LMS
    psnr_raw = mean_psnr(frames[moving], scene[moving])
    assert mean_psnr(gated[moving], scene[moving]) > psnr_raw + 8.0
    assert mean_psnr(gated[moving], scene[moving]) > mean_psnr(plain[moving], scene[moving]) - 1.0
    # 500 frames later: the scene's contrast, against the true scene's
    truth = local_contrast(scene[-1])
    assert local_contrast(plain[-1]) < 0.5 * truth  # measured 0.26
    assert local_contrast(gated[-1]) >= 0.9 * truth  # measured 1.16 (residual FPN included)
    assert gated[-1].std() >= 0.9 * scene[-1].std()  # measured 0.99 (plain LMS 0.59)


def test_cli_gate_is_in_input_counts(tmp_path, lepton):
    """``correct --gate 20`` on 14-bit counts: the gate is 20/16383 in
    normalised units (metadata), and a still frame is kept exactly."""
    from nuc_warp.cli import main
    from nuc_warp.exr import read_exr

    counts = np.rint(lepton[:1, :60, :80] * FULL_SCALE_14).astype(np.uint16)
    np.save(tmp_path / "still.npy", np.repeat(counts, 300, axis=0))
    last = {}
    for name, extra in (("plain", []), ("gated", ["--gate", "20"])):
        out = tmp_path / name
        assert main(["correct", str(tmp_path / "still.npy"), "--bits", "14", "-o", str(out), "--float", "--quiet",
                     "--device", "cpu", *extra]) == 0
        last[name], attrs = read_exr(str(out / "frame_000299.exr"))
    assert json.loads(attrs["nucwarp:parameters"])["gate"] == pytest.approx(20.0 / FULL_SCALE_14)
    raw = counts[0].astype(np.float64)
    np.testing.assert_allclose(last["gated"][..., 0], raw, rtol=1e-6)
    assert local_contrast(last["plain"][..., 0]) < 0.1 * local_contrast(raw)
