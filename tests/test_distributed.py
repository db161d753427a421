"""Batch correction on Dask (--workers / --scheduler): the frames equal the
single-process run's bit for bit on the CPU; a killed worker's task is rerun
and resumes from its checkpoint; a bad input fails alone; a scheduler that is
not there is a one-line error; the same with several same-shape sequences per
task (--per-task). One LocalCluster of 2 processes for the module."""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from nuc_warp import distributed as nuc_dist  # noqa: E402
from nuc_warp.cli import main  # noqa: E402
from nuc_warp.exr import read_exr  # noqa: E402
from nuc_warp.simulate import simulate_sequence  # noqa: E402


@pytest.fixture(scope="module")
def scheduler():
    """The address of a LocalCluster of 2 worker processes, one thread each."""
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       scheduler_kwargs={"dashboard": False}, silence_logs=40)
    yield cluster.scheduler_address
    cluster.close()


def write_sequence(path, frames, shape, seed):
    np.save(path, simulate_sequence(frames, *shape, seed=seed).frames)
    return str(path)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    return [write_sequence(d / "a.npy", 24, (12, 16), 0), write_sequence(d / "b.npy", 24, (12, 16), 1),
            write_sequence(d / "c.npy", 16, (10, 14), 2)]


def exr_files(folder):
    return sorted(n for n in os.listdir(folder) if n.endswith(".exr"))


def assert_same_outputs(expected, actual):
    names = exr_files(expected)
    assert names and names == exr_files(actual)
    for n in names:
        a, b = read_exr(os.path.join(expected, n))[0], read_exr(os.path.join(actual, n))[0]
        assert np.array_equal(a, b), n  # bit-identical on the CPU
    old, new = manifest(expected), manifest(actual)
    for key in ("status", "frames_in", "frames_written", "method", "parameters", "full_scale"):
        assert old[key] == new[key], key
    # float64 sums of per-frame roughness: a batch of B sums its (n, B) chunk in another order than B = 1
    assert new["roughness"] == pytest.approx(old["roughness"], rel=1e-12)


def manifest(folder):
    with open(os.path.join(folder, "run.json")) as f:
        return json.load(f)


def test_outputs_equal_single_process(scheduler, inputs, tmp_path, capsys):
    opts = ["--device", "cpu", "--quiet", "--chunk", "8"]
    assert main(["correct", *inputs, "-o", str(tmp_path / "one"), *opts]) == 0
    capsys.readouterr()
    assert main(["correct", *inputs, "-o", str(tmp_path / "dask"), "--scheduler", scheduler, *opts]) == 0
    out = capsys.readouterr().out
    assert "64 frames in, 64 written" in out and "2 Dask worker(s)" in out
    for name, n in (("a", 24), ("b", 24), ("c", 16)):
        assert_same_outputs(tmp_path / "one" / name, tmp_path / "dask" / name)
        assert f"{name}: {n}/{n} frames -> " in out
    root = manifest(tmp_path / "dask")
    assert root["kind"] == "batch" and root["status"] == "complete"
    assert [s["folder"] for s in root["sequences"]] == ["a", "b", "c"]


def test_bad_input_fails_alone(scheduler, inputs, tmp_path, capsys):
    bad = np.zeros((8, 12, 16), np.float32)
    bad[3, 2, 5] = np.nan  # found by the worker's input check
    np.save(tmp_path / "nan.npy", bad)
    missing = str(tmp_path / "missing.npy")  # found by the client
    out_dir = tmp_path / "out"
    args = ["correct", inputs[0], str(tmp_path / "nan.npy"), missing, inputs[2], "-o", str(out_dir),
            "--scheduler", scheduler, "--device", "cpu", "--quiet"]
    assert main(args) == 2
    cap = capsys.readouterr()
    lines = cap.out.splitlines()
    failed = [line for line in lines if ": failed -> " in line]
    assert len(failed) == 2
    assert failed[0].startswith("nan: failed") and "NaN" in failed[0]
    assert failed[1].startswith("missing: failed") and "no such file" in failed[1].lower()
    assert cap.err.strip().splitlines()[-1].startswith("nuc-warp: error: 2 of 4 sequence(s) failed")
    for name in ("a", "c"):
        m = manifest(out_dir / name)
        assert m["status"] == "complete" and m["frames_written"] == m["frames_in"]
    assert manifest(out_dir)["status"] == "incomplete"
    assert not os.path.exists(out_dir / "nan")  # failed at its input check: no empty folder left


def kill_worker_when_checkpointed(scheduler, folder, key_part):
    """Start a thread that SIGKILLs the worker processing the task whose key
    holds ``key_part`` once ``folder``'s run.json records a checkpoint at
    frame >= 32: ``(thread, killed)``, killed the list of the checkpoints
    (run.json's ``checkpoint``) at which a worker was killed."""
    killed = []

    def kill():
        client = distributed.Client(scheduler, set_as_default=False)
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                try:
                    m = manifest(folder)
                except (OSError, ValueError):
                    m = None
                if m and m["status"] == "incomplete" and (m["checkpoint"] or {}).get("frame", 0) >= 32:
                    busy = [w for w, keys in client.processing().items() if any(key_part in str(k) for k in keys)]
                    if busy:
                        os.kill(client.run(os.getpid, workers=busy)[busy[0]], signal.SIGKILL)
                        killed.append(m["checkpoint"])
                        return
                time.sleep(0.01)
        finally:
            client.close()

    thread = threading.Thread(target=kill)
    thread.start()
    return thread, killed


def test_killed_worker_resumes(scheduler, tmp_path, capsys):
    """SIGKILL the worker process running the long sequence after its first
    checkpoints: the scheduler reruns the task, which resumes there."""
    long = write_sequence(tmp_path / "long.npy", 400, (16, 20), 3)
    short = write_sequence(tmp_path / "short.npy", 16, (16, 20), 4)
    opts = ["--device", "cpu", "--quiet", "--chunk", "8", "--checkpoint-seconds", "0", "--writer-threads", "1"]
    assert main(["correct", long, short, "-o", str(tmp_path / "one"), *opts]) == 0
    capsys.readouterr()
    killer, killed = kill_worker_when_checkpointed(scheduler, tmp_path / "dask" / "long", "long")
    status = main(["correct", long, short, "-o", str(tmp_path / "dask"), "--scheduler", scheduler, *opts])
    killer.join()
    out = capsys.readouterr().out
    assert killed, "the worker was not killed mid-task (the sequence finished first?)"
    assert status == 0, out
    assert "long: 400/400 frames" in out and "(resumed at frame" in out
    for name in ("long", "short"):
        assert_same_outputs(tmp_path / "one" / name, tmp_path / "dask" / name)
    assert not [n for n in os.listdir(tmp_path / "dask" / "long") if n.startswith(".nuc-warp")]


def test_scheduler_nowhere_is_one_line(inputs, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(nuc_dist, "CONNECT_TIMEOUT_S", 1.0)
    t0 = time.monotonic()
    status = main(["correct", *inputs, "-o", str(tmp_path / "out"), "--scheduler", "tcp://127.0.0.1:9", "--quiet"])
    assert time.monotonic() - t0 < 20
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2
    assert len(err) == 1 and err[0].startswith("nuc-warp: error: cannot reach the Dask scheduler at tcp://127.0.0.1:9")
    assert not os.path.exists(tmp_path / "out")


def test_workers_option_checked(inputs, tmp_path, capsys):
    assert main(["correct", *inputs, "-o", str(tmp_path / "out"), "--workers", "0"]) == 2
    assert "--workers must be a positive number or 'auto', got '0'" in capsys.readouterr().err


def test_worker_path_check(tmp_path):
    """What each worker checks before any task: inputs it can see, an output root it can write."""
    seq = write_sequence(tmp_path / "s.npy", 4, (4, 4), 0)
    assert nuc_dist.check_paths([seq], str(tmp_path / "out")) is None
    assert os.path.isdir(tmp_path / "out") and not os.listdir(tmp_path / "out")  # the probe is removed
    gone = str(tmp_path / "gone.npy")
    assert f"cannot see input {gone} (workers need the same paths" in nuc_dist.check_paths([seq, gone], str(tmp_path))
    (tmp_path / "file").write_text("x")
    problem = nuc_dist.check_paths([seq], str(tmp_path / "file" / "out"))
    assert "cannot write the output root" in problem and str(tmp_path / "file" / "out") in problem


def test_without_dask_is_one_line(inputs, tmp_path, capsys, monkeypatch):
    """The core install has no Dask: --workers says which extra to install."""
    import sys

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    assert main(["correct", *inputs, "-o", str(tmp_path / "out"), "--workers", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["nuc-warp: error: --workers and --scheduler need Dask: pip install 'nuc-warp[distributed]'"]


def test_progress_events_feed_one_bar():
    """A task's counter sends its running frame count; the client's bar sums
    each sequence's latest count (a rerun restarts at its checkpoint)."""

    class Worker:
        def __init__(self):
            self.sent = []

        def log_event(self, topic, msg):
            self.sent.append((topic, dict(msg)))

    worker = Worker()
    counter = nuc_dist._Progress(worker, "t", "a")
    counter.update(5)  # a resumed run: the frames before its checkpoint
    for _ in range(7):
        counter.update(1)
    counter.flush()
    assert worker.sent[0] == ("t", {"name": "a", "done": 5}) and worker.sent[-1] == ("t", {"name": "a", "done": 12})
    bar = nuc_dist._BatchBar(40, enabled=False)
    for _, msg in worker.sent:
        bar.on_event((0.0, msg))
    bar.on_event((0.0, {"name": "b", "done": 20}))
    bar.on_event((0.0, {"name": "b", "done": 8}))  # b's rerun, from its checkpoint at frame 8
    assert bar.done == {"a": 12, "b": 8}


def test_resume_after_a_stopped_batch(scheduler, inputs, tmp_path, capsys):
    """--resume after a batch was stopped: a complete sequence is left as it is
    (an earlier batch's task marker removed), one never started starts at frame 0."""
    opts = ["--scheduler", scheduler, "--device", "cpu", "--quiet", "--chunk", "8"]
    out_dir = tmp_path / "out"
    assert main(["correct", *inputs, "-o", str(out_dir), *opts]) == 0
    assert main(["correct", inputs[2], "-o", str(tmp_path / "c_alone"), "--device", "cpu", "--quiet",
                 "--chunk", "8"]) == 0
    capsys.readouterr()
    (out_dir / "a" / ".nuc-warp-task-0123456789ab").write_text("")  # a stopped worker's
    for name in os.listdir(out_dir / "c"):
        os.remove(out_dir / "c" / name)
    os.rmdir(out_dir / "c")
    assert main(["correct", *inputs, "-o", str(out_dir), "--resume", *opts]) == 0
    out = capsys.readouterr().out
    assert "a: 24/24 frames -> " in out and "(complete already: nothing to do)" in out
    assert "c: 16/16 frames -> " in out
    assert not [n for n in os.listdir(out_dir / "a") if n.startswith(".nuc-warp-task")]
    assert_same_outputs(tmp_path / "c_alone", out_dir / "c")
    assert manifest(out_dir)["status"] == "complete"


@pytest.fixture(scope="module")
def same_shape(tmp_path_factory):
    """Three sequences of one shape (a group of 2 and one alone with --per-task 2) and one of another."""
    d = tmp_path_factory.mktemp("same_shape")
    return [write_sequence(d / "p.npy", 24, (12, 16), 5), write_sequence(d / "q.npy", 24, (12, 16), 6),
            write_sequence(d / "r.npy", 24, (12, 16), 7), write_sequence(d / "s.npy", 16, (10, 14), 8)]


@pytest.mark.parametrize("method", [["--method", "lms"], ["--method", "rls"],
                                    ["--method", "statistical", "--block", "8", "--tmin", "0.2", "--tmax", "0.7"]],
                         ids=["lms", "rls", "statistical"])
def test_grouped_tasks_equal_single_process(scheduler, same_shape, tmp_path, capsys, method):
    """--per-task 2 on the CPU: p and q run as one task (B = 2 per launch), r
    and s alone; every frame equals the one-process batch's (B = 3) bit for
    bit, each run.json names its task's group, and --resume keeps the groups."""
    opts = ["--device", "cpu", "--quiet", "--chunk", "8", *method]
    assert main(["correct", *same_shape, "-o", str(tmp_path / "one"), *opts]) == 0
    capsys.readouterr()
    dask = ["correct", *same_shape, "-o", str(tmp_path / "dask"), "--scheduler", scheduler, *opts]
    assert main([*dask, "--per-task", "2"]) == 0
    out = capsys.readouterr().out
    assert "88 frames in, 88 written" in out
    for name in "pqrs":
        assert_same_outputs(tmp_path / "one" / name, tmp_path / "dask" / name)
    members = {n: manifest(tmp_path / "dask" / n)["batch"]["members"] for n in "pqrs"}
    assert members == {"p": ["p", "q"], "q": ["p", "q"], "r": ["r"], "s": ["s"]}
    assert not [n for n in os.listdir(tmp_path / "dask" / "p") if n.startswith(".nuc-warp")]  # no checkpoint left
    assert main([*dask, "--per-task", "1", "--resume"]) == 0  # the recorded groups, not --per-task, decide
    out = capsys.readouterr().out
    assert out.count("(complete already: nothing to do)") == 4, out


def test_group_member_fails_alone(scheduler, same_shape, tmp_path, capsys):
    """One task of four same-shape sequences: a NaN input (found before the
    group runs) and a folder with a stray frame in the way (found by the group
    run: its members then run alone) fail; the other two complete."""
    bad = simulate_sequence(24, 12, 16, seed=9, bits=None).frames
    bad[5, 3, 4] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    (tmp_path / "out" / "r").mkdir(parents=True)
    (tmp_path / "out" / "r" / "frame_000003.exr").write_text("not ours")
    opts = ["--device", "cpu", "--quiet", "--chunk", "8"]
    assert main(["correct", same_shape[0], same_shape[1], "-o", str(tmp_path / "one"), *opts]) == 0
    capsys.readouterr()
    args = ["correct", same_shape[0], str(tmp_path / "nan.npy"), same_shape[1], same_shape[2], "-o",
            str(tmp_path / "out"), "--scheduler", scheduler, "--per-task", "4", *opts]
    assert main(args) == 2
    lines = capsys.readouterr().out.splitlines()
    failed = sorted(line for line in lines if ": failed -> " in line)
    assert len(failed) == 2, lines
    assert failed[0].startswith("nan: failed") and "non-finite" in failed[0]
    assert failed[1].startswith("r: failed") and "frame_000003.exr" in failed[1]
    assert (tmp_path / "out" / "r" / "frame_000003.exr").read_text() == "not ours"
    assert not os.path.exists(tmp_path / "out" / "nan")  # failed at its input check: no empty folder left
    assert not [n for n in os.listdir(tmp_path / "out" / "r") if n.startswith(".nuc-warp")]  # no marker left
    for name in "pq":
        assert_same_outputs(tmp_path / "one" / name, tmp_path / "out" / name)
        assert manifest(tmp_path / "out" / name)["batch"]["members"] == [name]  # run again alone
    assert manifest(tmp_path / "out")["status"] == "incomplete"


def test_killed_worker_resumes_group(scheduler, tmp_path, capsys):
    """SIGKILL the worker running a task of two long sequences after their
    first checkpoint: the rerun resumes both from the group's checkpoint."""
    longs = [write_sequence(tmp_path / f"long{k}.npy", 400, (16, 20), 10 + k) for k in range(2)]
    opts = ["--device", "cpu", "--quiet", "--chunk", "8", "--checkpoint-seconds", "0", "--writer-threads", "1"]
    assert main(["correct", *longs, "-o", str(tmp_path / "one"), *opts]) == 0
    capsys.readouterr()
    killer, killed = kill_worker_when_checkpointed(scheduler, tmp_path / "dask" / "long1", "long0+1")
    status = main(["correct", *longs, "-o", str(tmp_path / "dask"), "--scheduler", scheduler, "--per-task", "2",
                   *opts])
    killer.join()
    out = capsys.readouterr().out
    assert killed, "the worker was not killed mid-task (the sequences finished first?)"
    assert killed[0]["file"] == os.path.join("..", "long0", ".nuc-warp-checkpoint-0.npz")  # the group's
    assert status == 0, out
    for name in ("long0", "long1"):
        assert f"{name}: 400/400 frames" in out
        assert_same_outputs(tmp_path / "one" / name, tmp_path / "dask" / name)
        assert not [n for n in os.listdir(tmp_path / "dask" / name) if n.startswith(".nuc-warp")]
    assert out.count("(resumed at frame") == 2, out


class _Shaped:
    def __init__(self, name, shape):
        self.name, self.shape = name, shape


def test_group_tasks():
    """Same-shape sequences in input order, in tasks as even as can be; auto
    leaves no worker idle; --resume keeps the groups the run.json files name."""
    readers = {k: _Shaped(n, (24, 12, 16)) for k, n in enumerate("abcdefg")}
    readers[7] = _Shaped("h", (9, 12, 16))  # another length: another shape
    assert nuc_dist.group_tasks(readers, 1, 2) == [[k] for k in range(8)]
    assert nuc_dist.group_tasks(readers, 4, 2) == [[0, 1, 2, 3], [4, 5, 6], [7]]
    assert nuc_dist.group_tasks(readers, 3, 2) == [[0, 1, 2], [3, 4], [5, 6], [7]]
    assert nuc_dist.group_tasks(readers, ("auto", 4), 1) == [[0, 1, 2, 3], [4, 5, 6], [7]]
    assert nuc_dist.group_tasks(readers, ("auto", 4), 4) == [[0, 1], [2, 3], [4, 5], [6], [7]]
    assert nuc_dist.group_tasks(readers, ("auto", 4), 16) == [[k] for k in range(8)]
    recorded = {0: ["a"], 1: ["b", "e"], 4: ["b", "e"], 2: ["c", "d"], 3: ["c"], 5: ["f", "x"]}
    assert nuc_dist.group_tasks(readers, 2, 2, recorded) == [[0, 2], [1, 4], [3, 5], [6], [7]]
    assert nuc_dist.parse_per_task("auto") == "auto" and nuc_dist.parse_per_task("3") == 3
    with pytest.raises(nuc_dist.InputError, match="--per-task must be a positive number or 'auto', got '0'"):
        nuc_dist.parse_per_task("0")


def test_per_task_needs_dask(inputs, tmp_path, capsys):
    assert main(["correct", *inputs, "-o", str(tmp_path / "out"), "--per-task", "2"]) == 2
    assert "--per-task needs --workers or --scheduler" in capsys.readouterr().err


def test_per_task_auto():
    """auto: 1 on CPU workers (asked only when --device does not say), up to
    GPU_PER_TASK when a worker runs on CUDA."""

    class Client:
        def __init__(self, devices):
            self.devices, self.asked = devices, []

        def run(self, fn, device):
            self.asked.append(device)
            return {f"w{k}": d for k, d in enumerate(self.devices)}

    cpu, gpu = Client(["cpu", "cpu"]), Client(["cuda:0", "cuda:0"])
    assert nuc_dist._per_task(cpu, "auto", None) == 1 and cpu.asked == [None]
    assert nuc_dist._per_task(gpu, "auto", None) == ("auto", nuc_dist.GPU_PER_TASK)
    assert nuc_dist._per_task(gpu, "auto", "cuda") == ("auto", nuc_dist.GPU_PER_TASK) and gpu.asked[-1] == "cuda"
    assert nuc_dist._per_task(gpu, "auto", "cpu") == 1 and len(gpu.asked) == 2  # --device cpu: not asked
    assert nuc_dist._per_task(gpu, 3, None) == 3


@pytest.mark.parametrize("method", [["--method", "statistical", "--block", "8"],
                                    ["--method", "kalman", "--block", "6"]])
def test_estimated_range_and_model_equal_single_process(scheduler, inputs, tmp_path, capsys, method):
    # no --tmin/--tmax (nor a Kalman model): each sequence's own range and model, on Dask (one task per
    # sequence) as in the one-process batch of a and b
    opts = ["--device", "cpu", "--quiet", "--chunk", "8", *method]
    assert main(["correct", *inputs[:2], "-o", str(tmp_path / "one"), *opts]) == 0
    assert main(["correct", *inputs[:2], "-o", str(tmp_path / "dask"), "--scheduler", scheduler, *opts]) == 0
    capsys.readouterr()
    for name in ("a", "b"):
        assert_same_outputs(tmp_path / "one" / name, tmp_path / "dask" / name)
        assert manifest(tmp_path / "one" / name)["irradiance_range"] == \
            manifest(tmp_path / "dask" / name)["irradiance_range"]
    assert manifest(tmp_path / "one" / "a")["irradiance_range"] != manifest(tmp_path / "one" / "b")["irradiance_range"]
