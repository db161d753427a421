"""Estimator state_dict/load_state_dict: a restored estimator continues exactly."""

import numpy as np
import pytest

from nuc_warp import InputError, LMSEstimator, RLSEstimator, StatisticalEstimator
from nuc_warp.estimator import to_device_frames

METHODS = {
    "lms": (LMSEstimator, {"step": 0.05}),
    "lms_gated": (LMSEstimator, {"step": 0.05, "gate": 0.2}),
    "lms_adaptive": (LMSEstimator, {"step": 0.05, "adaptive": True}),  # its reference deviation from frame 0
    "rls": (RLSEstimator, {}),
    "statistical": (StatisticalEstimator, {"block": 6}),
}


@pytest.mark.parametrize("method", sorted(METHODS))
def test_restored_estimator_continues_bit_for_bit(device, rng, method):
    cls, params = METHODS[method]
    frames = rng.uniform(0.2, 0.8, size=(20, 2, 12, 16)).astype(np.float32)
    whole = cls(2, 12, 16, device, **params)
    out_whole = whole.process(to_device_frames(frames, device)).numpy()

    first = cls(2, 12, 16, device, **params)
    out_first = first.process(to_device_frames(frames[:9], device)).numpy()
    state = first.state_dict()
    resumed = cls(2, 12, 16, device, **params)
    resumed.load_state_dict(state)
    out_rest = resumed.process(to_device_frames(frames[9:], device)).numpy()

    np.testing.assert_array_equal(np.concatenate([out_first, out_rest]), out_whole)
    assert resumed.frames_seen == whole.frames_seen == 20
    for name in whole.state_scalars:
        assert getattr(resumed, name) == getattr(whole, name)
    for name in whole.state_arrays:
        np.testing.assert_array_equal(getattr(resumed, name).numpy(), getattr(whole, name).numpy())
    assert not np.array_equal(whole.gain.numpy(), np.ones(2 * 12 * 16, np.float32))  # the state moved


def test_load_state_dict_refuses_a_mismatched_state(device):
    small = LMSEstimator(1, 8, 8, device).state_dict()
    with pytest.raises(InputError, match="gain"):
        LMSEstimator(1, 8, 12, device).load_state_dict(small)
    del small["offset"]
    with pytest.raises(InputError, match="offset"):
        LMSEstimator(1, 8, 8, device).load_state_dict(small)
