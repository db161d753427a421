"""File sets as the user means them, and nothing destroyed: natural order,
printf patterns, nuc-warp outputs as input, the real-path guard, stale
temporary files, read errors that name the file and frame."""

import os

import numpy as np
import pytest

from nuc_warp import InputError, open_sequence
from nuc_warp.correct import correct_sequences
from nuc_warp.exr import read_exr, write_exr
from nuc_warp.io import ArrayReader, natural_key
from nuc_warp.manifest import remove_stale_temporaries

from test_errors import BAD_NAME, write_tiff


def write_frames(folder, names, shape=(6, 7)):
    """One float EXR per name, frame k filled with k + 1: the order read back
    is visible in the values."""
    folder.mkdir(exist_ok=True)
    for k, name in enumerate(names):
        write_exr(str(folder / name), np.full(shape, k + 1, np.float32), pixel_type="float")


def frame_values(reader):
    return [float(v) for v in reader.read_counts(0, reader.num_frames)[:, 0, 0]]  # input units


def test_natural_order_for_globs_and_directories(tmp_path):
    names = [f"f{k}.exr" for k in (1, 2, 3, 9, 10, 11, 100)]
    write_frames(tmp_path / "seq", names)
    for source in (tmp_path / "seq", tmp_path / "seq" / "f*.exr"):
        r = open_sequence(str(source))
        assert [os.path.basename(f) for f in r.files] == names
        assert frame_values(r) == [1, 2, 3, 4, 5, 6, 7]  # lexical order would read f10 second
    assert sorted(["a10b2", "a2b10", "a2b9"], key=natural_key) == ["a2b9", "a2b10", "a10b2"]


@pytest.mark.parametrize("pattern,first", [("f%05d.exr", 100), ("f%d.exr", 7), ("f%03d.exr", 0)])
def test_printf_pattern_from_any_start_index(tmp_path, pattern, first):
    names = [pattern % k for k in range(first, first + 4)]
    write_frames(tmp_path, names + ["other.exr", pattern.replace("%", "x%") % first])
    r = open_sequence(str(tmp_path / pattern))
    assert [os.path.basename(f) for f in r.files] == names and frame_values(r) == [1, 2, 3, 4]


def test_printf_pattern_with_a_gap_names_the_first_missing_index(tmp_path):
    write_frames(tmp_path, [f"f{k:05d}.exr" for k in (100, 101, 102, 104, 105, 107)])
    with pytest.raises(InputError, match=r"index 103 is missing \(f00103.exr\).*100..102 then 104..107"):
        open_sequence(str(tmp_path / "f%05d.exr"))


def test_printf_pattern_needs_the_exact_padding(tmp_path):
    write_frames(tmp_path, ["f0001.exr", "f1.exr", "f0002.exr"])
    r = open_sequence(str(tmp_path / "f%04d.exr"))
    assert [os.path.basename(f) for f in r.files] == ["f0001.exr", "f0002.exr"]
    with pytest.raises(InputError, match="empty input"):
        open_sequence(str(tmp_path / "g%04d.exr"))


def test_an_output_folder_of_nuc_warp_reads_back_as_its_frames_only(tmp_path):
    reader = ArrayReader(np.random.default_rng(4).integers(0, 999, (5, 6, 8), np.uint16), name="s")
    out = tmp_path / "out"
    correct_sequences([reader], str(out), device="cpu")
    write_exr(str(out / "map.exr"), np.ones((6, 8, 2), np.float32), channels=("a", "b"),
              attributes={"nucwarp:method": "lms"})  # another nuc-warp output that is not a frame
    (out / ".frame_000009.exr.1.partial.exr").write_bytes(b"left by a killed run")
    for source in (out, out / "*.exr"):
        r = open_sequence(str(source))
        assert r.shape == (5, 6, 8)
        assert [os.path.basename(f) for f in r.files] == [f"frame_{k:06d}.exr" for k in range(5)]
    # read as input, then corrected again: 5 frames in, not 7
    summary = correct_sequences([open_sequence(str(out))], str(tmp_path / "again"), device="cpu")
    assert summary.frames_in == 5
    assert sorted(os.listdir(tmp_path / "again")) == [f"frame_{k:06d}.exr" for k in range(5)] + ["parameters.exr",
                                                                                                "run.json"]


def test_a_symlink_to_the_input_folder_is_the_input_folder(tmp_path):
    write_frames(tmp_path / "in", [f"frame_{k:06d}.exr" for k in range(4)])  # names an output would take
    before = {f: (tmp_path / "in" / f).read_bytes() for f in os.listdir(tmp_path / "in")}
    (tmp_path / "link").symlink_to("in")
    for out in ("link", "link/.", "in/../link"):
        with pytest.raises(InputError, match="is the folder of input"):
            correct_sequences([open_sequence(str(tmp_path / "in"))], str(tmp_path / out), device="cpu",
                              overwrite=True)
    assert {f: (tmp_path / "in" / f).read_bytes() for f in os.listdir(tmp_path / "in")} == before


@pytest.mark.parametrize("kind", ["symlink", "hardlink"])
def test_an_output_frame_that_is_an_input_file_is_refused(tmp_path, kind):
    write_frames(tmp_path / "in", ["a.exr", "b.exr", "c.exr"])
    before = (tmp_path / "in" / "b.exr").read_bytes()
    (tmp_path / "out").mkdir()
    target = tmp_path / "out" / "frame_000001.exr"
    if kind == "symlink":
        target.symlink_to(tmp_path / "in" / "b.exr")
    else:
        os.link(tmp_path / "in" / "b.exr", target)
    with pytest.raises(InputError, match=r"frame_000001.exr would overwrite input file .*b.exr"):
        correct_sequences([open_sequence(str(tmp_path / "in"))], str(tmp_path / "out"), device="cpu",
                          overwrite=True)
    assert (tmp_path / "in" / "b.exr").read_bytes() == before
    assert sorted(os.listdir(tmp_path / "out")) == ["frame_000001.exr"]


def test_stale_temporary_files_are_removed_at_the_next_run(tmp_path, dead_pid):
    out = tmp_path / "out"
    out.mkdir()
    stale = [f".frame_000003.exr.{dead_pid}.partial.exr", ".frame_000007.partial.exr",
             f".parameters.exr.{dead_pid}.partial.exr"]
    live = f".frame_000001.exr.{os.getppid()}.partial.exr"  # a run still in progress keeps its file
    kept = ["notes.txt", ".hidden"]
    for name in stale + [live] + kept:
        (out / name).write_bytes(b"x")
    reader = ArrayReader(np.zeros((4, 6, 8), np.uint16), name="s")
    correct_sequences([reader], str(out), device="cpu")
    names = set(os.listdir(out))
    assert not names & set(stale) and {live, *kept} <= names
    assert len([n for n in names if n.startswith("frame_")]) == 4
    assert remove_stale_temporaries(str(out)) == []


def test_read_errors_name_the_file_the_frame_and_a_reason(tmp_path):
    import OpenImageIO as oiio

    frames = np.random.default_rng(5).integers(0, 4000, (12, 16, 16), dtype=np.uint16)
    path = str(tmp_path / "multi.tif")
    out = oiio.ImageOutput.create(path)
    spec = oiio.ImageSpec(16, 16, 1, oiio.UINT16)
    spec.attribute("compression", "zip")
    for k, frame in enumerate(frames):
        assert out.open(path, spec, "AppendSubimage" if k else "Create"), out.geterror()
        assert out.write_image(frame[:, :, None])
    out.close()
    np.testing.assert_array_equal(open_sequence(path).read_counts(0, 12), frames)
    data = open(path, "rb").read()
    open(path, "wb").write(data[: int(len(data) * 0.7)])  # the last pages are cut: the file still opens
    with pytest.raises(InputError, match=r"multi.tif: cannot read frame (\d+) \(page \1\): TIFF.*\(truncated"):
        open_sequence(path)  # refused at once, before any output, not at frame 8

    (tmp_path / "seq").mkdir()
    for k in range(12):
        write_tiff(str(tmp_path / "seq" / f"f{k:02d}.tif"), frames[k])
    damaged = tmp_path / "seq" / "f09.tif"
    damaged.write_bytes(damaged.read_bytes()[:200])
    r = open_sequence(str(tmp_path / "seq"))
    with pytest.raises(InputError, match=r"seq/f09.tif: cannot read frame 9: TIFF.*\(truncated or corrupt"):
        for _ in r.chunks(4):
            pass


def test_non_utf8_names(tmp_path):
    frames = np.random.default_rng(6).integers(0, 999, (3, 6, 8), np.uint16)
    np.save(os.path.join(tmp_path, BAD_NAME + ".npy"), frames)  # numpy reads it: the run goes ahead
    summary = correct_sequences([open_sequence(os.path.join(tmp_path, BAD_NAME + ".npy"))], str(tmp_path / "o"),
                                device="cpu")
    assert summary.frames_written == 3
    assert read_exr(str(tmp_path / "o" / "frame_000000.exr"))[1]["nucwarp:source"].endswith("bad\\xff.npy")
    write_frames(tmp_path / "imgs", ["a.exr"])
    os.rename(tmp_path / "imgs" / "a.exr", os.path.join(tmp_path, "imgs", BAD_NAME + ".exr"))
    for source in (tmp_path / "imgs", tmp_path / "imgs" / "*.exr"):
        with pytest.raises(InputError, match=r"bad\\xff.exr is not valid UTF-8"):
            open_sequence(str(source))
    with pytest.raises(InputError, match=r"output folder name .*bad\\xff is not valid UTF-8"):
        correct_sequences([ArrayReader(frames, name="z")], os.path.join(tmp_path, BAD_NAME), device="cpu")
    assert not os.path.exists(os.path.join(tmp_path, BAD_NAME))


def test_raw_shape_must_be_positive(tmp_path):
    (tmp_path / "x.raw").write_bytes(b"\0" * 64)
    for shape in ((0, 8), (8, -1)):
        with pytest.raises(InputError, match="frame shape must be at least 1x1"):
            open_sequence(str(tmp_path / "x.raw"), shape=shape)


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="zombies are told apart through /proc")
def test_a_killed_writer_not_yet_reaped_leaves_stale_files(tmp_path):
    """A writer killed a moment ago (a Dask worker: its nanny reaps it later)
    is a zombie that still answers kill(pid, 0): its temporaries are stale."""
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-c", ""])
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # exited, not reaped
            with open(f"/proc/{proc.pid}/stat", "rb") as f:
                if f.read().rsplit(b")", 1)[1].split()[0] == b"Z":
                    break
            time.sleep(0.01)
        os.kill(proc.pid, 0)  # still there
        name = f".frame_000003.exr.{proc.pid}.partial.exr"
        (tmp_path / name).write_bytes(b"x")
        assert remove_stale_temporaries(str(tmp_path)) == [str(tmp_path / name)]
    finally:
        proc.wait()
