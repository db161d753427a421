"""Roughness kernel, PSNR definition, and the simulator's truth."""

import numpy as np
import pytest
import warp as wp

from nuc_warp.metrics import fit_to_scene, psnr, roughness, roughness_from_sums, roughness_numpy
from nuc_warp.simulate import gauss_markov_parameters, stationary_covariance, simulate_sequence


@pytest.mark.parametrize("kernel", ["sum_roughness_rows", "sum_roughness_rows_cpu"])
def test_roughness_kernels_match_numpy(device, rng, kernel):
    from nuc_warp.kernels import roughness as roughness_kernels

    if kernel.endswith("_cpu") and not wp.get_device(device).is_cpu:
        pytest.skip("CPU path")
    for h, w in ((13, 17), (9, 640)):  # 640: the CPU kernel's float32 lanes within a row
        images = rng.uniform(-0.5, 1.0, (5, h, w)).astype(np.float32)
        frames = wp.array(images.ravel(), dtype=wp.float32, device=device)
        sums = wp.empty(4 * 5 * h, dtype=wp.float64, device=device)
        wp.launch(getattr(roughness_kernels, kernel), 5 * h, inputs=[frames, h, w], outputs=[sums], device=device)
        got = roughness_from_sums(sums.numpy(), h)
        np.testing.assert_allclose(got, roughness_numpy(images), rtol=1e-6)
        if kernel == "sum_roughness_rows_cpu" or not wp.get_device(device).is_cpu:
            np.testing.assert_allclose(roughness(frames, h, w), got, rtol=1e-12)


def test_roughness_of_known_images():
    flat = np.full((1, 4, 5), 2.0)
    assert roughness_numpy(flat)[0] == 0.0
    ramp = np.tile(np.arange(5.0), (4, 1))[None]  # horizontal steps of 1: 4*4 / sum 40
    assert roughness_numpy(ramp)[0] == pytest.approx(16 / 40)


def test_psnr_ignores_global_gain_and_offset(rng):
    scene = rng.uniform(0.2, 0.7, (16, 16))
    assert psnr(3.0 * scene - 1.0, scene) > 200.0  # exact up to rounding
    noisy = scene + rng.normal(0, 0.01, scene.shape)
    expected = 20 * np.log10((scene.max() - scene.min()) / np.sqrt(np.mean((fit_to_scene(noisy, scene) - scene) ** 2)))
    assert psnr(2.0 * noisy + 5.0, scene) == pytest.approx(expected)


def test_simulated_frames_follow_the_detector_model():
    sim = simulate_sequence(30, 20, 24, block_length=10, read_noise=0.0, bits=None, seed=3)
    assert sim.gain.shape == (3, 20, 24) and sim.frames.shape == sim.scene.shape == (30, 20, 24)
    for t in (0, 15, 29):
        a, b = sim.truth_at(t)
        np.testing.assert_allclose(sim.frames[t], a * sim.scene[t] + b, rtol=1e-5, atol=1e-6)
    # several blocks: the first is drawn from the drift's stationary distribution,
    # std 0.005 / sqrt(1 - 0.9^2) = 0.0115 for phi = 0.9 I
    assert 0.0105 < sim.gain[0].std() < 0.0125 and 0.0105 < sim.offset[0].std() < 0.0125
    spread = simulate_sequence(30, 20, 24, block_length=10, read_noise=0.0, bits=None, seed=3, start="spread")
    assert 0.04 < spread.gain[0].std() < 0.06 and 0.04 < spread.offset[0].std() < 0.06
    one = simulate_sequence(30, 20, 24, read_noise=0.0, bits=None, seed=3)  # one block: the spreads
    assert 0.04 < one.gain[0].std() < 0.06 and 0.04 < one.offset[0].std() < 0.06


def test_stationary_start_gives_unbiased_yule_walker():
    """The issue's Phi: from a stationary start, Yule-Walker on the true
    history recovers it within the sampling error (the old start around a
    spread of 0.05 gave [[0.924, -0.306], [0.102, 0.820]])."""
    phi = np.array([[0.9, -0.3], [0.1, 0.8]])
    sigma = stationary_covariance(phi, 0.0, (0.005, 0.005))
    np.testing.assert_allclose(sigma, phi @ sigma @ phi.T + 0.005**2 * np.eye(2), atol=1e-15)
    a, b = gauss_markov_parameters(30, 48, 64, np.random.default_rng(0), phi=phi, drive_std=(0.005, 0.005))
    x = np.stack([a - 1.0, b - 0.05], axis=1).reshape(30, 2, -1)
    r0 = np.einsum("kin,kjn->ij", x, x) / x[:, 0].size
    r1 = np.einsum("kin,kjn->ij", x[:-1], x[1:]) / x[:-1, 0].size
    np.testing.assert_allclose(r1.T @ np.linalg.inv(r0), phi, atol=0.01)
    np.testing.assert_allclose(r0, sigma, rtol=0.05, atol=2e-6)


def test_simulated_drift_follows_phi():
    """Block-to-block regression of the deviations recovers the full Phi."""
    phi = np.array([[0.8, 0.1], [-0.2, 0.6]])
    sim = simulate_sequence(200, 40, 50, block_length=1, phi=phi, drive_std=(0.01, 0.01), read_noise=0.0,
                            bits=None, seed=5)
    d = np.stack([sim.gain - 1.0, sim.offset - 0.05], axis=1).reshape(200, 2, -1)
    x0 = d[:-1].transpose(1, 0, 2).reshape(2, -1)
    x1 = d[1:].transpose(1, 0, 2).reshape(2, -1)
    fit = (x1 @ x0.T) @ np.linalg.inv(x0 @ x0.T)
    np.testing.assert_allclose(fit, phi, atol=0.02)


def test_quantised_frames_are_counts():
    sim = simulate_sequence(4, 8, 8, bits=12, seed=1)
    assert sim.frames.dtype == np.uint16 and sim.frames.max() <= 4095 and sim.full_scale == 4095
