"""Every failure is one line on stderr with an exit status, before anything is
written where it can be: the CLI through a subprocess, the driver in-process."""

import contextlib
import errno
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import warp as wp

from nuc_warp import InputError, cli
from nuc_warp import exr as exr_module
from nuc_warp.correct import correct_sequences, probe_output_folder, resolve_device
from nuc_warp.exr import read_exr
from nuc_warp.io import ArrayReader

from test_cli import run_cli

NO_GPU = wp.get_cuda_device_count() == 0
BAD_NAME = os.fsdecode(b"bad\xff")  # not UTF-8: a surrogate escape in Python


def write_tiff(path, image, compression="none"):
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(path)
    spec = oiio.ImageSpec(image.shape[1], image.shape[0], 1, oiio.UINT16)
    spec.attribute("compression", compression)
    assert out.open(path, spec), out.geterror()
    assert out.write_image(image[:, :, None]), out.geterror()
    out.close()


def one_error_line(result, status=2):
    lines = result.stderr.splitlines()
    assert result.returncode == status, result.stderr
    assert len(lines) == 1 and lines[0].startswith("nuc-warp: error:"), result.stderr
    return lines[0]


@contextlib.contextmanager
def tmpfs(path, options):
    """A tmpfs mounted at ``path`` (root only); skips the test elsewhere."""
    path.mkdir()
    try:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True)
    except OSError:
        done = None
    if done is None or done.returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=True)


@pytest.fixture
def inputs(tmp_path):
    np.save(tmp_path / "in.npy", np.random.default_rng(0).integers(0, 4000, (6, 8, 8), dtype=np.uint16))
    (tmp_path / "in.raw").write_bytes(b"\0" * 128)
    (tmp_path / "afile").write_text("not a folder")
    (tmp_path / "imgs").mkdir()
    write_tiff(str(tmp_path / "imgs" / "a.tif"), np.zeros((8, 8), np.uint16))
    shutil.copy(tmp_path / "imgs" / "a.tif", tmp_path / "imgs" / (BAD_NAME + ".tif"))  # OIIO cannot write it
    return tmp_path


def tree(root):
    """Every file and folder below ``root``."""
    return sorted(os.path.relpath(os.path.join(d, name), root) for d, dirs, files in os.walk(root)
                  for name in dirs + files)


@pytest.mark.parametrize("args,message", [
    (["in.npy", "-o", "afile"], "output folder afile is a file, not a folder"),
    (["in.npy", "-o", "afile/sub"], "output folder afile/sub is below afile, a file"),
    (["in.npy", "-o", "o", "--device", "nonsense"], "unknown device 'nonsense': expected cpu, cuda or cuda:N"),
    (["in.npy", "-o", "o", "--device", "cuda:99"], "cuda:99"),
    (["in.raw", "-o", "o", "--shape", "0", "8"], "frame shape must be at least 1x1 (--shape H W), got 0x8"),
    (["in.npy", "-o", "o", "--window", "0"], "LMS window must be an odd size >= 3, got 0"),
    (["in.npy", "-o", "o", "--window", "1", "--method", "rls"], "a window of 1 filters nothing"),
    (["in.npy", "-o", "o", "--window", "0", "--method", "rls"], "RLS window must be an odd size >= 3"),
    (["in.npy", "-o", BAD_NAME], "output folder name bad\\xff is not valid UTF-8"),
    (["imgs", "-o", "o"], "file name imgs/bad\\xff.tif is not valid UTF-8"),
])
def test_errors_are_one_line_exit_2_and_write_nothing(inputs, args, message):
    before = tree(inputs)
    line = one_error_line(run_cli("correct", "--quiet", "--device", "cpu", *args, cwd=inputs))
    assert message in line
    assert tree(inputs) == before  # no output folder, no probe file left


@pytest.mark.skipif(not NO_GPU, reason="a CUDA device is present")
def test_cuda_without_a_gpu_is_one_line(inputs):
    line = one_error_line(run_cli("correct", "in.npy", "-o", "o", "--device", "cuda:0", cwd=inputs))
    assert "device cuda:0: no CUDA device is present" in line and "--device cpu" in line
    assert not (inputs / "o").exists()
    for name in ("cuda", "cuda:0", "CUDA:1"):
        with pytest.raises(InputError, match=f"device {name.lower()}: no CUDA device is present"):
            resolve_device(name)


def test_zero_is_not_a_missing_option(tmp_path):
    from nuc_warp.simulate import simulate_sequence

    assert simulate_sequence(6, 4, 4, block_length=2).block_length == 2
    for bad in (0, -3):
        with pytest.raises(InputError, match=f"block length must be >= 1 frame, got {bad}"):
            simulate_sequence(6, 4, 4, block_length=bad)
    from nuc_warp.rls import filter_taps

    with pytest.raises(InputError, match="sigma must be > 0, got 0.0"):
        filter_taps(5, "gaussian", 0.0)
    args = cli.build_parser().parse_args(["correct", "--window", "0"])
    assert cli.method_parameters(args)["window"] == 0
    args = cli.build_parser().parse_args(["correct", "--method", "rls"])
    assert cli.method_parameters(args)["window"] == 5


def test_resolve_device():
    assert resolve_device("cpu").is_cpu and resolve_device(" CPU ").is_cpu
    for bad in ("gpu", "cuda:x", "cuda0", ""):
        with pytest.raises(InputError, match="unknown device"):
            resolve_device(bad)
    count = wp.get_cuda_device_count()
    with pytest.raises(InputError, match=f"cuda:{count}"):
        resolve_device(f"cuda:{count}")
    if count:
        assert resolve_device("cuda:0").is_cuda


def test_read_only_output_folder_on_a_read_only_mount(inputs):
    with tmpfs(inputs / "ro", "ro,size=64k"):
        line = one_error_line(run_cli("correct", "in.npy", "--quiet", "--device", "cpu", "-o", "ro/new", cwd=inputs))
        assert "output folder ro/new is not writable: Read-only file system" in line
        assert os.listdir(inputs / "ro") == []


def test_unwritable_output_folder_is_refused_before_the_run(tmp_path, monkeypatch):
    """As root, permissions do not stop writes: the probe's failure is injected."""
    import nuc_warp.correct as correct_module

    def refuse(path, *args, **kw):
        raise PermissionError(13, "Permission denied", path)

    monkeypatch.setattr(correct_module, "open", refuse, raising=False)
    reader = ArrayReader(np.zeros((3, 8, 8), np.uint16), name="z")
    with pytest.raises(InputError, match="output folder .*out/a is not writable: Permission denied"):
        correct_sequences([reader], str(tmp_path / "out" / "a"), device="cpu")
    assert os.listdir(tmp_path) == []  # the folders the probe made are gone again
    monkeypatch.undo()
    probe_output_folder(str(tmp_path / "fine" / "sub"))  # a writable folder passes and leaves nothing either
    assert os.listdir(tmp_path) == []


def test_disk_full_on_a_small_tmpfs(tmp_path):
    frames = np.random.default_rng(1).integers(0, 60000, (60, 64, 64), dtype=np.uint16)  # ~8 kB per EXR
    np.save(tmp_path / "in.npy", frames)
    with tmpfs(tmp_path / "small", "size=200k"):
        line = one_error_line(run_cli("correct", "in.npy", "--quiet", "--device", "cpu", "-o", "small/out",
                                      cwd=tmp_path))
        assert "no space left on device" in line and "cannot write frame " in line
        index = int(line.split("cannot write frame ")[1].split(":")[0])
        assert f"frame_{index:06d}.exr" in line and 0 < index < 60
        assert "the same command with --resume continues it" in line
        names = os.listdir(tmp_path / "small" / "out")
        assert not [n for n in names if "partial" in n]
        for n in (n for n in names if n.endswith(".exr")):  # every frame left is complete
            pixels, attrs = read_exr(str(tmp_path / "small" / "out" / n))
            assert pixels.shape == (64, 64, 1) and n == f"frame_{attrs['nucwarp:frame']:06d}.exr"


def test_disk_full_is_named_when_injected(tmp_path, monkeypatch):
    class Full:
        f_bavail, f_frsize = 0, 4096

    real_write = exr_module.write_exr

    def write(path, image, **kw):
        if path.endswith("frame_000003.exr"):
            monkeypatch.setattr(exr_module.os, "statvfs", lambda p: Full)
            raise exr_module._write_error(path, os.path.dirname(path), "Failed OpenEXR write")
        return real_write(path, image, **kw)

    monkeypatch.setattr(exr_module, "write_exr", write)
    reader = ArrayReader(np.zeros((8, 8, 8), np.uint16), name="z")
    with pytest.raises(OSError, match="cannot write frame 3: no space left on device") as info:
        correct_sequences([reader], str(tmp_path / "o"), device="cpu", chunk_frames=4, writer_threads=1)
    assert info.value.filename.endswith("frame_000003.exr")
    assert cli._os_error_text(info.value) == f"{info.value.filename}: {info.value.strerror}"


def test_corrupt_file_mid_sequence_names_file_frame_and_reason(tmp_path):
    (tmp_path / "seq").mkdir()
    for k in range(12):
        write_tiff(str(tmp_path / "seq" / f"f{k}.tif"), np.full((16, 16), 100 + k, np.uint16))
    damaged = tmp_path / "seq" / "f10.tif"  # natural order: frame 10
    damaged.write_bytes(damaged.read_bytes()[:300])
    line = one_error_line(run_cli("correct", "seq", "--quiet", "--device", "cpu", "--chunk", "4", "-o", "out",
                                  cwd=tmp_path))
    assert "seq/f10.tif: cannot read frame 10: " in line and "TIFFRead" in line and "(truncated or corrupt" in line


def test_statistical_method_warns_when_shorter_than_one_block(tmp_path, caplog):
    reader = ArrayReader(np.random.default_rng(2).integers(0, 999, (10, 8, 8), np.uint16), name="short")
    for causal, warned in ((True, True), (False, False)):
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            correct_sequences([reader], str(tmp_path / str(causal)), method="statistical", device="cpu",
                              method_params={"block": 16, "causal": causal})
        messages = [r.getMessage() for r in caplog.records]
        assert any("10 frames, not more than one block (--block 16)" in m and "uncorrected" in m
                   for m in messages) == warned, messages


def test_unexpected_errors_end_as_one_line(monkeypatch, capsys):
    def broken(args):
        raise RuntimeError("a bug")

    def vanished(args):
        raise FileNotFoundError(2, "No such file or directory", "in/gone.tif")

    for runner, status, text in ((broken, 1, "internal error: RuntimeError: a bug (pass --debug"),
                                 (vanished, 2, "in/gone.tif: No such file or directory")):
        monkeypatch.setitem(cli.__dict__, "_run_simulate", runner)
        assert cli.main(["simulate", "x.npy"]) == status
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and err[0].startswith(f"nuc-warp: error: {text}"), err
    monkeypatch.setitem(cli.__dict__, "_run_simulate", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(["simulate", "x.npy", "--debug"])


@pytest.mark.parametrize("sig,status,word", [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")])
def test_signal_stops_the_run_cleanly(tmp_path, sig, status, word):
    np.save(tmp_path / "long.npy", np.random.default_rng(3).integers(0, 4000, (20000, 16, 16), dtype=np.uint16))
    # a shell's background job inherits SIGINT ignored, and Python then keeps it ignored: give the run the
    # default disposition a terminal's foreground job has, so the test does not depend on how pytest was started
    proc = subprocess.Popen([sys.executable, "-m", "nuc_warp", "correct", "long.npy", "--quiet", "--device", "cpu",
                             "-o", "out"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not (tmp_path / "out" / "frame_000040.exr").exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == status, stderr
    lines = stderr.splitlines()
    assert len(lines) == 1 and word in lines[0] and "complete files" in lines[0], stderr
    assert "--resume continues it" in lines[0]
    names = os.listdir(tmp_path / "out")
    # no temporary file left behind (a checkpoint may be there: it is what --resume reads)
    assert not [n for n in names if n.startswith(".") and not n.startswith(".nuc-warp-checkpoint-")]
    frames = sorted(n for n in names if n.startswith("frame_"))
    assert 40 <= len(frames) < 20000 and "parameters.exr" not in names
    with open(tmp_path / "out" / "run.json") as f:
        assert json.load(f)["status"] == "incomplete"
    for n in frames[-4:]:  # the last frames written are complete
        assert read_exr(str(tmp_path / "out" / n))[0].shape == (16, 16, 1)


@pytest.mark.parametrize("args,message", [
    (["--method", "rls", "--lr", "0.1"], "--lr applies to --method lms only, not to --method rls"),
    (["--method", "rls", "--gate", "20"], "--gate applies to --method lms only"),
    (["--method", "lms", "--block", "20"], "--block applies to --method statistical or kalman only, not to --method lms"),
    (["--method", "lms", "--forgetting", "0.99"], "--forgetting applies to --method rls only"),
    (["--method", "statistical", "--window", "5"], "--window applies to --method lms or rls only"),
    (["--method", "statistical", "--constraint", "none"], "--constraint applies to --method lms or rls only"),
    (["--adaptive-scale", "30"], "--adaptive-scale sets the scale of --adaptive, which is not given"),
    (["--method", "rls", "--sigma", "2"], "--sigma is the Gaussian filter's width, but the filter is box"),
    (["--method", "statistical", "--noise-var", "1e-6", "--noise-var-from", "in.npy"],
     "give --noise-var or --noise-var-from, not both"),
    (["--gate", "-1"], "--gate must be >= 0 input counts (0: off), got -1"),  # the user's units, not normalised
    (["--adaptive", "--adaptive-scale", "-3"], "--adaptive-scale must be a positive number of input counts, got -3"),
])
def test_options_the_method_would_ignore_or_in_the_wrong_range_are_refused(inputs, args, message):
    before = tree(inputs)
    line = one_error_line(run_cli("correct", "in.npy", "--quiet", "--device", "cpu", "-o", "o", *args, cwd=inputs))
    assert message in line
    assert tree(inputs) == before


def test_method_options_given_to_their_method_are_accepted():
    parse = cli.build_parser().parse_args
    for argv in (["--method", "rls", "--window", "7", "--constraint", "none", "--forgetting", "0.99"],
                 ["--method", "lms", "--lr", "0.1", "--gate", "20", "--window", "5"],
                 ["--method", "statistical", "--block", "20", "--noncausal", "--tmin", "0.1", "--tmax", "0.5"],
                 ["--method", "rls", "--filter", "gaussian", "--sigma", "2"],
                 ["--method", "lms", "--adaptive", "--adaptive-scale", "30"],
                 ["--method", "statistical", "--noise-var-from", "flat.npy"],
                 ["--method", "rls", "--lr", "0.05"]):  # a default value is not a given option
        cli.check_method_options(parse(["correct", *argv]))


def test_a_failed_atomic_write_names_its_file(tmp_path):
    from nuc_warp.manifest import write_atomic

    def full(f):  # what a write on a full disk raises: an errno, no file name
        raise OSError(errno.ENOSPC, "No space left on device")

    path = str(tmp_path / ".nuc-warp-checkpoint-0.npz")
    with pytest.raises(OSError) as info:
        write_atomic(path, full)
    assert info.value.errno == errno.ENOSPC and info.value.filename == path
    assert cli._os_error_text(info.value) == f"{path}: No space left on device"
    assert os.listdir(tmp_path) == []  # the temporary is removed
