"""run.json, checkpoints and --resume: an interrupted run (SIGKILL, disk full)
resumes to the uninterrupted run's output; --overwrite removes only the
earlier run's own frames."""

import errno
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from nuc_warp import InputError, __version__
from nuc_warp.cli import main
from nuc_warp.correct import correct_sequences
from nuc_warp.io import open_sequence
from nuc_warp.exr import write_exr
from nuc_warp.manifest import checkpoint_name, remove_stale_temporaries, write_atomic
from nuc_warp.simulate import simulate_sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
METHODS = {
    "lms": ("lms", {"step": 0.1}, ["--lr", "0.1"]),
    "gated": ("lms", {"step": 0.1, "gate": 20 / 16383, "adaptive": True}, ["--lr", "0.1", "--gate", "20", "--adaptive"]),
    "rls": ("rls", {}, []),
    "statistical": ("statistical", {"block": 16}, ["--block", "16"]),
    "noncausal": ("statistical", {"block": 16, "causal": False}, ["--block", "16", "--noncausal"]),
    "kalman": ("kalman", {"block": 16, "phi": [0.9, -0.3, 0.1, 0.8], "q": [1e-4, 0.0, 1e-4], "mean": [1.0, 0.0]},
               ["--block", "16", "--phi", "0.9", "-0.3", "0.1", "0.8", "--q", "1e-4", "0", "1e-4", "--mean", "1", "0"]),
    "kalman-self": ("kalman", {"block": 12, "model_from": "self"}, ["--block", "12"]),
    "kalman-adaptive": ("kalman", {"block": 12, "model_from": "adaptive", "adapt_every": 3},
                        ["--block", "12", "--model-from", "adaptive", "--adapt-every", "3"]),
}


def write_sequence(path, frames, seed=0, shape=(12, 16)):
    sim = simulate_sequence(frames, *shape, seed=seed)
    np.save(path, sim.frames)
    return str(path)


def frames_of(folder):
    return sorted(n for n in os.listdir(folder) if n.startswith("frame_") and n.endswith(".exr"))


def pixels(path):
    from nuc_warp.exr import read_exr

    return read_exr(str(path))[0]


def assert_same_outputs(folder, reference, device="cpu"):
    """Every frame and parameters.exr of ``folder`` equal ``reference``'s (bit
    for bit on the CPU; within float tolerance on CUDA)."""
    names = frames_of(reference)
    assert frames_of(folder) == names
    for name in names + ["parameters.exr"]:
        got, want = pixels(os.path.join(folder, name)), pixels(os.path.join(reference, name))
        if device == "cpu":
            np.testing.assert_array_equal(got, want, err_msg=name)
        else:
            np.testing.assert_allclose(got, want, rtol=2e-3, atol=1e-3, err_msg=name)


def manifest(folder):
    with open(os.path.join(folder, "run.json")) as f:
        return json.load(f)


def fail_writes_at(monkeypatch, frame, error=None):
    """Make the frame writer fail at ``frame`` (as a full disk does)."""
    import nuc_warp.exr as exr

    real = exr.write_exr

    def failing(path, image, **kw):
        if path.endswith(f"frame_{frame:06d}.exr"):
            raise error or OSError(errno.ENOSPC, "No space left on device", path)
        return real(path, image, **kw)

    monkeypatch.setattr(exr, "write_exr", failing)


# a CLI run whose frame writes take 10 ms each, so that it can be killed part-way
# (KILLED_FRAMES frames on 2 writer threads: ~1.2 s; killed once a checkpoint is at frame >= 48)
KILLED_FRAMES = 240
SLOW_CLI = """
import sys, time
import nuc_warp.exr as exr
real = exr.write_exr
def slow(*a, **k):
    time.sleep(0.01)
    return real(*a, **k)
exr.write_exr = slow
from nuc_warp.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("case", ["lms", "gated", "rls", "statistical", "noncausal", "lms-batch", "kalman-adaptive"])
def test_sigkill_then_resume_equals_an_uninterrupted_run(tmp_path, case):
    method, params, options = METHODS[case if case in METHODS else case.split("-")[0]]
    inputs = [write_sequence(tmp_path / "a.npy", KILLED_FRAMES, seed=1)]
    if case.endswith("batch"):
        inputs.append(write_sequence(tmp_path / "b.npy", KILLED_FRAMES, seed=2))
    common = ["--method", method, *options, "--bits", "14", "--device", "cpu", "--chunk", "4", "--quiet"]
    out = tmp_path / "out"
    folders = [str(out)] if len(inputs) == 1 else [str(out / "a"), str(out / "b")]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")]))}
    proc = subprocess.Popen([sys.executable, "-c", SLOW_CLI, "correct", *inputs, "-o", str(out),
                             "--checkpoint-seconds", "0", "--writer-threads", "2", *common],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                ckpt = manifest(folders[-1])["checkpoint"]
            except (OSError, ValueError):
                ckpt = None
            if ckpt and ckpt["frame"] >= 48:
                break
            time.sleep(0.01)
        assert proc.poll() is None, f"the run ended before it was killed: {proc.stderr.read().decode()}"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    for folder in folders:
        m = manifest(folder)
        assert m["status"] == "incomplete" and m["checkpoint"]["frame"] >= 48
        assert m["frames_written"] >= m["checkpoint"]["frame"]
        assert len(frames_of(folder)) < KILLED_FRAMES
    assert os.path.exists(out / checkpoint_name(0))

    assert main(["correct", *inputs, "-o", str(out), "--resume", *common]) == 0
    reference = tmp_path / "ref"
    readers = [open_sequence(p, bits=14) for p in inputs]
    correct_sequences(readers, str(reference), method=method, device="cpu", method_params=params, chunk_frames=4)
    refs = [str(reference)] if len(inputs) == 1 else [str(reference / "a"), str(reference / "b")]
    for folder, ref in zip(folders, refs):
        assert_same_outputs(folder, ref)
        m = manifest(folder)
        assert m["status"] == "complete" and m["frames_written"] == KILLED_FRAMES and m["checkpoint"] is None
        assert m.get("kalman_model") == manifest(ref).get("kalman_model")  # adaptive: the model at the end
    assert not os.path.exists(out / checkpoint_name(0))


@pytest.mark.parametrize("case", ["lms", "rls", "statistical", "noncausal", "kalman", "kalman-self",
                                  "kalman-adaptive"])
def test_disk_full_leaves_no_hole_after_resume(tmp_path, monkeypatch, device, case):
    method, params, _ = METHODS[case]
    # seed 1: the Kalman self-fit of its 6 blocks has Phi eigenvalues 0.13 +- 0.002j (seed 0's have a real
    # part < 0, a fit of the estimation noise that --model-from self refuses)
    path = write_sequence(tmp_path / "s.npy", 72, seed=1, shape=(8, 16))
    kw = dict(method=method, device=device, method_params=params, chunk_frames=4)
    fail_writes_at(monkeypatch, 37)
    out = tmp_path / "out"
    with pytest.raises(OSError) as info:
        correct_sequences([open_sequence(path, bits=14)], str(out), writer_threads=3, checkpoint_seconds=0, **kw)
    assert info.value.errno == errno.ENOSPC
    m = manifest(out)
    names = frames_of(out)
    assert m["status"] == "incomplete" and "No space left" in m["error"]
    assert "frame_000037.exr" not in names
    # the manifest and the checkpoint claim only the frames present contiguously from 0
    assert m["frames_written"] == 37 and names[:37] == [f"frame_{k:06d}.exr" for k in range(37)]
    checkpoint = m["checkpoint"]["frame"]
    assert 0 < checkpoint <= 37 and (case != "noncausal" or checkpoint % 16 == 0)
    assert f"run incomplete, 37 of 72 frames written (checkpoint at frame {checkpoint}); the same command with " \
           "--resume continues it" in " ".join(info.value.__notes__)

    monkeypatch.undo()  # space freed
    summary = correct_sequences([open_sequence(path, bits=14)], str(out), resume=True, **kw)
    assert summary.frames_written == 72 and f"resumed at frame {checkpoint}" in summary.lines()[0]
    # the rate counts the frames this run corrected, not those before the checkpoint
    assert summary.frames_processed == 72 - checkpoint
    assert f"72 written ({72 - checkpoint} corrected by this run)" in summary.lines()[-1]
    correct_sequences([open_sequence(path, bits=14)], str(tmp_path / "ref"), **kw)
    assert_same_outputs(out, tmp_path / "ref", device)
    assert manifest(out)["status"] == "complete"
    if case == "kalman-adaptive":  # the refits of the resumed run are those of the uninterrupted one
        got, want = manifest(out)["kalman_model"], manifest(tmp_path / "ref")["kalman_model"]
        assert got["refits"] + got["refit_failures"] == 2 and got["blocks"] in (0, 6)
        assert {k: v for k, v in got.items() if k not in ("phi", "q", "mean")} == \
            {k: v for k, v in want.items() if k not in ("phi", "q", "mean")}
        for key in ("phi", "q", "mean"):
            np.testing.assert_allclose(got[key], want[key], rtol=1e-6, atol=1e-12)


def test_resume_without_a_checkpoint_starts_from_frame_0(tmp_path, monkeypatch):
    path = write_sequence(tmp_path / "s.npy", 24)
    fail_writes_at(monkeypatch, 9, KeyboardInterrupt())
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        correct_sequences([open_sequence(path, bits=14)], str(out), device="cpu", chunk_frames=4,
                          checkpoint_seconds=1e9)
    m = manifest(out)
    assert m["status"] == "incomplete" and m["checkpoint"] is None and m["frames_written"] <= 9
    monkeypatch.undo()
    summary = correct_sequences([open_sequence(path, bits=14)], str(out), device="cpu", chunk_frames=4, resume=True)
    assert summary.frames_written == 24 and "resumed" not in summary.lines()[0]
    correct_sequences([open_sequence(path, bits=14)], str(tmp_path / "ref"), device="cpu", chunk_frames=4)
    assert_same_outputs(out, tmp_path / "ref")


def test_manifest_records_the_run(tmp_path):
    path = write_sequence(tmp_path / "s.npy", 10)
    out = tmp_path / "out"
    correct_sequences([open_sequence(path, bits=14)], str(out), method="rls", device="cpu",
                      method_params={"forgetting": 0.99}, chunk_frames=4, pixel_type="float")
    m = manifest(out)
    st = os.stat(path)
    assert m["status"] == "complete" and m["nuc_warp"]["version"] == __version__
    assert m["input"]["files"] == [{"path": os.path.abspath(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}]
    assert m["input"]["shape"] == [10, 12, 16] and m["input"]["dtype"] == "uint16"
    assert m["method"] == "rls" and m["parameters"] == {"forgetting": 0.99, "delta": 1.0, "prior": 4.0, "window": 5,
                                                         "filter": "box", "sigma": None,
                                                         "constraint": "none"}
    assert m["device"] == "cpu" and m["units"] == "counts" and m["full_scale"] == 2.0**14 - 1
    assert m["output"]["pixel_type"] == "float" and m["output"]["compression"] == "zip"
    assert m["frames_in"] == m["frames_written"] == 10 and m["checkpoint"] is None
    assert m["roughness"]["corrected"] > 0
    assert sorted(os.listdir(out)) == [f"frame_{k:06d}.exr" for k in range(10)] + ["parameters.exr", "run.json"]


def test_resume_checks_inputs_and_options(tmp_path):
    path = write_sequence(tmp_path / "s.npy", 12)
    out = str(tmp_path / "out")
    kw = dict(device="cpu", chunk_frames=4, method_params={"step": 0.1})

    def resume(**changes):
        return correct_sequences([open_sequence(path, bits=14)], out, resume=True, **{**kw, **changes})

    with pytest.raises(InputError, match="has no run.json: nothing to resume"):
        resume()
    correct_sequences([open_sequence(path, bits=14)], out, **kw)
    with pytest.raises(InputError, match=r"parameters step \(run.json 0.1, now 0.2\) differ"):
        resume(method_params={"step": 0.2})
    with pytest.raises(InputError, match="method differs"):
        resume(method="rls", method_params={})
    with pytest.raises(InputError, match="chunk_frames differs"):
        resume(chunk_frames=8)
    with pytest.raises(InputError, match="give one of them"):
        resume(overwrite=True)
    summary = resume()  # complete already: nothing is rewritten
    assert "complete already" in summary.lines()[0] and summary.frames_written == 12
    assert summary.frames_processed == 0 and "frames/s" not in summary.lines()[-1]  # no rate of nothing
    before = os.stat(os.path.join(out, "frame_000000.exr")).st_mtime_ns
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    with pytest.raises(InputError, match="input files changed .*s.npy was modified"):
        resume()
    assert os.stat(os.path.join(out, "frame_000000.exr")).st_mtime_ns == before
    # the CLI: one line, exit 2
    assert main(["correct", path, "-o", out, "--resume", "--bits", "14", "--device", "cpu", "--quiet"]) == 2


@pytest.mark.parametrize("gone", ["frame_000005.exr", "parameters.exr"])
def test_resume_of_a_complete_run_with_files_gone_is_refused(tmp_path, gone):
    path = write_sequence(tmp_path / "s.npy", 12)
    out = tmp_path / "out"
    kw = dict(device="cpu", chunk_frames=4)
    correct_sequences([open_sequence(path, bits=14)], str(out), **kw)
    os.remove(out / gone)
    before = sorted(os.listdir(out))
    # "complete already" would report 12 frames written while one is gone
    with pytest.raises(InputError, match=rf"says complete, but 1 of its files are gone \(e\.g\. {gone}\); pass "
                                         r"--overwrite"):
        correct_sequences([open_sequence(path, bits=14)], str(out), resume=True, **kw)
    assert sorted(os.listdir(out)) == before and manifest(out)["status"] == "complete"


def test_overwrite_removes_only_the_earlier_runs_frames(tmp_path):
    out = tmp_path / "out"
    correct_sequences([open_sequence(write_sequence(tmp_path / "long.npy", 20), bits=14)], str(out), device="cpu")
    (out / "notes.txt").write_text("mine")
    (out / "frame_000030.exr").write_bytes(b"not written by nuc-warp")
    with pytest.raises(InputError, match="exist already"):
        correct_sequences([open_sequence(write_sequence(tmp_path / "short.npy", 12, seed=3), bits=14)], str(out),
                          device="cpu")
    correct_sequences([open_sequence(str(tmp_path / "short.npy"), bits=14)], str(out), device="cpu", overwrite=True)
    assert frames_of(out) == [f"frame_{k:06d}.exr" for k in range(12)] + ["frame_000030.exr"]
    assert (out / "notes.txt").read_text() == "mine"
    m = manifest(out)
    assert m["frames_in"] == 12 and m["input"]["path"].endswith("short.npy")


def test_a_manifest_without_outputs_needs_resume_or_overwrite(tmp_path):
    path = write_sequence(tmp_path / "s.npy", 8)
    out = tmp_path / "out"
    correct_sequences([open_sequence(path, bits=14)], str(out), device="cpu")
    for name in frames_of(out) + ["parameters.exr"]:
        os.remove(out / name)
    with pytest.raises(InputError, match="run.json exists already .*--resume"):
        correct_sequences([open_sequence(path, bits=14)], str(out), device="cpu")


def test_plan_jobs_from_a_start_frame():
    from nuc_warp.pipeline import Job, plan_jobs

    assert plan_jobs(10, 4, 0, start=4) == [Job("correct", 4, 8), Job("correct", 8, 10)]
    assert plan_jobs(12, 4, 5, start=5) == [Job("accumulate", 5, 9), Job("accumulate", 9, 10), Job("correct", 5, 9),
                                            Job("correct", 9, 10), Job("accumulate", 10, 12), Job("finish"),
                                            Job("correct", 10, 12)]
    assert plan_jobs(8, 4, 0, start=8) == []
    with pytest.raises(ValueError, match="lookahead"):
        plan_jobs(12, 4, 5, start=4)


def test_checkpoint_interval_stretches_with_the_save_time(monkeypatch):
    from nuc_warp import manifest as m

    now = [100.0]
    monkeypatch.setattr(m.time, "monotonic", lambda: now[0])
    clock = m.CheckpointClock(5.0)
    now[0] += 4.9
    assert not clock.due()
    now[0] += 0.2
    assert clock.due() and not clock.due()
    clock.saved(0.5)  # a slow save: the next one waits 20 x 0.5 s
    now[0] += 9.0
    assert not clock.due()
    now[0] += 1.0
    assert clock.due()
    every_chunk = m.CheckpointClock(0)
    every_chunk.saved(1.0)
    assert every_chunk.due() and every_chunk.due()
    with pytest.raises(InputError, match=">= 0 seconds"):
        m.CheckpointClock(-1)


def test_resume_restarts_when_a_frame_before_the_checkpoint_is_gone(tmp_path, monkeypatch, caplog):
    path = write_sequence(tmp_path / "s.npy", 24)
    kw = dict(device="cpu", chunk_frames=4)
    fail_writes_at(monkeypatch, 17)
    out = tmp_path / "out"
    with pytest.raises(OSError):
        correct_sequences([open_sequence(path, bits=14)], str(out), checkpoint_seconds=0, writer_threads=1, **kw)
    monkeypatch.undo()
    assert manifest(out)["checkpoint"]["frame"] >= 8
    os.remove(out / "frame_000003.exr")
    summary = correct_sequences([open_sequence(path, bits=14)], str(out), resume=True, **kw)
    assert "frame_000003.exr is missing" in caplog.text and "resumed" not in summary.lines()[0]
    correct_sequences([open_sequence(path, bits=14)], str(tmp_path / "ref"), **kw)
    assert_same_outputs(out, tmp_path / "ref")


def test_image_sequence_inputs_are_recorded_file_by_file(tmp_path):
    import OpenImageIO as oiio

    frames = simulate_sequence(6, 12, 16, seed=4).frames
    src = tmp_path / "src"
    src.mkdir()
    for k, frame in enumerate(frames):
        out = oiio.ImageOutput.create(str(src / f"f_{k:03d}.png"))
        assert out.open(str(src / f"f_{k:03d}.png"), oiio.ImageSpec(16, 12, 1, oiio.UINT16))
        assert out.write_image(frame[:, :, None])
        out.close()
    pattern, out = str(src / "f_*.png"), str(tmp_path / "out")
    correct_sequences([open_sequence(pattern, bits=14)], out, device="cpu")
    m = manifest(out)
    assert m["input"]["num_files"] == 6 and [f["path"] for f in m["input"]["files"]] == [
        str(src / f"f_{k:03d}.png") for k in range(6)]
    assert m["input"]["files"][2]["size"] == os.path.getsize(src / "f_002.png")
    st = os.stat(src / "f_002.png")
    os.utime(src / "f_002.png", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    with pytest.raises(InputError, match="f_002.png was modified"):
        correct_sequences([open_sequence(pattern, bits=14)], out, device="cpu", resume=True)


def test_batch_root_manifest_and_overwrite_of_an_earlier_single_run(tmp_path, capsys):
    out = tmp_path / "out"
    a, b = write_sequence(tmp_path / "a.npy", 6, seed=1), write_sequence(tmp_path / "b.npy", 6, seed=2)
    correct_sequences([open_sequence(a, bits=14)], str(out), device="cpu")  # a single run in out/
    (out / "mine.txt").write_text("mine")
    with pytest.raises(InputError, match="exists already .*--overwrite"):
        correct_sequences([open_sequence(a, bits=14), open_sequence(b, bits=14)], str(out), device="cpu")
    correct_sequences([open_sequence(a, bits=14), open_sequence(b, bits=14)], str(out), device="cpu",
                      overwrite=True)
    assert sorted(os.listdir(out)) == ["a", "b", "mine.txt", "run.json"]  # the single run's frames are gone
    root = manifest(out)
    assert root["kind"] == "batch" and root["status"] == "complete"
    assert [(s["name"], s["folder"]) for s in root["sequences"]] == [("a", "a"), ("b", "b")]
    assert manifest(out / "a")["batch"]["members"] == ["a", "b"]
    # resuming a complete batch: nothing to do, exit 0
    assert main(["correct", a, b, "-o", str(out), "--resume", "--bits", "14", "--device", "cpu", "--quiet"]) == 0
    assert capsys.readouterr().out.count("complete already") == 2


def test_temporaries_of_a_killed_write_are_removed_at_the_next_run(tmp_path, dead_pid):
    path = write_sequence(tmp_path / "s.npy", 6)
    out = tmp_path / "out"
    out.mkdir()
    # write_atomic's names: ".<name>.<pid>.tmp" (a checkpoint's name starts with a dot itself)
    stale = [f".run.json.{dead_pid}.tmp", f".{checkpoint_name(0)}.{dead_pid}.tmp"]
    live = f".run.json.{os.getppid()}.tmp"  # a run still in progress keeps its file
    link = f".{checkpoint_name(1)}.{dead_pid}.tmp"  # a link of that name: not a temporary file
    kept = ["keep.tmp", f".other.{dead_pid}.tmp", live, link]
    for name in stale + kept[:-1]:
        (out / name).write_bytes(b"x")
    os.symlink(out / "keep.tmp", out / link)
    correct_sequences([open_sequence(path, bits=14)], str(out), device="cpu")
    assert sorted(n for n in os.listdir(out) if n.endswith(".tmp")) == sorted(kept)


def test_the_writers_temporary_names_are_the_ones_removed(tmp_path, monkeypatch, dead_pid):
    temporaries, replace = [], os.replace

    def spy(src, dst):
        temporaries.append(os.path.basename(src))
        replace(src, dst)

    monkeypatch.setattr(os, "replace", spy)
    write_atomic(str(tmp_path / "run.json"), lambda f: f.write(b"{}"))
    write_atomic(str(tmp_path / checkpoint_name(3)), lambda f: f.write(b"x"))
    write_exr(str(tmp_path / "frame_000000.exr"), np.zeros((2, 3), np.float32))
    assert len(temporaries) == 3 and all(f".{os.getpid()}." in name for name in temporaries)
    stale = [name.replace(f".{os.getpid()}.", f".{dead_pid}.") for name in temporaries]  # as a killed run leaves them
    for name in stale:
        (tmp_path / name).write_bytes(b"x")
    assert sorted(remove_stale_temporaries(str(tmp_path))) == sorted(str(tmp_path / name) for name in stale)
    assert sorted(os.listdir(tmp_path)) == sorted(["run.json", checkpoint_name(3), "frame_000000.exr"])


def test_a_resumed_run_can_fail_and_resume_again(tmp_path, monkeypatch):
    path = write_sequence(tmp_path / "s.npy", 40)
    kw = dict(method="rls", device="cpu", chunk_frames=4, checkpoint_seconds=0, writer_threads=2)
    out = str(tmp_path / "out")
    fail_writes_at(monkeypatch, 13)
    with pytest.raises(OSError):
        correct_sequences([open_sequence(path, bits=14)], out, **kw)
    run_id, first = manifest(out)["run_id"], manifest(out)["checkpoint"]["frame"]
    monkeypatch.undo()
    fail_writes_at(monkeypatch, 29)
    with pytest.raises(OSError):
        correct_sequences([open_sequence(path, bits=14)], out, resume=True, **kw)
    m = manifest(out)
    assert m["run_id"] == run_id and first < m["checkpoint"]["frame"] <= 29 and m["frames_written"] == 29
    monkeypatch.undo()
    correct_sequences([open_sequence(path, bits=14)], out, resume=True, **kw)
    correct_sequences([open_sequence(path, bits=14)], str(tmp_path / "ref"), **kw)
    assert_same_outputs(out, tmp_path / "ref")
