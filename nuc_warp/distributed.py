"""Batch correction on Dask: one task per sequence over many worker processes.

``correct_distributed`` runs each sequence of a batch as one Dask task on a
``LocalCluster`` of N worker processes (one thread each) or on an existing
cluster (``scheduler="tcp://HOST:8786"``). A task runs the single-sequence
path, ``correct_sequences([reader], OUT/<name>)``, so the folders, manifests
and frames are those of the single-process run (bit for bit on the CPU).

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

    def lines(self) -> list:
        lines = self.summary.lines()
        failed = [f"{f.name}: failed -> {f.output}: {f.error}" for f in self.failures]
        total = lines.pop()
        return lines + failed + [f"{total} ({self.workers} Dask worker(s)"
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


def parse_workers(value: str) -> int | str:
    """``--workers``: a positive count or ``auto``."""
    if value == "auto":
        return value
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise InputError(f"--workers must be a positive number or 'auto', got '{value}'")
    return n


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
    return SpecCluster(workers=specs, scheduler={"cls": Scheduler, "options": {"dashboard": False}},
                       silence_logs=40), workers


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

    def _send(self) -> None:
        self.worker.log_event(self.topic, {"name": self.name, "done": self.done})


def correct_one(spec: dict) -> dict:
    """One task: correct one sequence into its folder with the single-process
    driver. Returns ``{"summary": SequenceSummary}`` or ``{"error": line}``;
    a rerun (the marker of this batch is in the folder) resumes."""
    from distributed import get_worker

    from .correct import correct_sequences
    from .io import open_sequence

    _worker_setup()
    folder, options = spec["folder"], dict(spec["options"])
    marker = os.path.join(folder, _MARKER.format(token=spec["token"]))
    try:
        os.makedirs(folder, exist_ok=True)
        for name in os.listdir(folder):  # an earlier batch's, whose worker was stopped (Ctrl-C)
            if name.startswith(_MARKER.format(token="")) and name != os.path.basename(marker):
                os.remove(os.path.join(folder, name))
        has_manifest = os.path.exists(os.path.join(folder, run_manifest.MANIFEST))
        if os.path.exists(marker) or options["resume"]:  # a rerun, or --resume: continue the folder's run
            options["resume"] = has_manifest
            options["overwrite"] = options["overwrite"] and not has_manifest
        reader = open_sequence(spec["input"], **spec["input_options"])
        progress = _Progress(get_worker(), spec["topic"], spec["name"]) if spec["progress"] else False
        with open(marker, "w"):
            pass
        try:
            summary = correct_sequences([reader], folder, progress=progress, **options)
        finally:  # done or failed (a killed worker runs no finally: its marker stays for the rerun)
            if progress:
                progress.flush()
            os.remove(marker)
        return {"summary": summary.sequences[0], "seconds": summary.seconds, "device": summary.device}
    except InputError as exc:
        return {"error": _one_line(exc)}
    except OSError as exc:
        from .cli import _os_error_text

        return {"error": _one_line(_os_error_text(exc), exc)}
    except MemoryError:
        return {"error": "out of memory: use a smaller --chunk"}
    except Exception as exc:  # a bug: one line, like the CLI's
        return {"error": _one_line(f"internal error: {type(exc).__name__}: {exc}", exc)}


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
                        progress: bool = False, overwrite: bool = False, resume: bool = False,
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
        plan.start()
        results, seconds = _run_tasks(client, plan, base, dict(input_options or {}), progress)
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    summary = CorrectionSummary(options.get("method", "lms"), next((r["device"] for r in results.values()), "-"))
    summary.sequences = [results[k]["summary"] for k in sorted(results)]
    summary.seconds = seconds
    plan.finish()
    return BatchResult(summary, [f for _, f in sorted(plan.failures, key=lambda kf: kf[0])], n_workers)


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


def _run_tasks(client, plan, options, input_options, progress) -> tuple:
    """Submit one task per opened input and collect them as they complete:
    ``({index: task result}, seconds)``; failed tasks go to ``plan.failures``."""
    from distributed import as_completed

    token = uuid.uuid4().hex[:12]
    topic = f"{TOPIC}-{token}"
    bar = _BatchBar(sum(r.num_frames for r in plan.readers.values()), progress)
    client.subscribe_topic(topic, bar.on_event)
    futures, results = {}, {}
    start = time.perf_counter()
    try:
        for k, reader in sorted(plan.readers.items()):
            spec = {"input": plan.inputs[k], "input_options": input_options, "folder": plan.folders[k],
                    "name": reader.name, "token": token, "topic": topic, "progress": progress, "options": options}
            futures[client.submit(correct_one, spec, key=f"nuc-warp-{reader.name}-{token}", pure=False)] = k
        for future in as_completed(futures, loop=client.loop):
            k, name = futures[future], plan.readers[futures[future]].name
            try:
                out = future.result()
            except Exception as exc:  # the task's workers died too often (KilledWorker), or it was cancelled
                out = {"error": _one_line(f"{type(exc).__name__}: {exc}", exc)}
            if "error" in out:
                plan.failures.append((k, SequenceFailure(name, plan.folders[k], out["error"])))
                bar.write(f"{name}: failed: {out['error']}")
            else:
                results[k] = out
                s = out["summary"]
                bar.write(f"{name}: {s.frames_written}/{s.frames_in} frames done ({out['seconds']:.1f} s)")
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


@dataclass
class _Named:
    """A stand-in reader for ``output_folders`` and the batch manifest."""

    name: str
    path: str = ""

