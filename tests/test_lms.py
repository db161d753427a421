"""LMS kernels against the NumPy reference, and LMS on a simulated sequence."""

import numpy as np
import pytest
import warp as wp

from nuc_warp import LMSEstimator
from nuc_warp.estimator import collect_history, to_device_frames
from nuc_warp import InputError
from nuc_warp.lms import KERNELS, step_bound
from nuc_warp.metrics import mean_psnr, roughness_numpy
from nuc_warp.reference import lms_step, lms_step_fast, local_variance
from nuc_warp.simulate import simulate_sequence

RTOL = 1e-5  # float32 kernels vs float32 NumPy over several frames


ADAPTIVE_SCALE = 0.2  # frames uniform in [0.1, 0.9]: local deviations ~0.2, so the adaptive step acts
GATE = 0.05


def run_reference(frames, step, radius, cross, adaptive, gate=0.0):
    n, b, h, w = frames.shape
    g = np.ones((b, h, w), np.float32)
    o = np.zeros((b, h, w), np.float32)
    last = frames[0].copy()  # the gate's first reference: the first frame
    out = []
    for t in range(n):
        g, o, x, last = lms_step(frames[t], g, o, np.float32(step), radius, cross, adaptive, ADAPTIVE_SCALE, gate,
                                 last)
        out.append(x)
    return g, o, np.stack(out)


def gated_frames(rng, n, b, h, w):
    """Frames whose pixels keep their level up to noise of +-GATE/4, or jump
    by more than 2*GATE (40 % of the pixels per frame): no change near the
    threshold, where float32 rounding would decide."""
    level = rng.uniform(0.3, 0.7, (b, h, w))
    frames = []
    for t in range(n):
        if t:
            jump = rng.uniform(0, 1, (b, h, w)) < 0.4
            level = level + jump * rng.choice([-1, 1], (b, h, w)) * rng.uniform(2 * GATE, 0.1, (b, h, w))
        frames.append(level + rng.uniform(-GATE / 4, GATE / 4, (b, h, w)))
    return np.stack(frames).astype(np.float32)


def assert_rel(actual, expected, rtol=RTOL):
    scale = np.abs(expected).max()
    err = np.abs(actual - expected).max() / scale
    assert err <= rtol, f"relative error {err:.3g} > {rtol}"


WINDOWS = [(3, "box", False), (3, "cross", False), (3, "box", True), (3, "cross", True), (5, "box", False),
           (5, "cross", True)]
CASES = [(k, *win) for k in KERNELS.names for win in WINDOWS if KERNELS[k].computes(win[0] // 2)]


@pytest.mark.parametrize("kernel,window,neighbourhood,adaptive", CASES)
def test_lms_kernel_matches_numpy(device, rng, kernel, window, neighbourhood, adaptive):
    if kernel == "image" and not wp.get_device(device).is_cpu:
        pytest.skip("the per-image kernel is the CPU path")
    n, b, h, w = 6, 3, 11, 17  # odd sizes: every edge and corner case
    if kernel == "strips":
        w = 20  # the vector-load kernel needs W % 4 == 0
    frames = rng.uniform(0.1, 0.9, (n, b, h, w)).astype(np.float32)
    est = LMSEstimator(b, h, w, device, step=0.2, window=window, neighbourhood=neighbourhood, adaptive=adaptive,
                       adaptive_scale=ADAPTIVE_SCALE)
    est.kernel = kernel
    est.rows_per_thread = 4  # strips of 4, 4 and 3 rows
    check_against_reference(est, frames, window, neighbourhood, adaptive)


GATED_CASES = [case for case in CASES if KERNELS[case[0]].gate]


@pytest.mark.parametrize("kernel,window,neighbourhood,adaptive", GATED_CASES)
def test_gated_lms_kernel_matches_numpy(device, rng, kernel, window, neighbourhood, adaptive):
    if kernel == "image" and not wp.get_device(device).is_cpu:
        pytest.skip("the per-image kernel is the CPU path")
    n, b, h, w = 6, 2, 11, 17
    frames = gated_frames(rng, n, b, h, w)
    est = LMSEstimator(b, h, w, device, step=0.2, window=window, neighbourhood=neighbourhood, adaptive=adaptive,
                       adaptive_scale=ADAPTIVE_SCALE, gate=GATE)
    est.kernel = kernel
    g_ref, _, _ = check_against_reference(est, frames, window, neighbourhood, adaptive, GATE)
    # the gate acted: some pixels kept g = 1 where the ungated step moved them all
    np.testing.assert_array_equal(est.last_update.numpy().reshape(b, h, w) != frames[0], g_ref != 1.0)
    assert 0.05 < (g_ref == 1.0).mean() < 0.5
    g_plain, _, _ = run_reference(frames, 0.2, window // 2, neighbourhood == "cross", adaptive)
    assert (g_plain == 1.0).mean() < 0.01


@pytest.mark.parametrize("kernel", ["strips", "3x3_x4"])
def test_gated_step_runs_on_a_variant_with_a_gate(device, rng, kernel):
    """Variants without a gate hand a gated step to ``3x3``, never ignore it."""
    frames = gated_frames(rng, 6, 1, 8, 12)
    est = LMSEstimator(1, 8, 12, device, step=0.2, gate=GATE)
    est.kernel = kernel
    device_frames = to_device_frames(frames, device)
    assert est.step_kernel(0, device_frames, device_frames) == "3x3"
    check_against_reference(est, frames, 3, "box", False, GATE)


def check_against_reference(est, frames, window, neighbourhood, adaptive, gate=0.0, device_frames=None):
    n, b, h, w = frames.shape
    if device_frames is None:
        device_frames = to_device_frames(frames, est.device)
        if est.kernel == "strips" and not gate:  # the kernel must not fall back to 3x3_x4
            assert est.step_kernel(0, device_frames, device_frames) == "strips"
    corrected = est.process(device_frames).numpy().reshape(n, b, h, w)
    g_ref, o_ref, x_ref = run_reference(frames, 0.2, window // 2, neighbourhood == "cross", adaptive, gate)
    assert_rel(corrected, x_ref)
    assert_rel(est.gain.numpy().reshape(b, h, w), g_ref)
    assert_rel(est.offset.numpy().reshape(b, h, w), o_ref)
    # the state actually moved: the test would catch a kernel that does nothing
    assert np.abs(o_ref).max() > 1e-2
    if adaptive:  # the adaptive step acts: the result differs from the fixed step's
        g_fixed, _, _ = run_reference(frames, 0.2, window // 2, neighbourhood == "cross", False, gate)
        assert np.abs(g_fixed - g_ref).max() > 0.2 * np.abs(g_fixed - 1.0).max()
    return g_ref, o_ref, x_ref


def misaligned(frames, device):
    """``frames`` on ``device`` in a buffer 4 bytes past a 16-byte boundary."""
    flat = np.concatenate([[0.0], frames.ravel()]).astype(np.float32)
    view = wp.array(flat, dtype=wp.float32, device=device)[1:]
    assert view.ptr % 16 == 4
    return view


@pytest.mark.parametrize("width", [20, 17])
def test_strips_fall_back_on_a_misaligned_buffer_or_width(device, rng, width):
    """Frames in a buffer that is not 16-byte aligned, or W % 4 != 0: the
    "strips" step runs on ``3x3_x4`` and still matches NumPy."""
    frames = rng.uniform(0.1, 0.9, (4, 2, 9, width)).astype(np.float32)
    est = LMSEstimator(2, 9, width, device, step=0.2, neighbourhood="cross")
    est.kernel = "strips"
    device_frames = misaligned(frames, device) if width % 4 == 0 else to_device_frames(frames, device)
    assert est.step_kernel(0, device_frames, est._gain_next) == "3x3_x4"
    check_against_reference(est, frames, 3, "cross", False, device_frames=device_frames)


@pytest.mark.parametrize("shape,rows_per_thread", [((2, 4, 4), 1), ((1, 9, 8), 16), ((2, 13, 12), 5)])
@pytest.mark.parametrize("neighbourhood,adaptive", [("box", True), ("cross", False)])
def test_strips_kernel_at_any_strip_height(device, rng, shape, rows_per_thread, neighbourhood, adaptive):
    """One quad per row (W = 4), one strip taller than the image, uneven strips."""
    b, h, w = shape
    frames = rng.uniform(0.1, 0.9, (5, b, h, w)).astype(np.float32)
    est = LMSEstimator(b, h, w, device, step=0.2, neighbourhood=neighbourhood, adaptive=adaptive,
                       adaptive_scale=ADAPTIVE_SCALE)
    est.kernel, est.rows_per_thread = "strips", rows_per_thread
    check_against_reference(est, frames, 3, neighbourhood, adaptive)


def test_default_kernels():
    cpu = wp.get_device("cpu")
    assert KERNELS.default(cpu, 1, 640) == "image" and KERNELS.default(cpu, 1, 640, gate=True) == "image"
    assert KERNELS.default(cpu, 2, 640) == "pixels"
    if wp.get_cuda_device_count():
        cuda = wp.get_device("cuda:0")
        assert KERNELS.default(cuda, 1, 640) == "strips"
        assert KERNELS.default(cuda, 1, 642) == "3x3_x4"
        assert KERNELS.default(cuda, 1, 640, gate=True) == "3x3"
        assert KERNELS.default(cuda, 2, 640) == "pixels"


@pytest.mark.parametrize("kernel,window,message", [
    ("strip", 3, "unknown LMS kernel 'strip': expected one of image, strips, 3x3_x4, 3x3, pixels"),
    ("strips", 5, "LMS kernel 'strips' serves windows up to 3x3, got 5x5"),
    ("3x3", 7, "LMS kernel '3x3' serves windows up to 3x3, got 7x7"),
])
def test_unknown_or_unsupported_kernel_is_an_error(device, kernel, window, message):
    est = LMSEstimator(1, 8, 8, device, window=window, step=0.1)
    with pytest.raises(InputError, match=message):
        est.kernel = kernel
    assert est.kernel == KERNELS.default(wp.get_device(device), window // 2, 8)  # unchanged


def test_per_image_kernel_runs_on_the_cpu_only():
    if not wp.get_cuda_device_count():
        pytest.skip("no CUDA device")
    est = LMSEstimator(1, 8, 8, "cuda:0")
    with pytest.raises(InputError, match="LMS kernel 'image' runs on cpu only, not on cuda:0"):
        est.kernel = "image"


def test_fast_numpy_baseline_is_the_same_update(rng):
    y = rng.uniform(0, 1, (2, 9, 12)).astype(np.float32)
    g = rng.uniform(0.9, 1.1, y.shape).astype(np.float32)
    o = rng.uniform(-0.1, 0.1, y.shape).astype(np.float32)
    for a, b in zip(lms_step_fast(y, g, o, 0.1), lms_step(y, g, o, 0.1)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_chunking_does_not_change_the_result(device, rng):
    frames = rng.uniform(0.1, 0.9, (8, 1, 10, 12)).astype(np.float32)
    whole = LMSEstimator(1, 10, 12, device)
    x_whole = whole.process(to_device_frames(frames, device)).numpy()
    parts = LMSEstimator(1, 10, 12, device)
    x_parts = np.concatenate([parts.process(to_device_frames(frames[k:k + 3], device)).numpy() for k in (0, 3, 6)])
    np.testing.assert_array_equal(x_whole, x_parts)


def test_history_is_a_over_g(device, rng):
    frames = rng.uniform(0.1, 0.9, (4, 2, 8, 9)).astype(np.float32)
    est = LMSEstimator(2, 8, 9, device, step=0.3, sample_every=2)
    history = collect_history(est)
    est.process(to_device_frames(frames, device))
    assert len(history) == 2
    a, b = history[-1]
    g = est.gain.numpy().reshape(2, 8, 9)
    o = est.offset.numpy().reshape(2, 8, 9)
    np.testing.assert_allclose(a, 1.0 / g, rtol=1e-6)
    np.testing.assert_allclose(b, -o / g, rtol=1e-5, atol=1e-7)


def test_lms_removes_fixed_pattern_noise_on_a_moving_scene(device):
    """Gain spread 5 %, offset spread 5 % of full scale, moving texture."""
    sim = simulate_sequence(300, 48, 64, gain_spread=0.05, offset_spread=0.05, drive_std=(0.0, 0.0), seed=7)
    frames = sim.frames.astype(np.float32) / sim.full_scale
    est = LMSEstimator(1, 48, 64, device, step=0.05)
    corrected = est.process(to_device_frames(frames, device)).numpy().reshape(frames.shape)
    last = slice(250, 300)
    psnr_raw = mean_psnr(frames[last], sim.scene[last])
    psnr_corr = mean_psnr(corrected[last], sim.scene[last])
    rough_raw = roughness_numpy(frames[last]).mean()
    rough_corr = roughness_numpy(corrected[last]).mean()
    # measured on CPU: PSNR 20.4 -> 36.4 dB, roughness 0.265 -> 0.067 (scene's own 0.072)
    assert psnr_raw < 22.0
    assert psnr_corr > psnr_raw + 12.0, (psnr_raw, psnr_corr)
    assert rough_corr < 0.35 * rough_raw, (rough_raw, rough_corr)


def test_bad_parameters_are_refused():
    for kw in ({"step": 0.0}, {"window": 4}, {"neighbourhood": "ring"}, {"window": 99}, {"gate": -0.1},
               {"adaptive_scale": 0.0}, {"step": 1.9}):
        with pytest.raises(InputError):
            LMSEstimator(1, 16, 16, "cpu", **kw)


BOUND_WINDOWS = [(3, "box", 0.75), (3, "cross", 0.5), (5, "box", 0.5), (5, "cross", 0.5)]


@pytest.mark.parametrize("window,neighbourhood,bound", BOUND_WINDOWS)
def test_step_bound_is_the_accepted_range(window, neighbourhood, bound):
    assert step_bound(window, neighbourhood) == bound
    LMSEstimator(1, 16, 16, "cpu", step=bound * 0.999, window=window, neighbourhood=neighbourhood)
    for step in (bound, bound * 1.001, 2.0):
        with pytest.raises(InputError, match=rf"LMS step must be in \(0, {bound:g}\)"):
            LMSEstimator(1, 16, 16, "cpu", step=step, window=window, neighbourhood=neighbourhood)


def spread(frames):
    """Largest deviation of a frame (..., H, W) from its mean, per frame."""
    return np.abs(frames - frames.mean(axis=(-2, -1), keepdims=True)).max(axis=(-2, -1)).ravel()


@pytest.mark.parametrize("adaptive", [False, True])
@pytest.mark.parametrize("window,neighbourhood,bound", BOUND_WINDOWS)
def test_steps_below_the_bound_converge_on_frames_up_to_one(device, rng, window, neighbourhood, bound, adaptive):
    """The worst case of the bound: y close to 1 (the factor 1 + y^2 near 2),
    a static frame whose error holds every spatial mode, the fastest of which
    flips sign each frame. At 0.98 of the bound every mode decays; at 1.02
    of it (set past the check) the fixed step diverges with the 3x3 windows,
    where the bound is tight."""
    h, w, n = 24, 32, 1500
    frames = np.repeat(1.0 - 0.01 * rng.uniform(0, 1, (1, 1, h, w)), n, 0).astype(np.float32)
    est = LMSEstimator(1, h, w, device, step=0.98 * bound, window=window, neighbourhood=neighbourhood,
                       adaptive=adaptive)
    out = est.process(to_device_frames(frames, device)).numpy().reshape(frames.shape)
    assert np.isfinite(out).all()
    s = spread(out)
    assert s[-1] < 1e-2 * s[0] and s[-1] <= s[-500], (s[0], s[-500], s[-1])  # down to float32 round-off
    if window == 3 and not adaptive:  # (the adaptive step is smaller than the step)
        est = LMSEstimator(1, h, w, device, step=0.5 * bound, window=window, neighbourhood=neighbourhood,
                           adaptive=adaptive)
        est.step_size = 1.02 * bound
        out = est.process(to_device_frames(frames[:1000], device)).numpy().reshape(1000, h, w)
        assert not np.isfinite(out[-1]).all() or spread(out)[-1] > 1e3 * s[0]


@pytest.mark.parametrize("adaptive", [False, True])
@pytest.mark.parametrize("window,neighbourhood,bound", BOUND_WINDOWS)
def test_steps_below_the_bound_correct_a_moving_scene(device, window, neighbourhood, bound, adaptive):
    """A panned scene with FPN, rescaled to fill [0, 1]: at 0.98 of the bound
    the output stays finite and nearer the true scene than the raw frames."""
    sim = simulate_sequence(600, 24, 32, gain_spread=0.05, offset_spread=0.05, drive_std=(0.0, 0.0), seed=3)
    raw = sim.frames / sim.full_scale
    lo, hi = raw.min(), raw.max()
    frames = ((raw - lo) / (hi - lo)).astype(np.float32)
    scene = (sim.scene - lo) / (hi - lo)
    est = LMSEstimator(1, 24, 32, device, step=0.98 * bound, window=window, neighbourhood=neighbourhood,
                       adaptive=adaptive)
    out = est.process(to_device_frames(frames, device)).numpy().reshape(frames.shape)
    assert np.isfinite(out).all()
    last = slice(500, 600)
    assert mean_psnr(out[last], scene[last]) > mean_psnr(frames[last], scene[last]) + 1.0


def moving_bar_sequence(bar: bool):
    """A panned texture (300 frames, the LMS converges on the FPN), then a
    bright bar (contrast 0.3, 4 columns wide) that sweeps from column 4 to
    column 36 at 1/4 pixel per frame and vanishes, then 20 frames without
    it; fixed FPN (gain and offset spread 3 %). Returns (true scene, raw
    frames), (n, 32, 64) float32, normalised units."""
    n1, speed, width, x0, x1 = 300, 0.25, 4, 4, 36
    n2 = n1 + int((x1 - x0) / speed)
    n = n2 + 20
    sim = simulate_sequence(n, 32, 64, gain_spread=0.03, offset_spread=0.03, drive_std=(0.0, 0.0), read_noise=0.0,
                            bits=None, scene_range=(0.4, 0.6), seed=11)
    scene = sim.scene.copy()
    if bar:
        t = np.arange(n)[:, None, None]
        left = x0 + speed * (t - n1)
        cols = np.arange(64)[None, None, :]
        scene += 0.3 * ((t >= n1) & (t < n2) & (cols >= left) & (cols < left + width))
    return scene, (sim.gain[0] * scene + sim.offset[0]).astype(np.float32)


def test_adaptive_step_reduces_ghosting_behind_a_moving_edge(device):
    """The ghost: what the bar leaves in the corrected output after it has
    gone (last frame): the corrected frame's error against the true scene,
    less that of the same run without the bar, its mean removed (a level
    shift of the whole frame is no ghost)."""
    scene, frames = moving_bar_sequence(True)
    _, frames_plain = moving_bar_sequence(False)
    ghost, error = {}, {}
    for adaptive in (False, True):
        out = [LMSEstimator(1, 32, 64, device, step=0.05, adaptive=adaptive).process(to_device_frames(f, device))
               .numpy().reshape(f.shape)[-1] for f in (frames, frames_plain)]
        residual = out[0] - scene[-1]
        excess = residual - (out[1] - scene[-1])
        ghost[adaptive] = np.sqrt(np.mean((excess - excess.mean()) ** 2))
        error[adaptive] = np.sqrt(np.mean((residual - residual.mean()) ** 2))
    raw = frames[-1] - scene[-1]
    raw_error = np.sqrt(np.mean((raw - raw.mean()) ** 2))
    # measured on CPU: ghost 0.0048 (fixed step) -> 0.0004 (adaptive); error
    # against the scene 0.0057 -> 0.0035 (raw frame 0.033)
    assert ghost[False] > 0.003  # the fixed step leaves a ghost
    assert ghost[True] < 0.25 * ghost[False], ghost
    assert error[True] < error[False] < 0.5 * raw_error, (error, raw_error)


def test_first_frame_seeds_the_gate_and_the_adaptive_reference_eagerly(device, rng):
    """The first frame sets ``last_update`` and the default reference
    deviation from the host, so the first chunk is never a CUDA graph; then
    (an even chunk) it may be."""
    frames = rng.uniform(0.2, 0.8, (4, 1, 8, 12)).astype(np.float32)
    for params in ({"gate": 0.05}, {"adaptive": True}):  # without the constraint's 8-frame schedule
        est = LMSEstimator(1, 8, 12, device, constraint="none", **params)
        assert not est.graph_safe(4)
        est.process(to_device_frames(frames[:1], device))
        assert est.graph_safe(4) and not est.graph_safe(3)
    assert est.adaptive_scale == pytest.approx(np.sqrt(np.median(local_variance(frames[0].astype(np.float64)))))
    assert LMSEstimator(1, 8, 12, device, adaptive=True, adaptive_scale=0.1, constraint="none").graph_safe(4)
    assert LMSEstimator(1, 8, 12, device, adaptive=True, adaptive_scale=0.1).graph_safe(8)
    assert "last_update" not in LMSEstimator(1, 8, 12, device).state_dict()
