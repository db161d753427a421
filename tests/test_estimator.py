"""The interface the pipeline drives: correct/accumulate on every estimator, and
``replayed`` advancing the host side as ``process`` does."""

import numpy as np
import pytest

from nuc_warp import LMSEstimator, RLSEstimator, StatisticalEstimator
from nuc_warp.estimator import CONSTRAINT_EVERY, to_device_frames

CAUSAL = {
    "lms": (LMSEstimator, {"step": 0.05}),
    "lms_gated_adaptive": (LMSEstimator, {"step": 0.05, "gate": 0.01, "adaptive": True}),
    "rls": (RLSEstimator, {}),
    "statistical": (StatisticalEstimator, {"block": 6}),
}


@pytest.mark.parametrize("method", sorted(CAUSAL))
def test_correct_is_process_and_there_is_no_first_pass_for_causal_estimators(device, rng, method):
    cls, params = CAUSAL[method]
    frames = to_device_frames(rng.uniform(0.2, 0.8, size=(10, 2, 8, 12)).astype(np.float32), device)
    a, b = cls(2, 8, 12, device, **params), cls(2, 8, 12, device, **params)
    np.testing.assert_array_equal(a.correct(frames).numpy(), b.process(frames).numpy())
    assert a.frames_seen == b.frames_seen == 10
    np.testing.assert_array_equal(a.gain.numpy(), b.gain.numpy())
    assert a.lookahead == 0
    with pytest.raises(ValueError, match="no first pass"):
        a.accumulate(frames)
    assert a.frames_seen == 10


def test_noncausal_statistical_has_two_passes(device, rng):
    frames = to_device_frames(rng.uniform(0.2, 0.8, size=(6, 1, 8, 12)).astype(np.float32), device)
    est = StatisticalEstimator(1, 8, 12, device, block=6, t_min=0.2, t_max=0.8, causal=False)
    est.accumulate(frames)  # one whole block: its estimate is made
    assert est.frames_seen == 6 and est.in_block == 0 and len(est.invalid_counts) == 1
    corrected = est.correct(frames).numpy()
    gain, offset = est.gain.numpy(), est.offset.numpy()
    assert not np.allclose(gain, 1.0)  # the block's estimate, not the identity
    expected = frames.numpy().reshape(6, -1) * gain + offset
    np.testing.assert_allclose(corrected.reshape(6, -1), expected, rtol=1e-6, atol=1e-6)
    assert est.frames_seen == 6  # the second pass learns nothing


@pytest.mark.parametrize("cls,params", [(LMSEstimator, {"step": 0.05, "gate": 0.01}),
                                        (LMSEstimator, {"step": 0.05, "adaptive": True}),
                                        (RLSEstimator, {})])
def test_replayed_advances_the_host_state_as_process_does(device, rng, cls, params):
    n = 2 * CONSTRAINT_EVERY
    frames = to_device_frames(rng.uniform(0.2, 0.8, size=(n, 1, 8, 12)).astype(np.float32), device)
    eager, replay = cls(1, 8, 12, device, **params), cls(1, 8, 12, device, **params)
    for est in (eager, replay):
        est.process(frames)  # the first chunk seeds the gate's reference and the adaptive scale
    assert eager.graph_safe(n) and replay.graph_safe(n)
    eager.process(frames)
    replay.replayed(n)  # the device work a replay does is not done here: only the host side is compared
    assert eager.frames_seen == replay.frames_seen == 2 * n
    assert {k: getattr(eager, k) for k in eager.state_scalars} == {k: getattr(replay, k) for k in replay.state_scalars}
    assert eager.graph_safe(n) and replay.graph_safe(n)
