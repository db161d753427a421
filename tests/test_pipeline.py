"""The streaming pipeline: same output as the simple loop, CUDA graphs, errors."""

import os
import threading

import numpy as np
import pytest
import warp as wp

from nuc_warp import LMSEstimator, RLSEstimator
from nuc_warp.correct import correct_sequences
from nuc_warp.estimator import to_device_frames
from nuc_warp.exr import read_exr
from nuc_warp.io import ArrayReader
from nuc_warp.pipeline import Job, plan_jobs
from nuc_warp.simulate import simulate_sequence

T, H, W = 37, 20, 24  # 37 frames: chunks of 8 leave a partial one


def sequences(n=2):
    return [simulate_sequence(T, H, W, seed=s) for s in range(n)]


def read_frames(folder):
    return np.stack([read_exr(os.path.join(folder, f"frame_{k:06d}.exr"))[0][:, :, 0] for k in range(T)])


@pytest.mark.parametrize("method,cls,params", [("lms", LMSEstimator, {"step": 0.1}),
                                               ("lms", LMSEstimator, {"step": 0.1, "gate": 0.01, "adaptive": True}),
                                               ("rls", RLSEstimator, {"forgetting": 0.99})])
def test_pipeline_equals_the_simple_loop(tmp_path, device, method, cls, params):
    sims = sequences()
    readers = [ArrayReader(s.frames, name=f"s{k}", bits=14) for k, s in enumerate(sims)]
    correct_sequences(readers, str(tmp_path / "o"), method=method, device=device, method_params=params,
                      chunk_frames=8, pixel_type="float", units="normalized", writer_threads=3)
    est = cls(2, H, W, device, **params)
    frames = np.stack([r.read(0, T) for r in readers], axis=1)  # the readers' own normalisation
    loop = est.process(to_device_frames(frames, device)).numpy().reshape(T, 2, H, W)
    for k in range(2):
        got = read_frames(tmp_path / "o" / f"s{k}")
        if wp.get_device(device).is_cpu:
            np.testing.assert_array_equal(got, loop[:, k])  # bit for bit
        else:
            np.testing.assert_allclose(got, loop[:, k], rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("method,params", [("lms", {}), ("lms", {"gate": 0.01, "adaptive": True}),  # gated: state
                                           ("rls", {"forgetting": 0.99}),  # set on frame 0
                                           ("rls", {"forgetting": 0.99, "window": 11})])  # "rows", not "strips"
def test_graph_replayed_chunks_equal_per_frame_launches(tmp_path, device, method, params):
    if not wp.get_device(device).is_cuda:
        pytest.skip("CUDA graphs")
    sims = sequences(1)
    outs = []
    for use_graphs in (True, False):
        folder = tmp_path / str(use_graphs)
        correct_sequences([ArrayReader(sims[0].frames, name="s", bits=14)], str(folder), method=method,
                          device=device, method_params=params, chunk_frames=8, pixel_type="float",
                          units="normalized", use_graphs=use_graphs)
        outs.append(read_frames(folder))
    np.testing.assert_allclose(outs[0], outs[1], rtol=1e-6, atol=1e-7)
    assert np.abs(outs[0] - sims[0].frames / np.float32(2**14 - 1)).max() > 1e-3  # the correction acted


def test_plan_reads_noncausal_blocks_twice():
    assert plan_jobs(10, 4, 0) == [Job("correct", 0, 4), Job("correct", 4, 8), Job("correct", 8, 10)]
    assert plan_jobs(7, 4, 5) == [Job("accumulate", 0, 4), Job("accumulate", 4, 5), Job("correct", 0, 4),
                                  Job("correct", 4, 5), Job("accumulate", 5, 7), Job("finish"),
                                  Job("correct", 5, 7)]


class FailingReader(ArrayReader):
    """Fails when the pipeline's reader thread reads frame 16 on: through
    ``read`` (float frames) or ``read_counts`` (the CUDA pipeline uploads
    integer counts as they are); the checks before the run, in the main
    thread, read the frames unharmed."""

    def read_counts(self, start, stop):
        if start >= 16 and threading.current_thread() is not threading.main_thread():
            raise OSError("disk went away")
        return super().read_counts(start, stop)


def no_partial_files(folder):
    names = os.listdir(folder) if os.path.exists(folder) else []
    assert not [n for n in names if "partial" in n]
    for n in names:  # every EXR present is complete (run.json and the checkpoint: tests/test_resume.py)
        if n.endswith(".exr"):
            read_exr(os.path.join(folder, n))
    return names


def test_reader_error_stops_the_run_without_a_partial_file(tmp_path, device):
    sim = sequences(1)[0]
    out = tmp_path / "o"
    with pytest.raises(OSError, match="disk went away"):
        correct_sequences([FailingReader(sim.frames, name="s", bits=14)], str(out), device=device, chunk_frames=8)
    names = no_partial_files(out)
    assert len(names) <= 16 and "parameters.exr" not in names


def test_writer_error_stops_the_run_without_a_partial_file(tmp_path, device, monkeypatch):
    import nuc_warp.exr as exr

    real = exr.write_exr

    def failing(path, image, **kw):
        if path.endswith("frame_000010.exr"):
            # fail in the middle of writing: the temporary file exists, then is removed
            raise OSError("no space left on device")
        return real(path, image, **kw)

    monkeypatch.setattr(exr, "write_exr", failing)
    sim = sequences(1)[0]
    out = tmp_path / "o"
    with pytest.raises(OSError, match="no space left"):
        correct_sequences([ArrayReader(sim.frames, name="s", bits=14)], str(out), device=device, chunk_frames=8,
                          writer_threads=2)
    names = no_partial_files(out)
    assert "frame_000010.exr" not in names and "parameters.exr" not in names


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_counts_normalised_on_the_device(device, rng, dtype):
    from nuc_warp.kernels import parameters

    counts = rng.integers(0, np.iinfo(dtype).max, 2 * 3 * 5 * 7).astype(dtype)
    inv = np.array([1 / 255.0, 1 / 1023.0], np.float32)
    out = wp.empty(counts.size, dtype=wp.float32, device=device)
    wp.launch(parameters.normalise_counts, counts.size,
              inputs=[wp.array(counts, device=device), 5 * 7, 2, wp.array(inv, device=device)], outputs=[out],
              device=device)
    expected = counts.reshape(3, 2, 35).astype(np.float32) * inv[None, :, None]
    np.testing.assert_array_equal(out.numpy().reshape(3, 2, 35), expected)


def test_chunk_length_keeps_the_constraint_schedule_graph_safe():
    from nuc_warp.estimator import CONSTRAINT_EVERY
    from nuc_warp.pipeline import BUFFER_BYTES, chunk_length

    assert chunk_length(32, 100) == 32 and chunk_length(10, 100) == 8 and chunk_length(7, 100) == 6
    assert chunk_length(1, 100) == 1 and chunk_length(3, 100) == 2
    capped = chunk_length(1000, BUFFER_BYTES // (4 * 27))  # the buffer cap leaves 27 frames
    assert capped == 24 and capped % CONSTRAINT_EVERY == 0
