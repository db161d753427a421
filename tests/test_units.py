"""Input in any units and output that never overflows: float frames in counts,
kelvin or 0..1 get a full scale from the data (the same normalised range, so
the step sizes mean the same), integer counts above the full scale are an
error before anything is written, and half output is chosen only where it
cannot overflow."""

import os

import numpy as np
import pytest
import warp as wp

from nuc_warp import InputError, LMSEstimator, open_sequence
from nuc_warp.correct import correct_sequences
from nuc_warp.exr import read_exr
from nuc_warp.io import ArrayReader
from nuc_warp.metrics import SUMS_PER_ROW, mean_psnr, nonfinite_from_sums, roughness_from_sums, roughness_numpy
from nuc_warp.simulate import simulate_sequence

T, H, W = 120, 32, 40
# float frames in three unit systems: an affine map of the same simulated
# normalised sequence (PSNR against the truth is affine-invariant)
UNITS = {"counts": (0.0, 16383.0), "kelvin": (290.0, 25.0), "radiance": (0.0, 1.0)}
# per method: parameters, the simulated scene (the statistical method assumes a
# uniformly distributed irradiance) and the minimum PSNR gain over the raw
# frames (last 40 frames); measured on CPU, the same in every unit system:
# raw 19.1 dB, LMS +13, RLS +11; uniform scene: raw 19.6 dB, statistical +6.2
METHODS = {"lms": ({"step": 0.05}, "texture", 10.0), "rls": ({}, "texture", 8.0),
           "statistical": ({"block": 40}, "uniform", 4.0)}


def read_frames(folder, n):
    return np.stack([read_exr(os.path.join(folder, f"frame_{k:06d}.exr"))[0][:, :, 0] for k in range(n)])


@pytest.fixture(scope="module")
def simulated():
    return {scene: simulate_sequence(T, H, W, bits=None, scene=scene, seed=3) for scene in ("texture", "uniform")}


@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize("units", sorted(UNITS))
def test_float_input_in_any_units_is_corrected(tmp_path, device, simulated, units, method):
    params, scene, min_gain = METHODS[method]
    sim = simulated[scene]
    pedestal, gain = UNITS[units]
    frames = (pedestal + gain * sim.frames.astype(np.float64)).astype(np.float32)
    reader = ArrayReader(frames, name="f")
    assert reader.full_scale_source == "data"
    assert reader.full_scale == pytest.approx(np.percentile(np.abs(frames[:32]), 99.9), rel=1e-6)
    out = tmp_path / "o"
    summary = correct_sequences([reader], str(out), method=method, device=device, method_params=params,
                                chunk_frames=16)
    corrected = read_frames(out, T)
    assert np.isfinite(corrected).all()
    last = slice(T - 40, T)
    raw_psnr = mean_psnr(frames[last], sim.scene[last])
    assert mean_psnr(corrected[last], sim.scene[last]) > raw_psnr + min_gain
    s = summary.sequences[0]
    if scene == "texture":  # (an i.i.d. uniform scene is as rough as noise)
        assert s.roughness_corrected < 0.7 * s.roughness_raw
    # written back in the input's own units, as float (the input's precision)
    contrast = frames[last].std()
    assert abs(corrected[last].mean() - frames[last].mean()) < 0.2 * contrast
    _, attrs = read_exr(str(out / "frame_000000.exr"))
    assert attrs["nucwarp:full_scale"] == pytest.approx(reader.full_scale)
    assert attrs["nucwarp:full_scale_source"] == "data"
    assert s.pixel_type == "float" and "from the data" in summary.lines()[0]


def test_float_input_of_a_constant_or_given_scale():
    assert ArrayReader(np.zeros((2, 4, 4), np.float32)).full_scale == 1.0  # nothing to scale by
    r = ArrayReader(np.full((2, 4, 4), 300.0, np.float32), full_scale=400.0)
    assert (r.full_scale, r.full_scale_source) == (400.0, "given")
    np.testing.assert_allclose(r.read(0, 2), 0.75)
    r = ArrayReader(np.full((2, 4, 4), 3000.0, np.float32), bits=12)
    assert (r.full_scale, r.full_scale_source) == (4095.0, "bits")


# --- integer counts above the full scale: an error naming file, frame, value


def assert_refused(reader, out, match):
    with pytest.raises(InputError, match=match) as info:
        correct_sequences([reader], str(out), device="cpu", chunk_frames=8)
    assert "\n" not in str(info.value)
    assert not out.exists() or not os.listdir(out)  # refused before the first write


def test_npy_counts_above_bits_are_refused(tmp_path):
    counts = np.full((40, 6, 8), 9000, np.uint16)  # 14-bit counts
    counts[37, 2, 5] = 16384  # one count above 2^14 - 1, in the last chunk
    path = tmp_path / "in" / "seq.npy"
    path.parent.mkdir()
    np.save(path, counts)
    assert_refused(open_sequence(str(path), bits=14), tmp_path / "o",
                   r"seq\.npy: frame 37 has the count 16384 at row 2, column 5, above the full scale 16383 "
                   r"\(from --bits\); check --bits")
    assert_refused(open_sequence(str(path), bits=8), tmp_path / "o", r"frame 0 has the count 9000 .* 255")
    assert_refused(open_sequence(str(path), full_scale=4000), tmp_path / "o", r"frame 0 .*\(--full-scale\)")
    # uint16 without --bits cannot exceed its full scale: the data is not scanned, and the run goes through
    assert open_sequence(str(path)).full_scale == 65535


def test_bits_beyond_the_sample_width_are_refused(tmp_path):
    counts = np.full((4, 6, 8), 200, np.uint8)
    path = tmp_path / "seq.npy"
    np.save(path, counts)
    # 8-bit samples never reach 2^14 - 1: normalised they would lie below 0.016, and LMS then barely moves g
    with pytest.raises(InputError, match=r"seq\.npy: --bits 14 is more than the 8 bits of its uint8 samples"):
        open_sequence(str(path), bits=14)
    np.save(tmp_path / "s16.npy", counts.astype(np.uint16))
    with pytest.raises(InputError, match=r"--bits 17 is more than the 16 bits of its uint16 samples"):
        open_sequence(str(tmp_path / "s16.npy"), bits=17)
    assert open_sequence(str(path), bits=8).full_scale == 255 and open_sequence(str(path), bits=6).full_scale == 63
    assert open_sequence(str(path), full_scale=16383).full_scale == 16383  # a given scale is the user's choice


def test_big_endian_raw_read_as_little_endian_is_refused(tmp_path, rng):
    counts = rng.integers(0, 2**14, (12, 6, 8), dtype=np.uint16)
    path = tmp_path / "in" / "grab.raw"
    path.parent.mkdir()
    path.write_bytes(counts.astype(">u2").tobytes())
    assert_refused(open_sequence(str(path), shape=(6, 8), dtype="u2", bits=14), tmp_path / "o",
                   r"grab\.raw: frame 0 has the count \d+ .* try --dtype '>u2'")
    # the right byte order passes and reads the counts
    reader = open_sequence(str(path), shape=(6, 8), dtype=">u2", bits=14)
    reader.validate()
    np.testing.assert_allclose(reader.read(0, 12), counts / np.float32(2**14 - 1), rtol=1e-6)


def test_image_sequence_counts_above_bits_name_the_file(tmp_path):
    import OpenImageIO as oiio

    folder = tmp_path / "pngs"
    folder.mkdir()
    for k in range(6):
        frame = np.full((5, 7, 1), 3000 + k, np.uint16)
        if k == 4:
            frame[1, 3] = 5000  # above 12 bits
        out = oiio.ImageOutput.create(str(folder / f"f{k}.png"))
        assert out.open(str(folder / f"f{k}.png"), oiio.ImageSpec(7, 5, 1, oiio.UINT16))
        assert out.write_image(frame)
        out.close()
    assert_refused(open_sequence(str(folder / "f*.png"), bits=12), tmp_path / "o",
                   r"f4\.png: frame 4 has the count 5000 at row 1, column 3, above the full scale 4095")


# --- output pixel type: half only where it cannot overflow


def exr_format(path):
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    try:
        return str(inp.spec().format)
    finally:
        inp.close()


@pytest.fixture(scope="module")
def counts16():
    """16-bit counts near full scale: corrected counts go above 65504."""
    return simulate_sequence(24, 16, 20, bits=16, scene_range=(0.85, 0.98), seed=5).frames


def test_16bit_counts_default_to_float_output(tmp_path, device, counts16):
    out = tmp_path / "o"
    summary = correct_sequences([ArrayReader(counts16, name="c")], str(out), device=device, chunk_frames=8)
    s = summary.sequences[0]
    assert (s.pixel_type, s.clamped_pixels) == ("float", 0) and "float EXR (counts up to 2" in summary.lines()[0]
    assert exr_format(out / "frame_000000.exr") == "float"
    corrected = read_frames(out, 24)
    assert np.isfinite(corrected).all() and (corrected > 65504).sum() > 100  # half would hold +Inf there


def test_forced_half_clamps_and_counts(tmp_path, device, counts16):
    summaries = {}
    for pixel_type in ("float", "half"):
        summaries[pixel_type] = correct_sequences([ArrayReader(counts16, name="c")], str(tmp_path / pixel_type),
                                                  device=device, chunk_frames=8, pixel_type=pixel_type)
    assert summaries["half"].sequences[0].pixel_type_reason == ""  # given, not chosen
    as_float, as_half = read_frames(tmp_path / "float", 24), read_frames(tmp_path / "half", 24)
    assert exr_format(tmp_path / "half" / "frame_000000.exr") == "half"
    assert np.isfinite(as_half).all() and as_half.max() == 65504.0
    above = int((np.abs(as_float) > 65504).sum())
    clamped = summaries["half"].sequences[0].clamped_pixels
    assert clamped > 100 and abs(clamped - above) <= 0.01 * above  # CPU: equal; CUDA: float rounding
    assert f"{clamped} pixel(s) clamped to the half range +-65504" in summaries["half"].lines()[0]


def test_14bit_counts_stay_half(tmp_path):
    sim = simulate_sequence(8, 12, 16, bits=14, seed=1)
    out = tmp_path / "o"
    summary = correct_sequences([ArrayReader(sim.frames, name="s", bits=14)], str(out), device="cpu")
    assert summary.sequences[0].pixel_type == "half" and exr_format(out / "frame_000007.exr") == "half"
    assert "float EXR" not in summary.lines()[0]


# --- a NaN/Inf corrected pixel stops the run before its chunk is written


@pytest.mark.parametrize("kernel", ["sum_roughness_rows", "sum_roughness_rows_cpu"])
def test_roughness_sums_count_nonfinite_pixels(device, rng, kernel):
    from nuc_warp.kernels import roughness as roughness_kernels

    if kernel.endswith("_cpu") and not wp.get_device(device).is_cpu:
        pytest.skip("CPU path")
    h, w = 6, 40  # 40: the CPU kernel's 16 lanes and its remainder loop
    images = rng.uniform(-1.0, 1.0, (4, h, w)).astype(np.float32)
    images[1, 2, 3], images[1, 2, 39], images[1, 5, 0] = np.nan, np.inf, -np.inf
    images[3, 0, 17] = np.nan
    images[2] *= np.float32(1e37)  # finite, but their float32 lane sums overflow on the CPU: no false count
    sums = wp.empty(SUMS_PER_ROW * 4 * h, dtype=wp.float64, device=device)
    frames = wp.array(images.ravel(), dtype=wp.float32, device=device)
    wp.launch(getattr(roughness_kernels, kernel), 4 * h, inputs=[frames, h, w], outputs=[sums], device=device)
    np.testing.assert_array_equal(nonfinite_from_sums(sums.numpy(), h), [0, 3, 0, 1])
    rough = roughness_from_sums(sums.numpy(), h)
    assert np.isnan(rough[[1, 3]]).all()  # never a finite roughness for such an image
    np.testing.assert_allclose(rough[0], roughness_numpy(images[0]), rtol=1e-6)


class PoisonedLMS(LMSEstimator):
    """LMS whose gain turns NaN at one pixel of batch member 1 before frame
    ``poison_at`` (a diverging estimator); None: poisoned before the run (its
    chunks may then be captured in CUDA graphs)."""

    poison_at = None

    def poison(self):
        p = self.height * self.width + 3 * self.width + 5  # member 1, row 3, column 5
        wp.copy(self.gain, wp.array([np.nan], dtype=wp.float32, device=self.device), dest_offset=p, count=1)

    def step(self, frames, frame_offset, corrected):
        if self.frames_seen == self.poison_at:
            self.poison()
        super().step(frames, frame_offset, corrected)

    def graph_safe(self, num_frames):
        return self.poison_at is None and super().graph_safe(num_frames)  # a replay would not poison


def poisoned_factory(poison_at):
    def make(method, batch, height, width, device, **params):
        est = PoisonedLMS(batch, height, width, device, **params)
        if poison_at == 0:
            est.poison()
        else:
            est.poison_at = poison_at
        return est
    return make


@pytest.mark.parametrize("poison_at", [0, 21])
def test_diverging_correction_stops_before_writing_nonfinite_frames(tmp_path, device, monkeypatch, poison_at):
    import nuc_warp.correct

    monkeypatch.setattr(nuc_warp.correct, "make_estimator", poisoned_factory(poison_at))
    readers = [ArrayReader(simulate_sequence(40, 12, 16, seed=s).frames, name=f"s{s}", bits=14) for s in range(2)]
    out = tmp_path / "o"
    first_unwritten = poison_at // 8 * 8  # chunks of 8 frames: the bad one is not written at all
    with pytest.raises(InputError, match=rf"^s1: the correction diverged at frame {poison_at} \(1 NaN/Inf "
                                         rf"corrected pixel\(s\)\); stopped before writing frame {first_unwritten}"
                       ) as info:
        correct_sequences(readers, str(out), device=device, chunk_frames=8, pixel_type="float")
    # the same input stops a resumed run again: the note says to fix the cause first
    assert "once its cause is fixed, the same command with --resume continues it" in " ".join(info.value.__notes__)
    for name in ("s0", "s1"):
        written = sorted(os.listdir(out / name)) if (out / name).exists() else []
        assert "parameters.exr" not in written
        for f in (f for f in written if f.startswith("frame_")):  # run.json sits beside them
            assert int(f[6:12]) < first_unwritten and np.isfinite(read_exr(str(out / name / f))[0]).all()


def test_diverging_correction_is_one_line_exit_2(tmp_path, monkeypatch, capsys):
    import nuc_warp.correct
    from nuc_warp.cli import main

    monkeypatch.setattr(nuc_warp.correct, "make_estimator", poisoned_factory(21))
    for s in range(2):
        np.save(tmp_path / f"s{s}.npy", simulate_sequence(30, 12, 16, seed=s).frames)
    code = main(["correct", str(tmp_path / "s0.npy"), str(tmp_path / "s1.npy"), "--bits", "14", "--chunk", "8",
                 "-o", str(tmp_path / "o"), "--device", "cpu", "--quiet"])
    lines = capsys.readouterr().err.splitlines()
    assert code == 2 and len(lines) == 1, lines
    assert lines[0].startswith("nuc-warp: error: ") and "s1.npy: the correction diverged at frame 21" in lines[0]


@pytest.mark.parametrize("pixel_type", ["half", "float"])
def test_writer_refuses_nonfinite_frames(tmp_path, pixel_type):
    from nuc_warp.exr import FrameWriter

    w = FrameWriter(str(tmp_path), 3, pixel_type=pixel_type)
    frame = np.full((4, 5), 1e5, np.float32)
    w.write(0, frame)
    assert w.clamped == (20 if pixel_type == "half" else 0)
    for k, bad in ((1, np.inf), (2, np.nan)):
        frame[2, 3] = bad
        with pytest.raises(InputError, match=rf"frame {k} holds NaN/Inf in output units"):
            w.write(k, frame)
    assert sorted(os.listdir(tmp_path)) == ["frame_000000.exr"] and w.written == 1
