"""The mean constraint of LMS/RLS: kernels against NumPy, and long runs that
stay put (gain, PSNR, contrast) where the plain methods drift."""

import functools
import os

import numpy as np
import pytest
import warp as wp

from nuc_warp import InputError, LMSEstimator, RLSEstimator
from nuc_warp.cli import main
from nuc_warp.estimator import CONSTRAINT_EVERY, CONSTRAINT_KERNELS, to_device_frames
from nuc_warp.exr import read_exr
from nuc_warp.metrics import psnr
from nuc_warp.reference import lms_step, mean_constraint, rls_step
from nuc_warp.rls import filter_taps
from nuc_warp.simulate import PannedSequence

ESTIMATORS = {"lms": LMSEstimator, "rls": RLSEstimator}


@pytest.mark.parametrize("kernel", CONSTRAINT_KERNELS)
@pytest.mark.parametrize("shape", [(3, 11, 17), (1, 150, 131), (2, 4, 4)])
def test_constraint_kernel_matches_numpy(device, rng, shape, kernel):
    """Odd sizes; 150x131 gives every CUDA block a span longer than its threads."""
    if kernel == "image" and not wp.get_device(device).is_cpu:
        pytest.skip("the per-image kernel is the CPU path")
    b, h, w = shape
    est = LMSEstimator(b, h, w, device)
    est.constraint_kernel = kernel
    g = rng.uniform(0.2, 1.6, shape).astype(np.float32)
    o = rng.uniform(-0.3, 0.5, shape).astype(np.float32)
    est.gain.assign(g.ravel())
    est.offset.assign(o.ravel())
    est.apply_constraint()
    g_ref, o_ref = mean_constraint(g, o)
    np.testing.assert_allclose(est.gain.numpy().reshape(shape), g_ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(est.offset.numpy().reshape(shape), o_ref, rtol=1e-6, atol=1e-6)
    means = est.gain.numpy().reshape(b, -1).astype(np.float64).mean(axis=1)
    np.testing.assert_allclose(means, 1.0, atol=1e-6)
    assert np.abs(est.offset.numpy().reshape(b, -1).astype(np.float64).mean(axis=1)).max() < 1e-6
    assert np.abs(g_ref - g).max() > 1e-3  # it moved


@pytest.mark.parametrize("method", sorted(ESTIMATORS))
def test_constrained_estimator_matches_numpy(device, rng, method):
    """Steps plus the constraint every CONSTRAINT_EVERY frames, against NumPy,
    and the same result whatever the chunks (the frame index counts)."""
    n, b, h, w = 2 * CONSTRAINT_EVERY + 3, 2, 9, 12
    frames = rng.uniform(0.1, 0.9, (n, b, h, w)).astype(np.float32)
    params = {"step": 0.2} if method == "lms" else {"forgetting": 0.98}
    est = ESTIMATORS[method](b, h, w, device, constraint="mean", **params)
    out = est.process(to_device_frames(frames, device)).numpy().reshape(n, b, h, w)
    ones, zeros = np.ones((b, h, w), np.float32), np.zeros((b, h, w), np.float32)
    state = (ones, zeros, ones, zeros, ones)
    taps = filter_taps(5)
    xs = []
    for t in range(n):
        if method == "lms":
            g, o, x = lms_step(frames[t], state[0], state[1], np.float32(0.2))
            state = (g, o, *state[2:])
        else:
            state, x = rls_step(frames[t], state, taps, np.float32(0.98), est.p_min, est.p_max, est.prior_step)
        if (t + 1) % CONSTRAINT_EVERY == 0:
            state = (*mean_constraint(state[0], state[1]), *state[2:])
        xs.append(x)
    np.testing.assert_allclose(out, np.stack(xs), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(est.gain.numpy().reshape(b, h, w), state[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(est.offset.numpy().reshape(b, h, w), state[1], rtol=1e-5, atol=1e-5)
    # unconstrained, the plain method differs after the first application
    plain = ESTIMATORS[method](b, h, w, device, constraint="none", **params)
    plain.process(to_device_frames(frames, device))
    assert np.abs(plain.gain.numpy() - est.gain.numpy()).max() > 1e-4
    chunked = ESTIMATORS[method](b, h, w, device, constraint="mean", **params)
    parts = [chunked.process(to_device_frames(frames[s:e], device)).numpy() for s, e in ((0, 5), (5, 6), (6, n))]
    np.testing.assert_allclose(np.concatenate(parts).reshape(out.shape), out, rtol=1e-6, atol=1e-6)


def test_constraint_option(device):
    est = LMSEstimator(1, 8, 8, device)
    assert est.parameters["constraint"] == "mean"
    assert LMSEstimator(1, 8, 8, device, constraint="none").parameters["constraint"] == "none"
    # RLS: the stabilised forgetting holds it by default (kernels/rls.py); the mean shift is an option
    assert RLSEstimator(1, 8, 8, device).parameters["constraint"] == "none"
    assert RLSEstimator(1, 8, 8, device).parameters["prior"] == 4.0
    assert RLSEstimator(1, 8, 8, device, constraint="mean").parameters["constraint"] == "mean"
    with pytest.raises(InputError, match="constraint"):
        LMSEstimator(1, 8, 8, device, constraint="median")
    # a CUDA graph of a chunk must see the constraint at the same frames every time
    assert est.graph_safe(2 * CONSTRAINT_EVERY) and not est.graph_safe(CONSTRAINT_EVERY + 2)
    assert LMSEstimator(1, 8, 8, device, constraint="none").graph_safe(CONSTRAINT_EVERY + 2)


WINDOW = 256  # frames (every 4th measured) per PSNR / contrast figure: the scene's content varies a lot
EVERY = 4


LONG = (100_000, 16, 16)  # frames, height, width of the long runs


@functools.lru_cache(maxsize=1)
def panned():
    """The long runs' PannedSequence and all its frames (shared by the tests)."""
    seq = PannedSequence(*LONG, seed=3)
    return seq, seq.frames(0, LONG[0])


def figures(corrected, scene):
    """(PSNR vs the truth after the affine fit, contrast std(x)/std(T)), means over frames."""
    pairs = list(zip(corrected, scene))
    return np.mean([psnr(x, t) for x, t in pairs]), np.mean([x.std() / t.std() for x, t in pairs])


def long_run(method, num_frames, device, chunk=10_000, **params):
    """(PSNR, contrast, mean detector gain a = 1/g) over WINDOW frames from
    frame 1000 and over the last WINDOW frames of the first ``num_frames`` of
    ``panned()``, the method's defaults updated with ``params`` (mean(g)
    itself is what the mean constraint pins: no test)."""
    seq, frames = panned()
    height, width = LONG[1:]
    est = ESTIMATORS[method](1, height, width, device, **params)
    marks, at = {}, (1000, num_frames - WINDOW)
    for start in range(0, num_frames, chunk):
        stop = min(start + chunk, num_frames)
        out = est.process(to_device_frames(frames[start:stop], device)).numpy().reshape(-1, height, width)
        for m in (m for m in at if start <= m < stop):
            marks[m] = (*figures(out[m - start: m - start + WINDOW: EVERY], seq.scene(m, m + WINDOW)[::EVERY]),
                        (1.0 / est.gain.numpy().astype(np.float64)).mean())
    return marks[at[0]], marks[at[1]]


@pytest.mark.parametrize("method", sorted(ESTIMATORS))
def test_long_run_keeps_gain_contrast_and_psnr(device, method):
    """The defaults: LMS with the mean constraint, RLS with the stabilised forgetting."""
    (psnr0, contrast0, gain0), (psnr1, contrast1, gain1) = long_run(method, LONG[0], device)
    assert abs(gain1 / gain0 - 1) <= 0.02
    assert 0.8 <= contrast1 / contrast0 <= 1.25
    assert psnr1 >= psnr0 - 0.5, f"PSNR {psnr0:.2f} dB at frame 1000, {psnr1:.2f} dB at the end"


def test_rls_mean_constraint_alone_loses_psnr(device):
    """RLS with the plain forgetting (prior 0) and the mean constraint, the
    remedy before the prior: mean(g) is held, but the smooth part of the
    offsets, which the low-pass target cannot see, wanders and the PSNR falls
    (~8 dB over 20 000 frames of 48x64, bench/longrun.py)."""
    (psnr0, _, _), (psnr1, _, _) = long_run("rls", 20_000, device, constraint="mean", prior=0.0)
    assert psnr1 < psnr0 - 1.0, (psnr0, psnr1)  # measured on CPU: 31.6 -> 30.3 dB (16x16 has few smooth modes)
    (_, _, _), (psnr_prior, _, _) = long_run("rls", 20_000, device)
    assert psnr_prior > psnr1 + 5.0, (psnr1, psnr_prior)  # 40.9 dB


@pytest.mark.parametrize("method", sorted(ESTIMATORS))
def test_plain_method_drifts(device, method):
    """Without the constraint (RLS: nor the prior) the same run drifts toward g -> 0."""
    plain = {"constraint": "none"} if method == "lms" else {"constraint": "none", "prior": 0.0}
    (psnr0, contrast0, gain0), (psnr1, contrast1, gain1) = long_run(method, 20_000, device, **plain)
    assert gain1 / gain0 > 1.1  # a = 1/g grows as g -> 0
    assert contrast1 / contrast0 < 0.8
    if method == "rls":
        assert psnr1 < psnr0 - 6.0


@pytest.mark.parametrize("method", sorted(ESTIMATORS))
def test_cli_long_run_keeps_contrast_and_psnr(tmp_path, device, method):
    """20 000 frames through ``nuc-warp correct`` with the method's defaults
    (LMS: the mean constraint; RLS: the stabilised forgetting): the EXR frames
    near 1000 and near the end against the simulation's truth."""
    num_frames, h, w = 20_000, 16, 16
    seq = PannedSequence(num_frames, h, w, seed=5)
    path = tmp_path / "long.npy"
    np.save(path, seq.counts(0, num_frames))
    out = tmp_path / "out"
    assert main(["correct", str(path), "-o", str(out), "--device", device, "--bits", "14", "--quiet",
                 "--float", "--chunk", "512", "--method", method]) == 0
    marks = []
    for first in (1000, num_frames - WINDOW):
        x = [read_exr(os.path.join(out, f"frame_{k:06d}.exr"))[0][:, :, 0]
             for k in range(first, first + WINDOW, EVERY)]
        marks.append(figures(np.stack(x), seq.scene(first, first + WINDOW)[::EVERY]))
    (psnr0, contrast0), (psnr1, contrast1) = marks
    assert 0.8 <= contrast1 / contrast0 <= 1.25
    assert psnr1 >= psnr0 - 0.5, f"PSNR {psnr0:.2f} dB at frame 1000, {psnr1:.2f} dB at the end"
    _, attrs = read_exr(os.path.join(out, "frame_000000.exr"))
    expected = '"constraint": "mean"' if method == "lms" else '"prior": 4.0'
    assert expected in attrs["nucwarp:parameters"]
