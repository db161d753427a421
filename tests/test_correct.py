"""The correction driver and EXR outputs: round trip, metadata, refusals."""

import os

import numpy as np
import pytest

from nuc_warp import InputError, LMSEstimator, open_sequence
from nuc_warp.correct import correct_sequences
from nuc_warp.estimator import to_device_frames
from nuc_warp.exr import read_exr, write_exr
from nuc_warp.io import ArrayReader
from nuc_warp.simulate import simulate_sequence


def test_exr_round_trip_half_and_float(tmp_path, rng):
    image = rng.uniform(0, 4000, (9, 13)).astype(np.float32)
    for pixel_type, rtol in (("half", 2.0**-11), ("float", 0.0)):
        path = str(tmp_path / f"{pixel_type}.exr")
        write_exr(path, image, pixel_type=pixel_type, attributes={"nucwarp:method": "lms", "nucwarp:frame": 3,
                                                                  "nucwarp:parameters": {"step": 0.1}})
        pixels, attrs = read_exr(path)
        assert pixels.shape == (9, 13, 1)
        np.testing.assert_allclose(pixels[:, :, 0], image, rtol=rtol)
        assert attrs["nucwarp:method"] == "lms" and attrs["nucwarp:frame"] == 3
        assert attrs["nucwarp:parameters"] == '{"step": 0.1}'
        assert attrs["compression"] == "zip"
    assert not [f for f in os.listdir(tmp_path) if "partial" in f]


def test_lossy_compression_needs_consent(tmp_path):
    reader = ArrayReader(np.zeros((2, 4, 4), np.uint16), name="z")
    with pytest.raises(InputError, match="lossy"):
        correct_sequences([reader], str(tmp_path / "o"), device="cpu", compression="dwaa")
    assert not (tmp_path / "o").exists()


def simulated_reader(name, seed, frames=12):
    sim = simulate_sequence(frames, 16, 20, seed=seed)
    return ArrayReader(sim.frames, name=name, bits=14), sim


def test_batch_run_writes_every_frame_with_metadata(tmp_path, device):
    (ra, sim_a), (rb, _) = simulated_reader("a", 1), simulated_reader("b", 2)
    out = tmp_path / "out"
    summary = correct_sequences([ra, rb], str(out), device=device, method_params={"step": 0.1}, chunk_frames=5)
    assert summary.frames_in == summary.frames_written == 24
    for name in "ab":
        files = sorted(os.listdir(out / name))
        assert files == [f"frame_{k:06d}.exr" for k in range(12)] + ["parameters.exr", "run.json"]
    # the batched run equals a single-sequence run of the same estimator
    est = LMSEstimator(1, 16, 20, device, step=0.1)
    x = est.process(to_device_frames(sim_a.frames / np.float32(2**14 - 1), device)).numpy().reshape(12, 16, 20)
    pixels, attrs = read_exr(str(out / "a" / "frame_000011.exr"))
    np.testing.assert_allclose(pixels[:, :, 0], x[11] * (2**14 - 1), rtol=2.0**-10)
    assert attrs["nucwarp:method"] == "lms" and attrs["nucwarp:frame"] == 11
    assert attrs["nucwarp:version"] and attrs["nucwarp:units"] == "counts"
    maps, mattrs = read_exr(str(out / "a" / "parameters.exr"))
    names = mattrs["channelnames"]
    assert sorted(names) == ["gain", "offset"]
    g, o = est.gain.numpy().reshape(16, 20), est.offset.numpy().reshape(16, 20)
    np.testing.assert_allclose(maps[:, :, names.index("gain")], 1 / g, rtol=1e-6)
    np.testing.assert_allclose(maps[:, :, names.index("offset")], -o / g * (2**14 - 1), rtol=1e-5, atol=1e-3)
    assert summary.sequences[0].roughness_corrected < summary.sequences[0].roughness_raw


def test_existing_outputs_are_kept_without_overwrite(tmp_path):
    reader, _ = simulated_reader("s", 3, frames=4)
    out = tmp_path / "out"
    correct_sequences([reader], str(out), device="cpu")
    before = {f: os.path.getmtime(out / f) for f in os.listdir(out)}
    with pytest.raises(InputError, match="exist already.*--overwrite"):
        correct_sequences([reader], str(out), device="cpu")
    assert {f: os.path.getmtime(out / f) for f in os.listdir(out)} == before
    correct_sequences([reader], str(out), device="cpu", overwrite=True)


def test_output_folder_equal_to_input_folder(tmp_path):
    path = tmp_path / "seq.npy"
    np.save(path, np.zeros((3, 8, 8), np.uint16))
    with pytest.raises(InputError, match="is the folder of input"):
        correct_sequences([open_sequence(str(path))], str(tmp_path), device="cpu")
    assert os.listdir(tmp_path) == ["seq.npy"]


def test_nan_input_writes_nothing(tmp_path):
    frames = np.ones((40, 8, 8), np.float32)
    frames[39, 0, 0] = np.inf  # in the last chunk: still refused before the first write
    path = tmp_path / "in" / "f.npy"
    path.parent.mkdir()
    np.save(path, frames)
    out = tmp_path / "out"
    with pytest.raises(InputError, match="non-finite"):
        correct_sequences([open_sequence(str(path))], str(out), device="cpu", chunk_frames=8)
    assert not out.exists() or not os.listdir(out)


def test_duplicate_names_in_a_batch(tmp_path):
    r1, _ = simulated_reader("same", 1, 3)
    r2, _ = simulated_reader("same", 2, 3)
    with pytest.raises(InputError, match="named 'same'"):
        correct_sequences([r1, r2], str(tmp_path / "o"), device="cpu")


def test_sequences_of_different_shapes_run_as_separate_batches(tmp_path):
    r1, _ = simulated_reader("short", 1, 3)
    r2, _ = simulated_reader("long", 2, 5)
    summary = correct_sequences([r1, r2], str(tmp_path / "o"), device="cpu")
    assert [s.frames_written for s in summary.sequences] == [3, 5]


@pytest.mark.parametrize("causal", [True, False])
def test_statistical_method_through_the_driver(tmp_path, device, causal):
    sim = simulate_sequence(50, 12, 16, scene="uniform", seed=9)
    counts = sim.frames.copy()
    counts[:, 2, 3] = 0  # a dead pixel
    reader = ArrayReader(counts, name="u", bits=14)
    out = tmp_path / "o"
    summary = correct_sequences([reader], str(out), method="statistical", device=device,
                                method_params={"block": 20, "t_min": 0.2, "t_max": 0.7, "causal": causal},
                                chunk_frames=7)
    assert summary.frames_written == 50 and summary.sequences[0].invalid_pixels == 1
    maps, attrs = read_exr(str(out / "parameters.exr"))
    assert sorted(attrs["channelnames"]) == ["gain", "invalid", "offset"]  # EXR orders channels by name
    invalid = maps[:, :, attrs["channelnames"].index("invalid")]
    assert invalid[2, 3] == 1.0 and invalid.sum() == 1.0
    first, _ = read_exr(str(out / "frame_000000.exr"))
    y0 = counts[0].astype(np.float32)
    if causal:  # the first block is corrected with the identity
        np.testing.assert_allclose(first[:, :, 0], y0, rtol=2.0**-10)
    else:  # ... or with its own estimate
        assert np.abs(first[:, :, 0] - y0).max() > 10.0
    assert all(np.isfinite(read_exr(str(out / f"frame_{k:06d}.exr"))[0]).all() for k in range(50))


def read_sequence(folder, n):
    return np.stack([read_exr(os.path.join(folder, f"frame_{k:06d}.exr"))[0][:, :, 0] for k in range(n)])


def fixed_pattern(frames, truth):
    """Spatial std of the time mean of ``frames - truth`` over the second
    half (the pattern the correction left; its spatial mean removed)."""
    residual = (frames.astype(np.float64) - truth)[len(truth) // 2:].mean(axis=0)
    return float((residual - residual.mean()).std())


def test_uint8_counts_end_to_end(tmp_path, device):
    """uint8 frames: full scale 255 from the dtype, output in counts, the
    same frames as 8-bit counts in uint16, finite, the FPN removed."""
    sim = simulate_sequence(64, 32, 40, bits=8, seed=5)
    runs = {}
    for name, reader in (("u8", ArrayReader(sim.frames.astype(np.uint8), name="u8")),
                         ("u16", ArrayReader(sim.frames, name="u16", bits=8))):
        summary = correct_sequences([reader], str(tmp_path / name), device=device)
        runs[name] = summary.sequences[0], read_sequence(tmp_path / name, 64)
    info, frames = runs["u8"]
    assert (info.full_scale, info.full_scale_source, info.pixel_type) == (255.0, "dtype", "half")
    np.testing.assert_allclose(frames, runs["u16"][1], rtol=2.0**-10)
    assert np.isfinite(frames).all()
    assert abs(frames.mean() - sim.frames.mean()) < 1.0  # counts, not normalised units
    truth = sim.scene.astype(np.float64) * 255
    raw, corrected = fixed_pattern(sim.frames, truth), fixed_pattern(frames, truth)
    assert raw > 10.0 and corrected < 0.3 * raw, (raw, corrected)  # measured 14.0 -> 3.1 counts
    assert info.roughness_corrected < 0.5 * info.roughness_raw


def test_bundled_sample_pattern_is_removed(tmp_path, device):
    """The sample's known synthetic pattern (nuc_warp/sample.py): the default
    correction removes most of it from the frames and recovers its offsets."""
    from nuc_warp.sample import load_sample, sample_reader

    sample = load_sample()
    full_scale = float(2 ** int(sample["bits"]) - 1)
    a, b = sample["pattern_gain"].astype(np.float64), sample["pattern_offset"].astype(np.float64)
    counts = sample["frames"].astype(np.float64) / full_scale
    truth = (counts - b) / a  # the real Lepton frames without the pattern (up to rounding)
    correct_sequences([sample_reader()], str(tmp_path / "o"), device=device, units="normalized",
                      pixel_type="float")
    frames = read_sequence(tmp_path / "o", len(counts))
    raw, corrected = fixed_pattern(counts, truth), fixed_pattern(frames, truth)
    assert corrected < 0.5 * raw, (raw, corrected)  # measured 1.65e-3 -> 0.61e-3
    maps, attrs = read_exr(str(tmp_path / "o" / "parameters.exr"))
    offset = maps[:, :, attrs["channelnames"].index("offset")]
    assert np.corrcoef(offset.ravel(), b.ravel())[0, 1] > 0.6  # measured 0.76


def test_summary_warns_when_the_correction_roughens_the_frames(tmp_path):
    """An irradiance range that misses the data (statistical method) makes the
    output far rougher than the input: the summary says so."""
    from nuc_warp.simulate import simulate_sequence

    sim = simulate_sequence(40, 16, 20, seed=3)  # a panned texture: smooth raw frames
    reader = ArrayReader(sim.frames, name="s", bits=14)
    params = {"block": 10, "t_min": 0.0, "t_max": 0.01}  # the data spans about 0.15-0.9
    summary = correct_sequences([reader], str(tmp_path / "bad"), method="statistical", device="cpu",
                                method_params=params, pixel_type="float")
    s = summary.sequences[0]
    assert s.roughness_corrected > 1.5 * s.roughness_raw and "WARNING: the corrected frames are" in summary.lines()[0]
    good = correct_sequences([ArrayReader(sim.frames, name="s", bits=14)], str(tmp_path / "good"),
                             method="statistical", device="cpu", method_params={"block": 10})
    assert "WARNING" not in good.lines()[0]


@pytest.mark.parametrize("method", ["statistical", "kalman"])
def test_summary_warns_when_many_pixels_have_no_valid_gain(tmp_path, method):
    """A scene static in the left half of the frame: those pixels get no valid
    gain; the summary says how many and warns (here 50 %, above 10 %)."""
    sim = simulate_sequence(48, 12, 16, seed=2, bits=14)
    frames = sim.frames.copy()
    frames[:, :, :8] = frames[0, :, :8]  # static left half
    params = {"block": 8, "t_min": 0.2, "t_max": 0.7}
    if method == "kalman":
        params.update(phi=((0.9, 0.0), (0.0, 0.9)), q=((1e-4, 0.0), (0.0, 1e-4)), mean=(1.0, 0.0))
    summary = correct_sequences([ArrayReader(frames, name="half", bits=14)], str(tmp_path / "o"), method=method,
                                device="cpu", method_params=params)
    line = summary.lines()[0]
    assert summary.sequences[0].invalid_pixels == 12 * 8 and "96 pixel(s) without a valid gain" in line
    assert "WARNING: 50% of the pixels have no valid gain" in line
    moving = correct_sequences([ArrayReader(sim.frames, name="moving", bits=14)], str(tmp_path / "m"),
                               method=method, device="cpu", method_params=params)
    assert "WARNING" not in moving.lines()[0]
