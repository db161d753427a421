"""RLS kernels against the NumPy reference, P guards, and RLS on a moving scene."""

import numpy as np
import pytest
import warp as wp

from nuc_warp import InputError, RLSEstimator
from nuc_warp.estimator import to_device_frames
from nuc_warp.metrics import mean_psnr
from nuc_warp.reference import lowpass, rls_step
from nuc_warp.rls import KERNELS, filter_taps
from nuc_warp.simulate import simulate_sequence


def state_of(est, shape):
    return [a.numpy().reshape(shape) for a in (est.gain, est.offset, est.p11, est.p12, est.p22)]


@pytest.mark.parametrize("window,kind", [(5, "box"), (9, "gaussian"), (3, "gaussian")])
@pytest.mark.parametrize("kernel", KERNELS.names)
def test_rls_matches_numpy_over_many_frames(device, rng, window, kind, kernel):
    if kernel == "image" and not wp.get_device(device).is_cpu:
        pytest.skip("the per-image kernel is the CPU path")
    b, h, w = 2, 13, 19
    if kernel == "strips":
        w = 20  # the vector-load kernel needs W % 4 == 0
    check_against_reference(device, rng, kernel, window, kind, (b, h, w), rows_per_thread=4)


@pytest.mark.parametrize("shape,rows_per_thread", [((1, 9, 12), 1), ((2, 11, 16), 16), ((1, 10, 12), 3)])
def test_strips_kernel_at_any_strip_height(device, rng, shape, rows_per_thread):
    """Strips of one row, one strip taller than the image, uneven strips; a
    9-wide window on 12-wide frames: the filter reaches across whole quads."""
    check_against_reference(device, rng, "strips", 9, "box", shape, rows_per_thread)


@pytest.mark.parametrize("width", [20, 19])
def test_strips_fall_back_on_a_misaligned_buffer_or_width(device, rng, width):
    """Frames in a buffer that is not 16-byte aligned, or W % 4 != 0: the
    "strips" step runs on ``rows`` and still matches NumPy."""
    check_against_reference(device, rng, "strips", 5, "box", (2, 9, width), rows_per_thread=2, misaligned=width == 20)


def test_strips_kernel_is_refused_beyond_its_radius(device):
    """Window 11 on "strips" (radius 5 > MAX_STRIPS_RADIUS) once ran and was
    off NumPy by 2e-2 to 4e-2; it is an error, and the default takes another
    kernel."""
    est = RLSEstimator(1, 16, 16, device, window=11)
    with pytest.raises(InputError, match="RLS kernel 'strips' serves windows up to 9x9, got 11x11"):
        est.kernel = "strips"
    assert est.kernel == ("image" if wp.get_device(device).is_cpu else "rows")
    with pytest.raises(InputError, match="unknown RLS kernel 'strip': expected one of image, strips, rows"):
        est.kernel = "strip"


def test_default_kernels():
    cpu = wp.get_device("cpu")
    assert KERNELS.default(cpu, 2, 640) == "image" and KERNELS.default(cpu, 5, 642) == "image"
    if wp.get_cuda_device_count():
        cuda = wp.get_device("cuda:0")
        assert KERNELS.default(cuda, 4, 640) == "strips"
        assert KERNELS.default(cuda, 5, 640) == "rows" and KERNELS.default(cuda, 2, 642) == "rows"


def check_against_reference(device, rng, kernel, window, kind, shape, rows_per_thread, misaligned=False):
    b, h, w = shape
    n = 40
    frames = rng.uniform(0.1, 0.9, (n, b, h, w)).astype(np.float32)
    # the step kernels alone (test_constraint.py holds the constrained estimator to NumPy)
    est = RLSEstimator(b, h, w, device, forgetting=0.98, delta=2.0, window=window, filter=kind, constraint="none")
    est.kernel, est.rows_per_thread = kernel, rows_per_thread
    if misaligned:  # 4 bytes past a 16-byte boundary
        device_frames = wp.array(np.concatenate([[0.0], frames.ravel()]).astype(np.float32), device=device)[1:]
        assert device_frames.ptr % 16 == 4
    else:
        device_frames = to_device_frames(frames, device)
    arrays = (device_frames, est._rows, *est._state(), est._gain_next, est._offset_next)
    expected = "rows" if kernel == "strips" and (misaligned or w % 4) else kernel  # never a silent fallback
    assert est.variants.for_step(kernel, w, 0, arrays).name == expected
    corrected = est.process(device_frames).numpy().reshape(n, b, h, w)
    taps = filter_taps(est.window, kind)
    ones, zeros = np.ones((b, h, w), np.float32), np.zeros((b, h, w), np.float32)
    state = (ones, zeros, 2.0 * ones, zeros, 2.0 * ones)
    xs = []
    for t in range(n):
        state, x = rls_step(frames[t], state, taps, np.float32(0.98), est.p_min, est.p_max, est.prior_step)
        xs.append(x)
    xs = np.stack(xs)
    assert np.abs(corrected - xs).max() / np.abs(xs).max() <= 1e-5
    for got, ref in zip(state_of(est, (b, h, w)), state):
        assert np.abs(got - ref).max() / np.abs(ref).max() <= 1e-5
    assert np.abs(state[1]).max() > 1e-2  # the offsets moved


def test_lowpass_reference_is_the_renormalised_2d_filter(rng):
    image = rng.uniform(0, 1, (1, 6, 7))
    taps = filter_taps(3, "box")
    got = lowpass(image, taps)
    # corner: mean of the 2x2 inside block; centre: mean of the 3x3 block
    assert got[0, 0, 0] == pytest.approx(image[0, :2, :2].mean())
    assert got[0, 3, 3] == pytest.approx(image[0, 2:5, 2:5].mean())


@pytest.mark.parametrize("prior", [0.0, 4.0])
def test_p_stays_positive_definite_and_bounded_on_a_static_scene(device, prior):
    """lambda = 0.9 on 600 identical frames: unguarded and with the plain
    forgetting (prior 0), P would grow as 0.9^-600 and the guard holds it at
    p_max; the stabilised forgetting holds it below R0^-1 = I/mu by itself."""
    frame = np.linspace(0.2, 0.8, 12 * 16, dtype=np.float32).reshape(1, 12, 16)
    est = RLSEstimator(1, 12, 16, device, forgetting=0.9, delta=1.0, window=3, prior=prior)
    frames = to_device_frames(np.repeat(frame[None], 600, axis=0), device)
    corrected = est.process(frames).numpy()
    g, o, p11, p12, p22 = state_of(est, (12, 16))
    assert np.isfinite(corrected).all() and np.isfinite(g).all() and np.isfinite(o).all()
    assert p11.max() <= est.p_max and p22.max() <= est.p_max
    assert (p11 * p22 - p12 * p12 > 0).all()
    if prior == 0:
        assert p11.max() == pytest.approx(est.p_max)  # the bound was reached: the guard was exercised
    else:
        # R -> phi phi'/(1 - lambda) + mu I: along the unexcited direction P -> 1/mu, far below p_max
        assert 0.5 / prior < max(p11.max(), p22.max()) <= 1.0 / prior


def test_rls_removes_fixed_pattern_noise_on_a_moving_scene(device):
    sim = simulate_sequence(300, 48, 64, gain_spread=0.05, offset_spread=0.05, drive_std=(0.0, 0.0), seed=7)
    frames = sim.frames.astype(np.float32) / sim.full_scale
    est = RLSEstimator(1, 48, 64, device, forgetting=0.995, window=5)
    corrected = est.process(to_device_frames(frames, device)).numpy().reshape(frames.shape)
    last = slice(250, 300)
    psnr_raw = mean_psnr(frames[last], sim.scene[last])
    psnr_corr = mean_psnr(corrected[last], sim.scene[last])
    # measured on CPU: 20.4 -> 34.8 dB
    assert psnr_corr > psnr_raw + 10.0, (psnr_raw, psnr_corr)


def test_bad_rls_parameters():
    from nuc_warp import InputError

    for kw in ({"forgetting": 0.0}, {"prior": -1.0}, {"forgetting": 1.5}, {"delta": -1.0}, {"window": 4},
               {"filter": "median"}, {"window": 99}):
        with pytest.raises(InputError):
            RLSEstimator(1, 32, 32, "cpu", **kw)
