"""A sequence's corrected frames do not depend on the other sequences of its
batch: the statistical and Kalman methods estimate the irradiance range (and
the Kalman filter fits its model with --model-from self) per sequence, as a
run of that sequence alone does."""

import json
import os

import numpy as np
import pytest

from nuc_warp import InputError, StatisticalEstimator
from nuc_warp.correct import correct_sequences
from nuc_warp.estimator import to_device_frames
from nuc_warp.exr import read_exr
from nuc_warp.io import ArrayReader
from nuc_warp.kalman import KalmanEstimator
from nuc_warp.reference import estimate_range
from nuc_warp.simulate import simulate_sequence

PHI = ((0.9, -0.3), (0.1, 0.8))
SHAPE = (12, 16)  # H*W % 4 == 0: a batch of 1 and of 2 take the same accumulation variant on CUDA


def drifting(scene_range, seed, frames=240, block=20, mean=(1.0, 0.05)):
    """float32 normalised frames (T, H, W) with (a, b) drifting per block."""
    sim = simulate_sequence(frames, *SHAPE, block_length=block, phi=PHI, drive_std=(0.02, 0.02), mean=mean,
                            scene="uniform", scene_range=scene_range, read_noise=0.002, bits=None, seed=seed)
    return sim.frames.astype(np.float32)


def assert_same(got, want, device, what=""):
    """Bit for bit on the CPU. On CUDA within float tolerance: the kernel
    variants are chosen per launch size and device, and the lead's GPU runs
    have not shown that a batch of 2 and one of 1 compile to the same code
    everywhere (the arithmetic per pixel is the same)."""
    if device == "cpu":
        np.testing.assert_array_equal(got, want, err_msg=what)
    else:
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6, err_msg=what)


def corrected_frames(est, frames):
    """Correct (T, B, H, W) in chunks of 40 frames, causal or not."""
    out = []
    for s in range(0, frames.shape[0], 40):
        chunk = to_device_frames(frames[s:s + 40], est.device)
        if est.lookahead:
            est.accumulate(chunk)
        out.append(est.correct(chunk).numpy().reshape(-1, *frames.shape[1:]))
    est.finish()
    return np.concatenate(out)


@pytest.mark.parametrize("causal", [True, False])
def test_statistical_batch_member_equals_its_run_alone(device, causal):
    a, b = drifting((0.2, 0.45), 1), drifting((0.5, 0.95), 2, mean=(0.8, 0.1))
    alone = StatisticalEstimator(1, *SHAPE, device, block=40, causal=causal)
    want = corrected_frames(alone, a[:, None])
    batch = StatisticalEstimator(2, *SHAPE, device, block=40, causal=causal)
    got = corrected_frames(batch, np.stack([a, b], axis=1))
    # clearly different ranges: a shared one would change A's frames
    assert batch.t_min[1] - batch.t_min[0] > 0.2 and batch.t_max[1] - batch.t_max[0] > 0.3
    assert batch.t_min[0] == alone.t_min[0] and batch.t_max[0] == alone.t_max[0]
    assert batch.image_parameters(0) == alone.parameters
    assert_same(got[:, 0], want[:, 0], device)
    assert_same(batch.parameter_maps()[0][0], alone.parameter_maps()[0][0], device)


def test_estimated_range_per_image_matches_numpy(device):
    rng = np.random.default_rng(5)
    ranges = [(0.2, 0.5), (0.4, 0.9), (0.1, 0.3)]
    frames = np.stack([drifting(r, 10 + k, frames=60, block=60) for k, r in enumerate(ranges)], axis=1)
    frames[:, 2, :3, :] = 0.7  # dead rows in image 2: left out of its estimate only
    frames[:, 0] += rng.normal(0, 0.01, frames[:, 0].shape).astype(np.float32)
    noise_var = 1e-5
    est = StatisticalEstimator(3, *SHAPE, device, block=50, noise_var=noise_var)
    est.process(to_device_frames(frames, device))
    t_min, t_max = estimate_range(frames[:50], noise_var)
    np.testing.assert_allclose(est.t_min, t_min, rtol=1e-5)
    np.testing.assert_allclose(est.t_max, t_max, rtol=1e-5)
    np.testing.assert_allclose(est.t_max - est.t_min, [r[1] - r[0] for r in ranges], rtol=0.1)
    np.testing.assert_array_equal(est.range_min.numpy(), est.t_min.astype(np.float32))
    np.testing.assert_array_equal(est.range_max.numpy(), est.t_max.astype(np.float32))
    assert est.parameters["t_min"] == list(est.t_min)
    # a given range is the same for every image
    given = StatisticalEstimator(3, *SHAPE, device, block=50, t_min=0.2, t_max=0.7)
    assert given.t_min.tolist() == [0.2] * 3 and given.parameters["t_min"] == 0.2
    assert given.image_parameters(2)["t_max"] == 0.7


def test_a_static_sequence_names_itself(device):
    frames = np.stack([drifting((0.2, 0.5), 1, frames=40), np.full((40, *SHAPE), 0.4, np.float32)], axis=1)
    est = StatisticalEstimator(2, *SHAPE, device, block=20)
    est.image_names = ["a", "flat"]
    with pytest.raises(InputError, match="cannot estimate Tmin/Tmax of flat: no pixel varies"):
        est.process(to_device_frames(frames, device))


def test_kalman_per_image_models_equal_runs_alone(device):
    a, b = drifting((0.2, 0.45), 1), drifting((0.5, 0.95), 2, mean=(0.8, 0.1))
    models = [dict(phi=PHI, q=np.diag([4e-4, 4e-4]), mean=(1.0, 0.05), t_min=0.2, t_max=0.45),
              dict(phi=((0.7, 0.0), (0.0, 0.95)), q=(1e-4, 1e-5, 2e-4), mean=(0.8, 0.1), t_min=0.5, t_max=0.95)]
    batch = KalmanEstimator(2, *SHAPE, device, block=20, **{k: [m[k] for m in models] for k in models[0]})
    got = corrected_frames(batch, np.stack([a, b], axis=1))
    for k, frames in enumerate((a, b)):
        alone = KalmanEstimator(1, *SHAPE, device, block=20, **models[k])
        assert_same(got[:, k], corrected_frames(alone, frames[:, None])[:, 0], device, f"image {k}")
        assert batch.image_parameters(k) == alone.parameters
    assert np.abs(got[:, 1] - got[:, 0]).max() > 0.1  # the two images were corrected differently
    # one model for all: the same as that model given per image
    shared = KalmanEstimator(2, *SHAPE, device, block=20, **models[0])
    assert shared.parameters["phi"] == [list(r) for r in PHI]
    with pytest.raises(InputError, match="one per sequence"):
        KalmanEstimator(3, *SHAPE, device, phi=[PHI, PHI], q=(1e-4, 0.0, 1e-4), mean=(1.0, 0.0))


def test_restores_an_old_checkpoint_with_one_shared_range(tmp_path, device):
    from nuc_warp.manifest import load_checkpoint, save_checkpoint

    frames = np.stack([drifting((0.2, 0.45), 1, frames=60), drifting((0.5, 0.95), 2, frames=60)], axis=1)
    est = StatisticalEstimator(2, *SHAPE, device, block=20)
    est.process(to_device_frames(frames[:30], device))
    state = est.state_dict()
    assert state["t_min"].shape == (2,)
    path = str(tmp_path / "ckpt.npz")

    def round_trip(state):
        save_checkpoint(path, run_id="r", stop=30, state=state, rough_raw=[0, 0], rough_corr=[0, 0], members=["a", "b"])
        restored = StatisticalEstimator(2, *SHAPE, device, block=20)
        restored.load_state_dict(load_checkpoint(path, "r", ["a", "b"])["state"])
        return restored

    assert round_trip(state).t_min.tolist() == est.t_min.tolist()
    # a checkpoint of the version with one range for the batch: the resumed run goes on with it
    old = round_trip({**state, "t_min": 0.3, "t_max": 0.8})
    assert old.t_min.tolist() == [0.3, 0.3] and old.range_max.numpy().tolist() == [np.float32(0.8)] * 2
    assert round_trip({**state, "t_min": None, "t_max": None}).t_min is None  # before the first block


def _reader(frames, name):
    return ArrayReader(frames, full_scale=1.0, name=name)


@pytest.mark.parametrize("case", ["statistical", "noncausal", "kalman-self"])
def test_correct_a_batch_or_one_sequence_alone_gives_the_same_frames(tmp_path, device, case):
    method, params = {"statistical": ("statistical", {"block": 40}),
                      "noncausal": ("statistical", {"block": 40, "causal": False}),
                      "kalman-self": ("kalman", {"block": 20, "model_from": "self"})}[case]
    a, b = drifting((0.2, 0.45), 1, frames=200), drifting((0.5, 0.95), 2, frames=200, mean=(0.8, 0.1))
    common = dict(method=method, device=device, method_params=params, units="normalized", pixel_type="float",
                  chunk_frames=32)
    correct_sequences([_reader(a, "a"), _reader(b, "b")], str(tmp_path / "batch"), **common)
    correct_sequences([_reader(a, "a")], str(tmp_path / "alone"), **common)
    batch, alone = tmp_path / "batch" / "a", tmp_path / "alone"
    for name in ["frame_000000.exr", "frame_000100.exr", "frame_000199.exr", "parameters.exr"]:
        assert_same(read_exr(str(batch / name))[0], read_exr(str(alone / name))[0], device, name)
    runs = [json.loads((folder / "run.json").read_text()) for folder in (batch, alone, tmp_path / "batch" / "b")]
    assert runs[0]["parameters"] == runs[1]["parameters"]
    assert runs[0]["irradiance_range"] == runs[1]["irradiance_range"]
    assert runs[2]["irradiance_range"][0] - runs[0]["irradiance_range"][0] > 0.2  # b's own range
    attrs = read_exr(str(batch / "parameters.exr"))[1]
    assert json.loads(attrs["nucwarp:irradiance_range"]) == runs[0]["irradiance_range"]
    if method == "kalman":
        assert runs[0]["parameters"]["phi"] != runs[2]["parameters"]["phi"]  # each its own model
    assert sorted(os.listdir(tmp_path / "batch")) == ["a", "b", "run.json"]
