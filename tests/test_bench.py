"""bench/run.py: a case's NumPy baseline does the same work as its Warp step
(else the speed-up it reports compares different things)."""

import importlib.util
import os

import numpy as np
import pytest

from nuc_warp.reference import kalman_block

BENCH = os.path.join(os.path.dirname(__file__), "..", "bench", "run.py")


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("nuc_warp_bench_run", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_kalman_case_numpy_and_warp_steps_reach_the_same_state(bench, device):
    rng = np.random.default_rng(3)
    case = bench.KalmanCase(device, 2, 8, 12, rng)
    # static pixels (invalid blocks) in the chunk both steps cycle through
    case.chunk[:, [5, 40, 100, 150]] = 0.5
    case.frames.assign(case.chunk.ravel())
    calls = case.block // case.frames_per_call
    for _ in range(3):  # 3 blocks: 12 Warp calls of 16 frames, 3 NumPy calls of 64
        for _ in range(calls):
            case.warp_step()
        case.numpy_step()
    est, st = case.est, case.np_state
    for name, key in (("detector_gain", "a"), ("detector_offset", "b"), ("p_aa", "paa"), ("p_ab", "pab"),
                      ("p_bb", "pbb"), ("gain", "g"), ("offset", "o")):
        ref = st[key]
        np.testing.assert_allclose(getattr(est, name).numpy(), ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max(),
                                   err_msg=name)
    np.testing.assert_array_equal(est.invalid.numpy(), st["invalid"])
    assert [c.tolist() for c in est.invalid_counts] == [c.tolist() for c in case.np_invalid_counts] \
        == [[2, 2]] * 3
    # the last frame, corrected with the previous block's estimate (the block ends after it)
    last = case.corrected.numpy().reshape(case.frames_per_call, -1)[-1]
    np.testing.assert_allclose(last, case.np_last, rtol=1e-5, atol=1e-6)
    assert np.abs(last - case.chunk[-1]).max() > 1e-3  # not the identity


def test_kalman_block_numpy_matches_the_reference(bench):
    # the baseline's elementwise float64 update vs reference.kalman_block ((N, 2, 2) matrices)
    rng = np.random.default_rng(4)
    n, count, t_min, t_max, noise = 500, 64.0, 0.2, 0.8, 1e-4
    phi, q, m = np.array([[0.9, -0.2], [0.1, 0.8]]), np.array([[2e-4, 5e-5], [5e-5, 1e-4]]), np.array([1.0, 0.02])
    a = rng.uniform(0.8, 1.2, n).astype(np.float32)
    b = rng.uniform(-0.1, 0.1, n).astype(np.float32)
    paa, pbb = rng.uniform(1e-4, 1e-3, n), rng.uniform(1e-4, 1e-3, n)
    pab = rng.uniform(-0.5, 0.5, n) * np.sqrt(paa * pbb)
    y = rng.uniform(t_min, t_max, (int(count), n)) * a + b
    y[:, :7] = 0.3  # invalid
    y = y.astype(np.float32)
    shift = y[0]
    mean = (y - shift).mean(axis=0, dtype=np.float64)
    m2 = (((y - shift) - mean) ** 2).sum(axis=0, dtype=np.float64)
    state = {"a": a.copy(), "b": b.copy(), "paa": paa.astype(np.float32), "pab": pab.astype(np.float32),
             "pbb": pbb.astype(np.float32), "g": np.empty(n, np.float32), "o": np.empty(n, np.float32),
             "invalid": np.zeros(n, bool), "shift": shift.copy(), "mean": mean.astype(np.float32),
             "m2": m2.astype(np.float32)}
    p = np.stack([np.stack([state["paa"], state["pab"]], -1), np.stack([state["pab"], state["pbb"]], -1)], -2)
    x_ref, p_ref, invalid_ref = kalman_block(np.stack([a, b], -1).astype(np.float64), p.astype(np.float64),
                                             state["shift"].astype(np.float64) + state["mean"],
                                             state["m2"].astype(np.float64), count, phi, q, m, t_min, t_max, noise)
    filtered = {k: v.copy() for k, v in state.items()}
    bench.kalman_block_numpy(state, count, phi, q, m, t_min, t_max, noise)
    bench.kalman_block_numpy(filtered, count, phi, q, m, t_min, t_max, noise, predicted=False)
    assert invalid_ref[:7].all() and invalid_ref.sum() == 7
    np.testing.assert_array_equal(state["invalid"], invalid_ref)
    np.testing.assert_allclose(state["a"], x_ref[:, 0], rtol=1e-6)
    np.testing.assert_allclose(state["b"], x_ref[:, 1], rtol=1e-6, atol=1e-7)
    for key, (i, j) in (("paa", (0, 0)), ("pab", (0, 1)), ("pbb", (1, 1))):
        np.testing.assert_allclose(state[key], p_ref[:, i, j], rtol=1e-5, atol=1e-12, err_msg=key)
    # the correction: of the next block's prediction m + Phi (X^ - m) (default), or of X^
    x_next = m + (x_ref - m) @ phi.T
    np.testing.assert_allclose(state["g"], 1 / x_next[:, 0], rtol=1e-6)
    np.testing.assert_allclose(state["o"], -x_next[:, 1] / x_next[:, 0], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(filtered["g"], 1 / x_ref[:, 0], rtol=1e-6)
    np.testing.assert_allclose(filtered["o"], -x_ref[:, 1] / x_ref[:, 0], rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(filtered["a"], state["a"])
    assert not state["mean"].any() and not state["m2"].any()
