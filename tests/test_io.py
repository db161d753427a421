"""Readers: every format, raw headers, streaming memory bound, bad input."""

import tracemalloc

import numpy as np
import pytest

from nuc_warp import InputError, open_sequence
from nuc_warp.exr import write_exr

from conftest import shared_data


def write_oiio(path, image, fmt):
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(path)
    assert out is not None, oiio.geterror()
    spec = oiio.ImageSpec(image.shape[1], image.shape[0], 1, fmt)
    assert out.open(path, spec), out.geterror()
    assert out.write_image(image[:, :, None]), out.geterror()
    out.close()


@pytest.fixture
def counts(rng):
    return rng.integers(0, 2**14, (5, 12, 16), dtype=np.uint16)


def read_all(reader, chunk=2):
    return np.concatenate([f for _, f in reader.chunks(chunk)])


def test_npy(tmp_path, counts):
    path = tmp_path / "seq.npy"
    np.save(path, counts)
    r = open_sequence(str(path), bits=14)
    assert r.shape == (5, 12, 16) and r.full_scale == 2**14 - 1 and r.name == "seq"
    np.testing.assert_allclose(read_all(r), counts / (2**14 - 1), rtol=1e-6)


@pytest.mark.parametrize("dtype", ["u1", "u2", "<u2", ">u2", "u4", "f4", ">f4"])
def test_raw_with_file_and_frame_headers(tmp_path, rng, dtype):
    np_dtype = np.dtype(dtype if dtype[0] in "<>" else "<" + dtype)
    frames = (rng.random((4, 6, 7)) * (1 if np_dtype.kind == "f" else 200)).astype(np_dtype)
    path = tmp_path / "seq.raw"
    with open(path, "wb") as f:
        f.write(b"H" * 100)  # file header
        for frame in frames:
            f.write(b"\xee" * 32)  # per-frame record header
            f.write(frame.tobytes())
    r = open_sequence(str(path), shape=(6, 7), dtype=dtype, header_bytes=100, frame_header_bytes=32)
    assert r.shape == (4, 6, 7)
    if np_dtype.kind == "f":  # the full scale of float data comes from the data
        assert r.full_scale_source == "data" and r.full_scale == pytest.approx(np.percentile(frames, 99.9))
    else:
        assert r.full_scale_source == "dtype" and r.full_scale == np.iinfo(np_dtype).max
    np.testing.assert_allclose(read_all(r, 3), frames.astype(np.float64) / r.full_scale, rtol=1e-6)


def test_lepton_grabber_layout(tmp_path):
    """160x120 uint16 frames each behind a 32-byte record header."""
    real = np.load(shared_data("lepton_static_160x120.npy"))[:10]
    path = tmp_path / "lepton.bin"
    with open(path, "wb") as f:
        for frame in real:
            f.write(np.arange(32, dtype=np.uint8).tobytes() + frame.astype("<u2").tobytes())
    r = open_sequence(str(path), shape=(120, 160), dtype="u2", frame_header_bytes=32, bits=14)
    np.testing.assert_array_equal(r.read_counts(0, 10), real)


def test_multipage_tiff_keeps_counts(tmp_path, counts):
    import OpenImageIO as oiio

    path = str(tmp_path / "seq.tif")
    out = oiio.ImageOutput.create(path)
    spec = oiio.ImageSpec(16, 12, 1, oiio.UINT16)
    assert out.open(path, spec)
    for k, frame in enumerate(counts):
        if k:
            assert out.open(path, spec, "AppendSubimage"), out.geterror()
        assert out.write_image(frame[:, :, None])
    out.close()
    r = open_sequence(path)
    assert r.shape == (5, 12, 16) and r.dtype == np.uint16
    np.testing.assert_array_equal(r.read_counts(0, 5), counts)


def test_png_glob_and_directory(tmp_path, counts):
    import OpenImageIO as oiio

    for k, frame in enumerate(counts):
        write_oiio(str(tmp_path / f"f_{k:03d}.png"), frame, oiio.UINT16)
    for source in (str(tmp_path / "f_*.png"), str(tmp_path)):
        r = open_sequence(source)
        assert r.dtype == np.uint16 and r.shape == (5, 12, 16)
        np.testing.assert_array_equal(r.read_counts(0, 5), counts)


def test_exr_printf_pattern(tmp_path, rng):
    frames = rng.random((3, 8, 9)).astype(np.float32)
    for k, frame in enumerate(frames):
        write_exr(str(tmp_path / f"img{k:04d}.exr"), frame, pixel_type="float")
    r = open_sequence(str(tmp_path / "img%04d.exr"), full_scale=1.0)
    assert r.shape == (3, 8, 9) and r.full_scale == 1.0
    np.testing.assert_array_equal(read_all(r), frames)


def test_streaming_reader_holds_one_chunk(tmp_path):
    """A 1000-frame 256x256 uint16 file (131 MB) read in chunks of 8 frames:
    the reader allocates at most one chunk at a time."""
    path = tmp_path / "big.npy"
    big = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint16, shape=(1000, 256, 256))
    big[::97] = 7
    big.flush()
    del big
    r = open_sequence(str(path))
    chunk_bytes = 8 * 256 * 256 * 4
    tracemalloc.start()
    try:
        total = 0.0
        for _, frames in r.chunks(8):
            assert frames.shape[0] <= 8
            total += float(frames.sum(dtype=np.float64))
            del frames
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 2.5 * chunk_bytes, f"peak {peak} bytes for chunks of {chunk_bytes}"
    assert total == pytest.approx(11 * 256 * 256 * 7 / 65535)


def test_missing_file():
    with pytest.raises(InputError, match="no such file"):
        open_sequence("does/not/exist.npy")


def test_raw_size_not_a_multiple_of_the_frame(tmp_path):
    path = tmp_path / "bad.raw"
    path.write_bytes(b"\0" * (2 * 6 * 7 * 3 + 5))
    with pytest.raises(InputError, match="not a 0-byte header plus whole frames"):
        open_sequence(str(path), shape=(6, 7), dtype="u2")


def test_raw_needs_a_shape(tmp_path):
    path = tmp_path / "x.raw"
    path.write_bytes(b"\0" * 84)
    with pytest.raises(InputError, match="--shape"):
        open_sequence(str(path))


def test_mismatched_frame_shapes(tmp_path):
    import OpenImageIO as oiio

    write_oiio(str(tmp_path / "a0.png"), np.zeros((8, 8), np.uint16), oiio.UINT16)
    write_oiio(str(tmp_path / "a1.png"), np.zeros((8, 9), np.uint16), oiio.UINT16)
    with pytest.raises(InputError, match="mismatched frame shapes"):
        open_sequence(str(tmp_path / "a*.png"))


def test_nan_in_float_input_is_an_error(tmp_path):
    frames = np.ones((3, 4, 5), np.float32)
    frames[2, 1, 3] = np.nan
    path = tmp_path / "nan.npy"
    np.save(path, frames)
    r = open_sequence(str(path))
    with pytest.raises(InputError, match="frame 2 has a non-finite value.*row 1, column 3"):
        r.validate()
    with pytest.raises(InputError, match="non-finite"):
        r.read(0, 3)


@pytest.mark.parametrize("make", ["npy", "glob", "raw"])
def test_empty_input(tmp_path, make):
    if make == "npy":
        path = tmp_path / "empty.npy"
        np.save(path, np.zeros((0, 4, 4), np.uint16))
        kw = {}
    elif make == "glob":
        path = tmp_path / "none_*.png"
        kw = {}
    else:
        path = tmp_path / "empty.raw"
        path.write_bytes(b"")
        kw = {"shape": (4, 4)}
    with pytest.raises(InputError, match="empty input"):
        open_sequence(str(path), **kw)


def test_unknown_format_and_bad_dtype(tmp_path):
    path = tmp_path / "x.avi"
    path.write_bytes(b"RIFF")
    with pytest.raises(InputError, match="unknown format"):
        open_sequence(str(path))
    raw = tmp_path / "x.raw"
    raw.write_bytes(b"\0" * 16)
    with pytest.raises(InputError, match="raw dtype"):
        open_sequence(str(raw), shape=(2, 2), dtype="i8")


def test_wrong_npy_rank(tmp_path):
    path = tmp_path / "two_d.npy"
    np.save(path, np.zeros((4, 4)))
    with pytest.raises(InputError, match=r"\(T, H, W\)"):
        open_sequence(str(path))


def test_a_file_that_is_not_npy_is_named_as_such(tmp_path):
    path = tmp_path / "seq.npy"
    path.write_bytes(b"garbage")  # np.load would fall back to pickle and talk about allow_pickle
    with pytest.raises(InputError, match=r"seq\.npy: not a \.npy file \(it does not start with the NPY header; "
                                         r"7 bytes\)"):
        open_sequence(str(path))
    np.save(path, np.zeros((2, 3, 4), np.uint16))
    assert open_sequence(str(path)).num_frames == 2


@pytest.mark.parametrize("kind", ["lepton counts", "kelvin"])
def test_raw_in_the_other_byte_order_is_an_error(tmp_path, kind):
    """A big-endian file read with the default order (``u2``/``f4``: little-endian)
    is refused with the --dtype to give; the right or an explicit order reads."""
    if kind == "kelvin":
        rng = np.random.default_rng(3)
        frames = (300.0 + np.cumsum(rng.normal(0, 0.05, (3, 24, 32)), axis=2)).astype(np.float32)
        code = "f4"
    else:
        frames = np.load(shared_data("lepton_static_160x120.npy"))[:3].astype(np.uint16)
        code = "u2"
    shape = frames.shape[1:]
    big, little = tmp_path / "big.raw", tmp_path / "little.raw"
    frames.astype(">" + code).tofile(big)
    frames.astype("<" + code).tofile(little)
    with pytest.raises(InputError, match=rf"big\.raw: the samples look byte-swapped: .*give --dtype '>{code[0]}"):
        open_sequence(str(big), shape=shape, dtype=code)
    for path, dtype in ((big, ">" + code), (little, code), (little, "<" + code)):
        np.testing.assert_array_equal(open_sequence(str(path), shape=shape, dtype=dtype).read_counts(0, 3), frames)
    # an explicit order is read as told, even where it looks wrong
    assert open_sequence(str(big), shape=shape, dtype="<" + code).shape == frames.shape
