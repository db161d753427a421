"""Batch correction on Dask: one task per sequence over many worker processes.

``correct_distributed`` runs each sequence of a batch as one Dask task on a
``LocalCluster`` of N worker processes (one thread each) or on an existing
cluster (``scheduler="tcp://HOST:8786"``). A task runs the single-sequence
path, ``correct_sequences([reader], OUT/<name>)``, so the folders, manifests
and frames are those of the single-process run (bit for bit on the CPU).
With ``per_task`` N > 1 a task takes up to N sequences of one shape and
corrects them as one batch (B sequences per launch, as the one-process run
does: a GPU is better used), each still in its own folder with its own
manifest; its checkpoint lies in its first member's folder.

Faults: a task that raises (a bad input) fails alone, with its one-line
error in the summary. A worker that dies mid-task has its task rerun by the
scheduler; the rerun finds its own marker file in the sequence folder and
resumes from the last checkpoint (``--resume`` semantics). Before any task,
every worker checks that it can read the inputs and write the output root
(workers on other machines need a shared file system).

Progress: each task sends its frame count as Dask events (``log_event``) to
the client, which keeps one bar over all frames of the batch.

Needs the optional extra ``nuc-warp[distributed]`` (dask[distributed]).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field

from . import manifest as run_manifest
from .errors import InputError

CONNECT_TIMEOUT_S = 5.0  # --scheduler: how long to wait for the scheduler
EVENT_INTERVAL_S = 0.25  # a task's progress events, at most this often
TOPIC = "nuc-warp-progress"
_MARKER = ".nuc-warp-task-{token}"  # a task's mark in its folder: a rerun resumes


@dataclass
class SequenceFailure:
    """A sequence that failed: its name, folder and one-line error."""

    name: str
    output: str
    error: str


@dataclass
class BatchResult:
    """A distributed batch: the summary of the sequences that finished, the
    failures, and the workers it ran on."""

    summary: object  # correct.CorrectionSummary
    failures: list = field(default_factory=list)
    workers: int = 0
    tasks: int = 0

    def lines(self) -> list:
        lines = self.summary.lines()
        failed = [f"{f.name}: failed -> {f.output}: {f.error}" for f in self.failures]
        total = lines.pop()
        return lines + failed + [f"{total} ({self.workers} Dask worker(s), {self.tasks} task(s)"
                                 f"{f'; {len(self.failures)} sequence(s) failed' if self.failures else ''})"]


def _require_distributed():
    try:
        import distributed
    except ImportError:
        raise InputError("--workers and --scheduler need Dask: pip install 'nuc-warp[distributed]'") from None
    return distributed


def _quiet_logs() -> None:
    """Dask's INFO lines (cluster start and stop) off: errors only."""
    import logging

    for name in ("distributed", "bokeh", "tornado"):
        logging.getLogger(name).setLevel(logging.ERROR)


def _worker_setup() -> None:
    """In a worker (once per process): Warp initialised as quietly as by the
    CLI, Dask's logs off."""
    global _worker_ready
    if _worker_ready:
        return
    from .cli import _init_warp_quietly

    _quiet_logs()
    _init_warp_quietly()
    _worker_ready = True


_worker_ready = False


def visible_gpus() -> list:
    """The CUDA devices this process sees, as CUDA_VISIBLE_DEVICES values."""
    import warp as wp

    wp.init()
    count = wp.get_cuda_device_count()
    given = [v.strip() for v in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if v.strip()]
    return given[:count] if given else [str(i) for i in range(count)]


def _count_or_auto(flag: str, value: str) -> int | str:
    """A positive count or ``auto`` for ``flag``."""
    if value == "auto":
        return value
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise InputError(f"{flag} must be a positive number or 'auto', got '{value}'")
    return n


def parse_workers(value: str) -> int | str:
    """``--workers``: a positive count or ``auto``."""
    return _count_or_auto("--workers", value)


def _local_cluster(workers):
    """A cluster of worker processes on this machine, one thread each, all
    with this process's Warp kernel cache (WARP_CACHE_PATH when set, else
    Warp's per-user default, shared too). With CUDA devices, worker i sees
    only device i (round robin); ``auto``: one worker per device, else per
    CPU core."""
    from distributed import Nanny, Scheduler, SpecCluster

    gpus = visible_gpus()
    if workers == "auto":
        workers = len(gpus) or os.cpu_count() or 1
    specs = {}
    for i in range(workers):
        env = {"OMP_NUM_THREADS": "1"}
        if os.environ.get("WARP_CACHE_PATH"):
            env["WARP_CACHE_PATH"] = os.environ["WARP_CACHE_PATH"]
        if gpus:
            env["CUDA_VISIBLE_DEVICES"] = gpus[i % len(gpus)]
        specs[i] = {"cls": Nanny, "options": {"nthreads": 1, "env": env, "silence_logs": 40}}
    # The worker processes ignore SIGINT (inherited: they start while this process ignores it), so that
    # Ctrl-C, sent by a terminal to the whole process group, reaches this process alone: it cancels the
    # batch and closes the cluster, instead of every worker printing a KeyboardInterrupt traceback. A
    # Ctrl-C during the cluster's start (a few seconds) is ignored too.
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main_thread else None
    try:
        cluster = SpecCluster(workers=specs, scheduler={"cls": Scheduler, "options": {"dashboard": False}},
                              silence_logs=40)
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)
    return cluster, workers


def _connect(scheduler: str):
    from distributed import Client

    try:
        return Client(scheduler, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(f"cannot reach the Dask scheduler at {scheduler} within {CONNECT_TIMEOUT_S:g} s "
                         f"({reason[:200]}): start it with `dask scheduler`, or use --workers N") from None


def check_paths(files: list, outdir: str) -> str | None:
    """On a worker: None when it can read every input file and write the
    output root (a probe file, removed again), else what it cannot do."""
    import socket

    where = f"worker on {socket.gethostname()}"
    for path in files:
        if not os.path.exists(path):
            return f"{where} cannot see input {path} (workers need the same paths: a shared file system)"
        if not os.access(path, os.R_OK):
            return f"{where} cannot read input {path}"
    try:
        os.makedirs(outdir, exist_ok=True)
        probe = os.path.join(outdir, f".nuc-warp-probe-{uuid.uuid4().hex}")
        with open(probe, "wb"):
            pass
        os.remove(probe)
    except OSError as exc:
        return f"{where} cannot write the output root {outdir} ({exc.strerror or exc})"
    return None


class _Progress:
    """A task's frame counter (``update(n)``, from writer threads), sent to
    the client as events: the frames done so far, at most every
    EVENT_INTERVAL_S and once more at the end."""

    def __init__(self, worker, topic: str, name: str):
        self.worker, self.topic, self.name = worker, topic, name
        self.done, self.sent_at = 0, 0.0
        self.lock = threading.Lock()

    def update(self, n: int = 1) -> None:
        with self.lock:
            self.done += n
            now = time.monotonic()
            if now - self.sent_at >= EVENT_INTERVAL_S:
                self.sent_at = now
                self._send()

    def flush(self) -> None:
        with self.lock:
            self._send()

    def restart(self) -> None:
        """Count from 0 again (a group's members run again one by one)."""
        with self.lock:
            self.done = 0
            self._send()

    def _send(self) -> None:
        self.worker.log_event(self.topic, {"name": self.name, "done": self.done})


def correct_group(task: dict) -> dict:
    """One task: correct a group of same-shape sequences (``task["members"]``,
    each with its input, folder and name) with the single-process driver, as
    one batch of B launches per frame when B > 1. Returns ``{"results":
    [{"summary": SequenceSummary} or {"error": line}, per member], "seconds",
    "device"}``.

    Each member's input is opened and checked first: a bad one fails alone
    and the group runs without it. When the group run fails (a frame that
    cannot be read mid-run, a folder in the way), each of its members runs
    again alone, so only the culprit fails. A rerun (this batch's marker is
    in the folders) or ``--resume`` continues the group from its checkpoint.
    """
    from distributed import get_worker

    from .io import open_sequence

    _worker_setup()
    options = dict(task["options"])
    members = task["members"]
    results = [None] * len(members)
    ready, markers, made = [], [], []  # (index, reader, marker, rerun); the markers and folders this task made
    progress = _Progress(get_worker(), task["topic"], task["key"]) if task["progress"] else False
    seconds, device = 0.0, "-"
    try:
        for i, m in enumerate(members):
            try:
                if not os.path.isdir(m["folder"]):
                    made.append(m["folder"])
                marker, rerun = _claim(m["folder"], task["token"])
                markers.append(marker)
                reader = open_sequence(m["input"], **task["input_options"])
                reader.validate()  # checked once: correct_sequences does not read it again
                ready.append((i, reader, marker, rerun))
            except Exception as exc:  # noqa: BLE001 - one line per member, as the CLI's
                results[i] = {"error": _error_line(exc)}
        if len(ready) > 1:
            names = [r.name for _, r, _, _ in ready]
            folders = [members[i]["folder"] for i, _, _, _ in ready]
            group = _group_options(options, folders, names, any(rerun for *_, rerun in ready))
            if group is not None:
                try:
                    summary = _correct([r for _, r, _, _ in ready], folders, group, progress)
                    for (i, *_), s in zip(ready, summary.sequences):
                        results[i] = {"summary": s}
                    return {"results": results, "seconds": summary.seconds, "device": summary.device}
                except Exception:  # noqa: BLE001 - each member again alone: only the culprit fails
                    if progress:
                        progress.restart()
        for i, reader, _, rerun in ready:  # one member, or the group's members one by one
            single = _single_options(options, members[i]["folder"], rerun, members)
            try:
                summary = _correct([reader], [members[i]["folder"]], single, progress)
                results[i] = {"summary": summary.sequences[0]}
                seconds += summary.seconds
                device = summary.device
            except Exception as exc:  # noqa: BLE001
                results[i] = {"error": _error_line(exc)}
        return {"results": results, "seconds": seconds, "device": device}
    finally:  # done or failed (a killed worker runs no finally: its markers stay for the rerun)
        if progress:
            progress.flush()
        for marker in markers:
            if os.path.exists(marker):
                os.remove(marker)
        for folder in made:  # a member that failed before writing anything leaves no empty folder
            if os.path.isdir(folder) and not os.listdir(folder):
                os.rmdir(folder)


def _claim(folder: str, token: str) -> tuple:
    """Mark ``folder`` as this batch's task's: ``(marker path, rerun)``, rerun
    when the marker was there already (the worker of an earlier try died).
    An earlier batch's marker (its worker stopped by Ctrl-C) is removed."""
    marker = os.path.join(folder, _MARKER.format(token=token))
    os.makedirs(folder, exist_ok=True)
    for name in os.listdir(folder):
        if name.startswith(_MARKER.format(token="")) and name != os.path.basename(marker):
            os.remove(os.path.join(folder, name))
    rerun = os.path.exists(marker)
    with open(marker, "w"):
        pass
    return marker, rerun


def _recorded_members(folder: str) -> list | None:
    """The batch members named by ``folder``'s run.json (None: none or unreadable)."""
    try:
        old = run_manifest.read_manifest(folder)
    except InputError:
        return None
    if not old or old.get("kind") != "sequence":
        return None
    return list((old.get("batch") or {}).get("members") or []) or None


def _group_options(options: dict, folders: list, names: list, rerun: bool) -> dict | None:
    """The options of a group run, resuming where it ran before (a rerun, or
    --resume with every member's run.json naming this group); None when the
    members must run one by one (--resume of folders that ran otherwise)."""
    options = dict(options)
    if not (rerun or options["resume"]):
        return options
    recorded = [_recorded_members(f) for f in folders]
    present = [os.path.exists(os.path.join(f, run_manifest.MANIFEST)) for f in folders]
    if all(r == names for r in recorded):
        return {**options, "resume": True, "overwrite": False}
    if not any(present):
        return {**options, "resume": False}
    if all(r == names or not p for r, p in zip(recorded, present)):  # this group's start was cut short
        return {**options, "resume": False, "overwrite": True}
    return None  # folders that ran otherwise: one by one, each says what it finds


def _single_options(options: dict, folder: str, rerun: bool, members: list) -> dict:
    """The options of one member run alone: ``--resume`` semantics for its
    folder, and a run.json left by this group's run (which failed) replaced."""
    options = dict(options)
    recorded = _recorded_members(folder)
    if len(members) > 1 and recorded is not None and recorded != [os.path.basename(folder)] \
            and set(recorded) <= {m["name"] for m in members}:
        return {**options, "resume": False, "overwrite": True}  # the group's, resumable only as that group
    if rerun or options["resume"]:
        has_manifest = os.path.exists(os.path.join(folder, run_manifest.MANIFEST))  # an odd one: resume says why
        options["resume"] = has_manifest
        options["overwrite"] = options["overwrite"] and not has_manifest
    return options


def _correct(readers: list, folders: list, options: dict, progress):
    from .correct import correct_sequences

    if len(readers) == 1:
        return correct_sequences(readers, folders[0], progress=progress, **options)
    # the group's checkpoint in its first member's folder: each group has its own
    return correct_sequences(readers, folders[0], folders=folders, progress=progress, **options)


def _error_line(exc: BaseException) -> str:
    if isinstance(exc, InputError):
        return _one_line(exc)
    if isinstance(exc, OSError):
        from .cli import _os_error_text

        return _one_line(_os_error_text(exc), exc)
    if isinstance(exc, MemoryError):
        return "out of memory: use a smaller --chunk"
    return _one_line(f"internal error: {type(exc).__name__}: {exc}", exc)  # a bug: one line, like the CLI's


def _one_line(message, exc: BaseException | None = None) -> str:
    from .io import display_path

    exc = message if exc is None else exc
    text = "; ".join([str(message), *getattr(exc, "__notes__", [])])
    return " ".join(display_path(text).split())


class _BatchBar:
    """The client's bar over all frames: per sequence, the latest count its
    task sent (a rerun counts again from its checkpoint's frame)."""

    def __init__(self, total: int, enabled: bool):
        from .correct import progress_bar

        self.bar = progress_bar(total, enabled, desc="batch")
        self.done = {}
        self.lock = threading.Lock()

    def on_event(self, event) -> None:
        _, msg = event
        with self.lock:
            self.done[msg["name"]] = msg["done"]  # a rerun's count starts again at its checkpoint
            if self.bar is not None:
                self.bar.n = sum(self.done.values())
                self.bar.refresh()

    def write(self, line: str) -> None:
        """A line above the bar (a sequence done or failed); none with the bar off."""
        if self.bar is not None:
            self.bar.write(line, file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def correct_distributed(inputs: list, outdir: str, *, open_input, workers=None, scheduler: str | None = None,
                        per_task=1, progress: bool = False, overwrite: bool = False, resume: bool = False,
                        input_options: dict | None = None, method_params=None, **options) -> BatchResult:
    """Correct each input sequence as one Dask task.

    Args:
        inputs: input paths (each one sequence).
        outdir: the output root: ``outdir/<name>`` per sequence (``outdir``
            itself for one input), as ``correct_sequences``.
        open_input: ``path -> FrameReader`` on the client (names, frame
            counts, full scales); ``input_options`` the same reader options,
            as ``open_sequence`` keywords, for the workers.
        workers: a LocalCluster of this many worker processes, or ``auto``
            (one per visible CUDA device, else per CPU core).
        scheduler: the address of a running scheduler instead.
        per_task: same-shape sequences per task, run as one batch (B
            sequences per launch), or ``auto``: 1 on CPU workers, on CUDA
            workers up to GPU_PER_TASK, no more than it takes to give every
            worker a task. On the CPU the frames do not depend on it.
        method_params: a dict, or ``readers -> dict`` (options in input
            counts need the inputs' full scale).
        options: ``correct_sequences`` keywords (method, device, chunk_frames,
            pixel_type, compression, units, checkpoint_seconds, ...).

    Returns:
        BatchResult; a sequence whose input cannot be opened or whose task
        fails is a failure, the others finish.
    """
    from .correct import CorrectionSummary

    _require_distributed()
    _quiet_logs()
    if resume and overwrite:
        raise InputError("--resume continues the earlier run, --overwrite replaces it: give one of them")
    if (workers is None) == (scheduler is None):
        raise InputError("give one of --workers and --scheduler")
    plan = _Plan(inputs, outdir, open_input, overwrite, resume)
    if callable(method_params):
        method_params = method_params(list(plan.readers.values())) if plan.readers else {}
    base = {**options, "overwrite": overwrite, "resume": resume, "method_params": method_params}
    cluster, client = None, None
    try:
        client, cluster, n_workers = _start_client(workers, scheduler, base)
        plan.check_workers(client)
        groups = group_tasks(plan.readers, _per_task(client, per_task, options.get("device")), n_workers,
                             plan.recorded() if resume else None)
        plan.start()
        results, seconds = _run_tasks(client, plan, groups, base, dict(input_options or {}), progress)
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    summary = CorrectionSummary(options.get("method", "lms"), next((r["device"] for r in results.values()), "-"))
    summary.sequences = [results[k]["summary"] for k in sorted(results)]
    summary.seconds = seconds
    plan.finish()
    return BatchResult(summary, [f for _, f in sorted(plan.failures, key=lambda kf: kf[0])], n_workers, len(groups))


class _Plan:
    """The batch on the client: the inputs opened (an input that cannot be
    opened is a failure), their folders, and the checks and root manifest of
    the one-process batch."""

    def __init__(self, inputs, outdir, open_input, overwrite, resume):
        from .correct import output_folders

        self.inputs, self.outdir = inputs, outdir
        self.readers, self.failures = {}, []
        for k, path in enumerate(inputs):
            try:
                self.readers[k] = open_input(path)
            except (InputError, OSError) as exc:
                name = os.path.splitext(os.path.basename(path.rstrip("/")))[0]
                self.failures.append((k, SequenceFailure(name, "", _one_line(exc))))
        failed = {k: f.name for k, f in self.failures}
        self.named = [_Named(self.readers[k].name if k in self.readers else failed[k], p)
                      for k, p in enumerate(inputs)]
        self.folders = output_folders(self.named, outdir)
        for k, f in self.failures:
            f.output = self.folders[k]
        self.batch_root = len(inputs) > 1
        self.old_root = run_manifest.read_manifest(outdir) if self.batch_root else None
        self.overwrite = overwrite
        if overwrite or resume:
            return
        for k in self.readers:
            for name in (run_manifest.MANIFEST, "parameters.exr"):
                if os.path.exists(os.path.join(self.folders[k], name)):
                    raise InputError(f"{os.path.join(self.folders[k], name)} exists already (an earlier run): pass "
                                     "--resume to continue it or --overwrite to replace it")
        if self.old_root is not None:
            raise InputError(f"{os.path.join(outdir, run_manifest.MANIFEST)} exists already (an earlier run): pass "
                             "--resume to continue it or --overwrite to replace it")

    def check_workers(self, client) -> None:
        """Every worker can read the inputs and write the output root."""
        files = sorted({f for r in self.readers.values() for f in r.files})
        for address, problem in client.run(check_paths, files, os.path.abspath(self.outdir)).items():
            if problem:
                raise InputError(f"{problem} ({address})")

    def recorded(self) -> dict:
        """Per opened input, the batch members its folder's run.json names."""
        return {k: _recorded_members(self.folders[k]) for k in self.readers}

    def start(self) -> None:
        if self.batch_root:
            if self.overwrite and self.old_root is not None and self.old_root.get("kind") != "batch":
                run_manifest.remove_earlier_outputs(self.outdir, self.old_root, keep=set())  # a single run's
            self._write_root("incomplete")

    def finish(self) -> None:
        if self.batch_root:
            self._write_root("incomplete" if self.failures else "complete")

    def _write_root(self, status: str) -> None:
        members = [self.readers.get(k, n) for k, n in enumerate(self.named)]
        run_manifest.write_batch_manifest(self.outdir, members, self.folders, status)


def _per_task(client, per_task, device):
    """``per_task`` for ``group_tasks``: N, or for ``auto`` 1 on CPU workers and
    ``("auto", GPU_PER_TASK)`` when any worker runs its tasks on CUDA."""
    if per_task != "auto":
        return per_task
    if device is not None and str(device).startswith("cpu"):
        return 1
    devices = client.run(worker_device, device).values()
    return ("auto", GPU_PER_TASK) if any(str(d).startswith("cuda") for d in devices) else 1


def _start_client(workers, scheduler, options) -> tuple:
    """``(client, cluster or None, number of workers)``; a local cluster
    shares the CPU cores among its workers' EXR writers."""
    from distributed import Client

    cluster = None
    if scheduler is not None:
        client = _connect(scheduler)
    else:
        cluster, n = _local_cluster(workers)
        client = Client(cluster, set_as_default=False)
        if options.get("writer_threads") is None:
            options["writer_threads"] = max(2, (os.cpu_count() or 1) // n)
    n_workers = len(client.nthreads())
    if n_workers < 1:
        client.close()
        raise InputError(f"the Dask scheduler at {scheduler} has no workers: start some with `dask worker`")
    return client, cluster, n_workers


def _run_tasks(client, plan, groups, options, input_options, progress) -> tuple:
    """Submit one task per group of opened inputs and collect them as they
    complete: ``({index: member result}, seconds)``; failed members go to
    ``plan.failures``."""
    from distributed import as_completed

    token = uuid.uuid4().hex[:12]
    topic = f"{TOPIC}-{token}"
    bar = _BatchBar(sum(r.num_frames for r in plan.readers.values()), progress)
    client.subscribe_topic(topic, bar.on_event)
    futures, results = {}, {}
    start = time.perf_counter()
    try:
        for ks in groups:
            label = plan.readers[ks[0]].name + (f"+{len(ks) - 1}" if len(ks) > 1 else "")
            task = {"members": [{"input": plan.inputs[k], "folder": plan.folders[k], "name": plan.readers[k].name}
                                for k in ks],
                    "input_options": input_options, "token": token, "topic": topic, "key": label,
                    "progress": progress, "options": options}
            futures[client.submit(correct_group, task, key=f"nuc-warp-{label}-{token}", pure=False)] = ks
        for future in as_completed(futures, loop=client.loop):
            ks = futures[future]
            try:
                out = future.result()
            except Exception as exc:  # the task's workers died too often (KilledWorker), or it was cancelled
                line = _one_line(f"{type(exc).__name__}: {exc}", exc)
                out = {"results": [{"error": line} for _ in ks], "seconds": 0.0, "device": "-"}
            for k, member in zip(ks, out["results"]):
                name = plan.readers[k].name
                if "error" in member:
                    plan.failures.append((k, SequenceFailure(name, plan.folders[k], member["error"])))
                    bar.write(f"{name}: failed: {member['error']}")
                else:
                    results[k] = {**member, "device": out["device"]}
                    s = member["summary"]
                    bar.write(f"{name}: {s.frames_written}/{s.frames_in} frames done ({out['seconds']:.1f} s"
                              f"{f', a task of {len(ks)}' if len(ks) > 1 else ''})")
        seconds = time.perf_counter() - start
        time.sleep(EVENT_INTERVAL_S)  # the last progress events
        client.unsubscribe_topic(topic)
        return results, seconds
    except BaseException:  # Ctrl-C: no new task starts; a local cluster's workers are stopped by the caller
        for f in futures:
            f.cancel()
        raise
    finally:
        bar.close()


GPU_PER_TASK = 4  # --per-task auto on CUDA workers: sequences per task (per launch) at most


def parse_per_task(value: str) -> int | str:
    """``--per-task``: a positive count or ``auto``."""
    return _count_or_auto("--per-task", value)


def worker_device(device) -> str:
    """On a worker: the device its tasks run on (``--device`` or its default)."""
    from .correct import resolve_device

    _worker_setup()
    try:
        return str(resolve_device(device))
    except InputError:
        return "-"  # not present: the tasks fail with the reason


def group_tasks(plan_readers: dict, per_task, workers: int, recorded: dict | None = None) -> list:
    """The tasks of a batch: lists of input indices, each of one shape.

    ``per_task`` N: the same-shape sequences (in input order) in tasks of at
    most N, as even as can be; ``("auto", cap)``: at most ``cap`` and no more
    than it takes to give every worker a task. ``recorded`` (``--resume``):
    per index, the batch members its run.json names; a recorded group whose
    members are all here, of one shape and recording the same, runs as that
    group again (its checkpoint is the group's).
    """
    groups, taken = [], set()
    by_name = {r.name: k for k, r in plan_readers.items()}
    for k, members in sorted((recorded or {}).items()):
        if k in taken or not members or len(members) < 2:
            continue
        ks = [by_name.get(n) for n in members]
        if None in ks or taken & set(ks) or len({plan_readers[j].shape for j in ks}) != 1 \
                or any((recorded or {}).get(j) != members for j in ks):
            continue
        groups.append(ks)
        taken.update(ks)
    shapes = {}
    for k in sorted(plan_readers):
        if k not in taken:
            shapes.setdefault(plan_readers[k].shape, []).append(k)
    for ks in shapes.values():
        if isinstance(per_task, tuple):
            n = max(1, min(per_task[1], -(-len(ks) // max(1, workers))))
        else:
            n = per_task
        count = -(-len(ks) // n)
        sizes = [len(ks) // count + (1 if i < len(ks) % count else 0) for i in range(count)]
        at = 0
        for size in sizes:
            groups.append(ks[at:at + size])
            at += size
    return sorted(groups)


@dataclass
class _Named:
    """A stand-in reader for ``output_folders`` and the batch manifest."""

    name: str
    path: str = ""

