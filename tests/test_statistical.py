"""Statistical block algorithm: moments vs float64, recovery of a and b, masks."""

import numpy as np
import pytest
import warp as wp

from nuc_warp import InputError, StatisticalEstimator
from nuc_warp.estimator import collect_history, to_device_frames
from nuc_warp.kernels import block_stats
from nuc_warp.reference import block_estimate
from nuc_warp.statistical import KERNELS
from nuc_warp.simulate import simulate_sequence


@pytest.mark.parametrize("kernel", ["pixels", "image"])
def test_float32_moments_match_float64_over_4000_frames(device, rng, kernel):
    """16-bit counts with a large mean and a small spread: the hard case for
    float32 sums of y and y^2."""
    if kernel == "image" and not wp.get_device(device).is_cpu:
        pytest.skip("the per-image kernel is the CPU path")
    n_frames, n = 4000, 257
    counts = np.clip(np.rint(rng.normal(40000.0, 30.0, (n_frames, n))), 0, 65535).astype(np.uint16)
    y = counts.astype(np.float32) / np.float32(65535)
    frames = wp.array(y.ravel(), dtype=wp.float32, device=device)
    shift = wp.zeros(n, dtype=wp.float32, device=device)
    mean = wp.zeros(n, dtype=wp.float32, device=device)
    m2 = wp.zeros(n, dtype=wp.float32, device=device)
    ones = wp.ones(n, dtype=wp.float32, device=device)
    for t in range(0, n_frames, 500):  # runs of 500 frames per launch
        inputs = [frames, t * n, 500, float(t + 1), ones, ones, 0]
        if kernel == "image":  # one image of 1 x n
            wp.launch(block_stats.accumulate_moments_image, 1, inputs=inputs + [1, n],
                      outputs=[shift, mean, m2, frames], device=device)
        else:
            wp.launch(block_stats.accumulate_moments, n, inputs=inputs, outputs=[shift, mean, m2, frames],
                      device=device)
    y64 = counts.astype(np.float64) / 65535
    var32 = m2.numpy().astype(np.float64) / (n_frames - 1)
    mean32 = shift.numpy().astype(np.float64) + mean.numpy()
    np.testing.assert_allclose(mean32, y64.mean(axis=0), rtol=1e-7)  # < 0.005 counts
    np.testing.assert_allclose(var32, y64.var(axis=0, ddof=1), rtol=1e-4)
    # what naive float32 sums would give: far off (shows why Welford is used)
    s1 = np.zeros(n, np.float32)
    s2 = np.zeros(n, np.float32)
    for row in y:
        s1 += row
        s2 += row * row
    naive = (s2 - s1 * s1 / np.float32(n_frames)) / np.float32(n_frames - 1)
    assert np.abs(naive - y64.var(axis=0, ddof=1)).max() > 10 * np.abs(var32 - y64.var(axis=0, ddof=1)).max()


@pytest.mark.parametrize("device_name", ["cpu", "cuda"])
def test_every_kernel_gives_the_same_block_estimate(device_name, rng):
    if device_name == "cuda" and not wp.get_cuda_device_count():
        pytest.skip("no CUDA device")
    device = "cuda:0" if device_name == "cuda" else "cpu"
    frames = rng.uniform(0.2, 0.7, (50, 2, 9, 12)).astype(np.float32)
    runs = [("image", 50), ("x4", 50), ("pixels", 50), ("image", 7), ("x4", 7), ("pixels", 1)]
    if device_name == "cuda":
        runs = [run for run in runs if run[0] != "image"]
    maps = []
    for kernel, chunk in runs:
        est = StatisticalEstimator(2, 9, 12, device, block=20, t_min=0.2, t_max=0.7)
        est.kernel = kernel
        corrected = np.concatenate([est.process(to_device_frames(frames[s:s + chunk], device)).numpy()
                                    for s in range(0, 50, chunk)])
        maps.append((corrected, *est.parameter_maps()))
    assert np.abs(maps[0][2]).max() > 0.05  # the offsets were estimated
    for other in maps[1:]:  # the image kernel multiplies by 1/count instead of dividing: 1-ulp differences
        for a, b in zip(maps[0], other):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("shape,misaligned", [((2, 9, 12), True), ((1, 9, 11), False)])
def test_x4_falls_back_on_a_misaligned_buffer_or_size(device, rng, shape, misaligned):
    """Frames in a buffer that is not 16-byte aligned, or B*H*W % 4 != 0: the
    "x4" accumulation runs on ``pixels`` and still matches NumPy."""
    frames = rng.uniform(0.2, 0.7, (40, *shape)).astype(np.float32)
    flat = np.concatenate([[0.0] * misaligned, frames.ravel()]).astype(np.float32)
    device_frames = wp.array(flat, dtype=wp.float32, device=device)[int(misaligned):]
    est = StatisticalEstimator(*shape, device, block=20, t_min=0.2, t_max=0.7)
    est.kernel = "x4"
    arrays = (device_frames, est.mean, est.m2, est.shift)
    assert est.variants.for_step("x4", est.num_pixels, 0, arrays).name == "pixels"
    corrected = est.process(device_frames).numpy().reshape(frames.shape)
    a1, b1, _ = block_estimate(frames[:20], 0.2, 0.7)
    a2, b2, _ = block_estimate(frames[20:], 0.2, 0.7)
    np.testing.assert_allclose(corrected[:20], frames[:20])  # the first block: identity (causal)
    np.testing.assert_allclose(corrected[20:], (frames[20:] - b1) / a1, rtol=1e-4, atol=1e-5)
    a, b = est.parameter_maps()
    np.testing.assert_allclose(a, a2, rtol=1e-4)
    np.testing.assert_allclose(b, b2, atol=1e-5)
    assert np.abs(b2).max() > 0.05  # the offsets were estimated


def test_unknown_or_unsupported_kernel_is_an_error(device):
    est = StatisticalEstimator(1, 8, 8, device, block=4)
    with pytest.raises(InputError, match="unknown statistical kernel 'x8': expected one of image, x4, pixels"):
        est.kernel = "x8"
    if wp.get_device(device).is_cuda:
        with pytest.raises(InputError, match="statistical kernel 'image' runs on cpu only"):
            est.kernel = "image"
    assert KERNELS.default(wp.get_device("cpu"), 0, 99) == "image"
    if wp.get_cuda_device_count():
        assert KERNELS.default(wp.get_device("cuda:0"), 0, 100) == "x4"
        assert KERNELS.default(wp.get_device("cuda:0"), 0, 99) == "pixels"


def test_recovers_true_gain_and_offset_on_uniform_irradiance(device):
    t_min, t_max = 0.2, 0.7
    sim = simulate_sequence(2000, 32, 40, scene="uniform", scene_range=(t_min, t_max), gain_spread=0.05,
                            offset_spread=0.05, drive_std=(0.0, 0.0), read_noise=0.002, seed=11)
    frames = sim.frames.astype(np.float32) / np.float32(sim.full_scale)
    est = StatisticalEstimator(1, 32, 40, device, block=2000, t_min=t_min, t_max=t_max, noise_var=0.002**2)
    est.process(to_device_frames(frames, device))
    a, b = est.parameter_maps()
    a_ref, b_ref, _ = block_estimate(frames, t_min, t_max, 0.002**2)
    np.testing.assert_allclose(a[0], a_ref, rtol=1e-3)  # kernel vs float64 NumPy
    np.testing.assert_allclose(b[0], b_ref, atol=1e-3)
    # vs the truth: sampling error of a variance over 2000 uniform frames ~ 1 %
    err_a, err_b = np.abs(a[0] - sim.gain[0]), np.abs(b[0] - sim.offset[0])
    assert err_a.mean() < 0.01 and np.quantile(err_a, 0.99) < 0.03, (err_a.mean(), err_a.max())
    assert err_b.mean() < 0.006 and np.quantile(err_b, 0.99) < 0.015, (err_b.mean(), err_b.max())


def test_dead_and_saturated_pixels_are_masked_and_stay_finite(device):
    sim = simulate_sequence(128, 16, 20, scene="uniform", scene_range=(0.2, 0.7), seed=3)
    frames = sim.frames.astype(np.float32) / np.float32(sim.full_scale)
    frames[:, 3, 4] = 0.0  # dead
    frames[:, 7, 9] = 1.0  # saturated
    est = StatisticalEstimator(1, 16, 20, device, block=64, t_min=0.2, t_max=0.7)
    corrected = est.process(to_device_frames(frames, device)).numpy().reshape(frames.shape)
    mask = est.invalid_mask()[0]
    assert mask[3, 4] == 1 and mask[7, 9] == 1 and mask.sum() == 2
    assert [c.tolist() for c in est.invalid_counts] == [[2], [2]]
    assert np.isfinite(corrected).all()
    a, b = est.parameter_maps()
    assert a[0, 3, 4] == 1.0 and b[0, 3, 4] == 0.0  # identity kept: no valid block yet


def test_noncausal_pass_and_history_once_per_block(device):
    sim = simulate_sequence(60, 12, 14, scene="uniform", seed=4)
    frames = to_device_frames(sim.frames / np.float32(sim.full_scale), device)
    est = StatisticalEstimator(1, 12, 14, device, block=30, t_min=0.2, t_max=0.7, causal=False)
    history = collect_history(est)
    assert est.lookahead == 30
    est.accumulate(frames)
    assert len(history) == 2
    corrected = est.correct(frames).numpy().reshape(60, 12, 14)
    a, b = history[-1]
    y = sim.frames[0] / np.float32(sim.full_scale)
    np.testing.assert_allclose(corrected[0], (y - b[0]) / a[0], rtol=1e-5, atol=1e-6)


def test_estimated_range_equalises_the_pixels(device):
    sim = simulate_sequence(1000, 16, 20, scene="uniform", scene_range=(0.3, 0.6), seed=8, read_noise=0.0)
    frames = sim.frames.astype(np.float32) / np.float32(sim.full_scale)
    est = StatisticalEstimator(1, 16, 20, device, block=500, causal=False)
    est.accumulate(to_device_frames(frames[:500], device))
    corrected = est.correct(to_device_frames(frames[:500], device)).numpy().reshape(500, 16, 20)
    # every pixel now has the same mean and spread (up to sampling error)
    assert corrected.mean(axis=0).std() < 0.004
    assert corrected.std(axis=0).std() / corrected.std(axis=0).mean() < 0.01
    assert est.t_max - est.t_min == pytest.approx(0.3, rel=0.05)


def test_noise_variance_from_a_flat_field(rng):
    from nuc_warp.io import ArrayReader
    from nuc_warp.statistical import temporal_noise_variance

    sigma = 3.0  # counts
    flat = np.clip(np.rint(2000 + rng.normal(0, 40, (1, 16, 20)) + rng.normal(0, sigma, (300, 16, 20))), 0,
                   65535).astype(np.uint16)
    got = temporal_noise_variance(ArrayReader(flat, bits=14), chunk_frames=7)
    expected = flat.astype(np.float64).var(axis=0, ddof=1).mean() / (2**14 - 1) ** 2
    assert got == pytest.approx(expected, rel=1e-9)
    assert np.sqrt(got) * (2**14 - 1) == pytest.approx(np.sqrt(sigma**2 + 1 / 12), rel=0.05)  # + quantisation


def test_bad_statistical_parameters():
    for kw in ({"block": 1}, {"t_min": 0.5}, {"t_min": 0.5, "t_max": 0.4}, {"noise_var": -1.0},
               {"smoothing": 1.0}):
        with pytest.raises(InputError):
            StatisticalEstimator(1, 8, 8, "cpu", **kw)


@pytest.mark.parametrize("method", ["statistical", "kalman"])
def test_invalid_counts_are_counted_on_the_device_per_block_and_image(device, rng, monkeypatch, method):
    # per block and image, the pixels with no variance (a NumPy count of the
    # same frames), over more blocks than the device buffer first holds (it grows)
    # and a partial last block
    from nuc_warp import statistical
    from nuc_warp.kalman import KalmanEstimator

    monkeypatch.setattr(statistical, "INVALID_SLOTS", 2)
    block, blocks, batch, shape = 8, 5, 2, (6, 10)
    frames = rng.uniform(0.2, 0.7, (block * blocks + 3, batch, *shape)).astype(np.float32)
    static = rng.random((blocks + 1, batch, *shape)) < 0.15  # static pixels of each block
    for k in range(blocks + 1):
        t = slice(k * block, (k + 1) * block)
        frames[t][:, static[k]] = frames[k * block][static[k]]
    kind = StatisticalEstimator if method == "statistical" else KalmanEstimator
    est = kind(batch, *shape, device, block=block, t_min=0.2, t_max=0.7)
    est.process(to_device_frames(frames[:20], device))  # runs across chunk and block boundaries
    est.process(to_device_frames(frames[20:], device))
    est.finish()
    expected = [(np.ptp(frames[k * block:(k + 1) * block], axis=0) == 0).reshape(batch, -1).sum(axis=1)
                for k in range(blocks + 1)]
    assert [c.tolist() for c in expected] == [s.reshape(batch, -1).sum(axis=1).tolist() for s in static]
    counts = est.invalid_counts
    assert len(counts) == blocks + 1 and all(c.dtype == np.int64 and c.shape == (batch,) for c in counts)
    assert [c.tolist() for c in counts] == [c.tolist() for c in expected]
    assert est.invalid_mask().sum() == expected[-1].sum()


@pytest.mark.parametrize("method", ["statistical", "kalman"])
def test_block_ends_are_captured_in_a_cuda_graph(device, rng, method):
    # no host round trip at a block end: a graph of process() over two block
    # ends replays the same parameters, invalid counts and corrected frames
    from nuc_warp.kalman import KalmanEstimator

    if not wp.get_device(device).is_cuda:
        pytest.skip("CUDA graphs need a CUDA device")
    block, batch, shape = 8, 2, (6, 12)
    frames = rng.uniform(0.2, 0.7, (2 * block, batch, *shape)).astype(np.float32)
    frames[:, 0, 1, 2] = 0.4  # static: invalid in both blocks
    frames[block:, 1, 3, 4] = 0.6  # invalid in the second
    kind = StatisticalEstimator if method == "statistical" else KalmanEstimator
    eager, graphed = (kind(batch, *shape, device, block=block, t_min=0.2, t_max=0.7) for _ in range(2))
    y = to_device_frames(frames, device)
    expected = eager.process(y).numpy()
    out = wp.empty_like(y)
    with wp.ScopedCapture(device=device) as capture:
        graphed.process(y, out)
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(out.numpy(), expected)
    assert [c.tolist() for c in graphed.invalid_counts] == [[1, 0], [1, 1]] == \
        [c.tolist() for c in eager.invalid_counts]
    for name in ("detector_gain", "detector_offset", "gain", "offset"):
        np.testing.assert_array_equal(getattr(graphed, name).numpy(), getattr(eager, name).numpy())
