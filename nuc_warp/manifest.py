"""The run manifest (``run.json``) and checkpoints behind ``--resume``.

Every output folder of ``nuc-warp correct`` holds ``run.json``: what went in
(each input file's path, size and mtime, or a digest of a long list), the
method and its parameters, the output encoding, and the status. It says
``incomplete`` from before the first frame is written until every frame and
``parameters.exr`` are on disk, then ``complete``; a failed run leaves it
``incomplete`` with the error and how far the run got (``frames_written``
counts the frames present contiguously from frame 0; later ones may exist).

A checkpoint (``.nuc-warp-checkpoint-<group>.npz`` in the output folder, a
batch's root folder; one per batch group of same-shape sequences) holds the
estimator's state, the frame index it belongs to and the roughness sums. It is saved only once every frame
before that index is on disk, so resuming from it and rewriting the frames
from there on gives the uninterrupted run's output. Both files are written
atomically (temporary file, fsync, rename): a kill leaves the old or the new
version, never a torn one.

An input without files (an in-memory ``ArrayReader``) is identified by its
name, shape, dtype and full scale only: ``--resume`` cannot tell if its
content changed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import time
import uuid

import numpy as np

from . import __version__
from .errors import InputError
from .exr import frame_name

MANIFEST = "run.json"
FORMAT = 1
LIST_FILES = 64  # inputs of more files are recorded by count and digest only
# the temporary files of a killed run: write_exr's and write_atomic's (run.json, checkpoints); remove_stale_temporaries
_TEMPORARY = re.compile(r"\.(?P<name>.+?)(?:\.(?P<partial_pid>\d+))?\.partial\.exr"
                        rf"|\.(?:{re.escape(MANIFEST)}|\.nuc-warp-checkpoint-\d+\.npz)\.(?P<tmp_pid>\d+)\.tmp")

log = logging.getLogger(__name__)


def checkpoint_name(group: int) -> str:
    """File name of batch group ``group``'s checkpoint."""
    return f".nuc-warp-checkpoint-{group}.npz"


def write_atomic(path: str, write) -> None:
    """Write ``path`` through ``write(fileobj)`` under a temporary name in the
    same folder, fsync it, then rename it into place."""
    folder, name = os.path.split(path)
    tmp = os.path.join(folder, f".{name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:  # name the file: a full disk mid-write raises an error without one
        if exc.filename is not None and exc.errno is not None:
            raise
        raise OSError(exc.errno, exc.strerror or str(exc), path) from exc
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    try:  # make the rename itself durable
        fd = os.open(folder or ".", os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def remove_stale_temporaries(folder: str) -> list:
    """Remove the temporary files that an earlier, killed run left in
    ``folder``; the writers remove their own unless killed by SIGKILL.
    Returns the paths removed.

    The one rule for every temporary file of nuc-warp: a file is removed when
    its name is one a writer gives its temporary file and the writer named in
    it is not running. The names are ``write_exr``'s
    ``.<name>.<pid>.partial.exr`` (and ``.<name>.partial.exr``, from before
    pids were in the name: no writer of it is running) and ``write_atomic``'s
    ``.<name>.<pid>.tmp`` for ``run.json`` and the checkpoints. A file whose
    pid is a live process, this one included, is kept: that run may still
    rename it into place (a dead writer's pid taken again by another process
    keeps its file too, until that process ends). Anything else, and a link
    or folder of such a name, is left alone.
    """
    removed = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        m = _TEMPORARY.fullmatch(name)
        if m is None:
            continue
        pid = m.group("partial_pid") or m.group("tmp_pid")
        path = os.path.join(folder, name)
        if (pid and _process_alive(int(pid))) or not os.path.isfile(path) or os.path.islink(path):
            continue
        try:
            os.remove(path)
            removed.append(path)
        except FileNotFoundError:
            pass
    if removed:
        log.info("removed %d stale temporary file(s) in %s", len(removed), folder)
    return removed


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return not _zombie(pid)


def _zombie(pid: int) -> bool:
    """A process killed but not yet reaped by its parent (Linux /proc; False
    elsewhere): it holds no files open and renames nothing, so its temporary
    files are stale, e.g. those of a Dask worker killed a moment ago."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] == b"Z"
    except (OSError, IndexError):
        return False


def write_manifest(folder: str, manifest: dict) -> None:
    text = json.dumps(manifest, indent=1, sort_keys=False, default=_json_default) + "\n"
    write_atomic(os.path.join(folder, MANIFEST), lambda f: f.write(text.encode()))


def read_manifest(folder: str) -> dict | None:
    """The manifest of ``folder``, or None when it has none."""
    path = os.path.join(folder, MANIFEST)
    if not os.path.isfile(path):
        return None
    try:
        with open(path, encoding="utf-8") as f:
            manifest = json.load(f)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable nuc-warp manifest ({exc})") from None
    if not isinstance(manifest, dict) or "nuc_warp" not in manifest:
        raise InputError(f"{path}: not a nuc-warp manifest")
    return manifest


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (tuple, set)):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _plain(value):
    """``value`` as it reads back from JSON (tuples become lists, ...)."""
    return json.loads(json.dumps(value, default=_json_default))


def input_record(reader) -> dict:
    """What identifies a reader's input: its files (path, size, mtime), shape,
    dtype and full scale."""
    files = []
    for path in reader.files:
        st = os.stat(path)
        files.append({"path": path, "size": st.st_size, "mtime_ns": st.st_mtime_ns})
    digest = hashlib.sha256()
    for f in files:
        digest.update(f"{f['path']}\0{f['size']}\0{f['mtime_ns']}\n".encode("utf-8", "surrogateescape"))
    record = {"path": os.path.abspath(reader.path) if reader.files else reader.path, "name": reader.name,
              "shape": list(reader.shape), "dtype": str(np.dtype(reader.dtype)), "full_scale": float(reader.full_scale),
              "num_files": len(files), "digest": digest.hexdigest()}
    record["files"] = files if len(files) <= LIST_FILES else files[:1] + files[-1:]
    return record


def new_manifest(*, reader, folder: str, group: int, members: list, method: str, parameters: dict, units: str,
                 pixel_type: str, compression: str, chunk_frames: int, device: str, digits: int) -> dict:
    """The manifest of a run starting now (status ``incomplete``)."""
    now = _now()
    return {
        "nuc_warp": {"version": __version__, "format": FORMAT},
        "kind": "sequence",
        "run_id": uuid.uuid4().hex,
        "status": "incomplete",
        "started": now,
        "updated": now,
        "device": device,
        "input": input_record(reader),
        "method": method,
        "parameters": _plain(parameters),
        "chunk_frames": int(chunk_frames),
        "units": units,
        "full_scale": float(reader.full_scale),
        "output": {"pixel_type": pixel_type, "compression": compression, "frames": f"frame_%0{digits}d.exr",
                   "digits": int(digits), "parameters": "parameters.exr"},
        "batch": {"group": int(group), "members": list(members)},
        "frames_in": int(reader.num_frames),
        "frames_written": 0,
        "checkpoint": None,
    }


# what must match for --resume, in the order differences are reported
_RESUME_KEYS = (("input", "path"), ("input", "shape"), ("input", "dtype"), ("input", "num_files"),
                ("input", "digest"), ("full_scale",), ("method",), ("parameters",), ("units",),
                ("output", "pixel_type"), ("output", "compression"), ("chunk_frames",), ("batch", "members"))


def check_resumable(old: dict, new: dict, folder: str) -> None:
    """Raise InputError naming the first difference between the earlier run's
    manifest ``old`` and this run's ``new`` that forbids resuming."""
    if old.get("nuc_warp", {}).get("format") != FORMAT:
        raise InputError(f"cannot resume {folder}: its run.json is of another nuc-warp manifest format")
    if old.get("kind") != "sequence":
        raise InputError(f"cannot resume {folder}: its run.json is of a batch run, not of one sequence; resume "
                         "with the batch's inputs")
    for keys in _RESUME_KEYS:
        a, b = old, _plain(new)
        for k in keys:
            a = a.get(k) if isinstance(a, dict) else None
            b = b.get(k) if isinstance(b, dict) else None
        if a != b:
            what = ".".join(keys)
            if keys == ("input", "digest"):
                raise InputError(f"cannot resume {folder}: the input files changed since the earlier run "
                                 f"({_changed_file(old['input'], new['input'])}); pass --overwrite to start again")
            if keys == ("parameters",):
                diff = sorted(k for k in set(a or {}) | set(b or {}) if (a or {}).get(k) != (b or {}).get(k))
                what = "parameters " + ", ".join(f"{k} (run.json {(a or {}).get(k)!r}, now {(b or {}).get(k)!r})"
                                                 for k in diff)
                raise InputError(f"cannot resume {folder}: {what} differ from the earlier run; "
                                 "run with the same options or pass --overwrite")
            raise InputError(f"cannot resume {folder}: {what} differs (run.json: {_short(a)}, now: {_short(b)}); "
                             "run with the same inputs and options or pass --overwrite")


def _changed_file(old: dict, new: dict) -> str:
    before = {f["path"]: f for f in old.get("files", [])}
    for f in new.get("files", []):
        g = before.get(f["path"])
        if g is None:
            return f"{f['path']} is new"
        if g["size"] != f["size"]:
            return f"{f['path']} changed size"
        if g["mtime_ns"] != f["mtime_ns"]:
            return f"{f['path']} was modified"
    return "the file list or a file's size or mtime changed"


def _short(value) -> str:
    text = json.dumps(value, default=_json_default)
    return text if len(text) <= 60 else text[:57] + "..."


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def earlier_frames(manifest: dict) -> list:
    """Names of every frame the run of ``manifest`` may have written."""
    digits = int(manifest.get("output", {}).get("digits", 6))
    return [frame_name(k, digits) for k in range(int(manifest.get("frames_in", 0)))]


def missing_outputs(folder: str, manifest: dict) -> list:
    """The frames and ``parameters.exr`` of a run whose ``manifest`` says
    ``complete`` that are no longer in ``folder`` (deleted since)."""
    names = earlier_frames(manifest)[:int(manifest.get("frames_written", 0))] + ["parameters.exr"]
    return [name for name in names if not os.path.isfile(os.path.join(folder, name))]


def remove_earlier_outputs(folder: str, manifest: dict, keep: set) -> int:
    """``--overwrite``: remove the earlier run's frames, parameters.exr and
    checkpoint (named by its manifest of one sequence) that are not in
    ``keep``; nothing else. Returns how many files were removed."""
    if manifest.get("kind") != "sequence":
        return 0
    names = earlier_frames(manifest) + ["parameters.exr"]
    group = manifest.get("batch", {}).get("group")
    if group is not None:
        names.append(checkpoint_name(int(group)))
    removed = 0
    for name in names:
        path = os.path.join(folder, name)
        if name in keep or not os.path.isfile(path) or os.path.islink(path):
            continue
        os.remove(path)
        removed += 1
    return removed


def write_batch_manifest(outdir: str, readers: list, folders: list, status: str) -> None:
    """The batch's root ``run.json``: its sequences, their folders and the
    batch's status (each sequence's own run.json holds the details)."""
    write_manifest(outdir, {
        "nuc_warp": {"version": __version__, "format": FORMAT}, "kind": "batch", "status": status,
        "updated": _now(),
        "sequences": [{"name": r.name, "folder": os.path.relpath(f, outdir), "input": r.path}
                      for r, f in zip(readers, folders)]})


def save_checkpoint(path: str, *, run_id: str, stop: int, state: dict, rough_raw, rough_corr,
                    members: list) -> None:
    """Save a checkpoint atomically: estimator ``state`` (``state_dict``) after
    frame ``stop - 1``, and the roughness sums of frames [0, stop)."""
    arrays = {f"state/{k}": np.asarray(v) for k, v in state.items() if v is not None}
    meta = {"run_id": run_id, "stop": int(stop), "members": list(members),
            "none": sorted(k for k, v in state.items() if v is None),
            "scalars": sorted(k for k, v in state.items() if not isinstance(v, np.ndarray))}
    arrays["rough_raw"] = np.asarray(rough_raw, np.float64)
    arrays["rough_corr"] = np.asarray(rough_corr, np.float64)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    write_atomic(path, lambda f: np.savez(f, **arrays))


def load_checkpoint(path: str, run_id: str, members: list) -> dict | None:
    """A checkpoint of run ``run_id`` (dict: stop, state, rough_raw,
    rough_corr), or None when there is none; raises InputError when the file
    belongs to another run or cannot be read."""
    if not os.path.isfile(path):
        return None
    try:
        with np.load(path) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            state = {}
            for key in z.files:
                if key.startswith("state/"):
                    name = key[len("state/"):]
                    value = z[key]
                    state[name] = value.item() if name in meta["scalars"] else value
            state.update({k: None for k in meta["none"]})
            rough_raw, rough_corr = z["rough_raw"], z["rough_corr"]
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"{path}: unreadable checkpoint ({exc}); pass --overwrite to start again") from None
    if meta["run_id"] != run_id or meta["members"] != list(members):
        raise InputError(f"{path}: checkpoint of another run than run.json's; pass --overwrite to start again")
    return {"stop": meta["stop"], "state": state, "rough_raw": rough_raw, "rough_corr": rough_corr}


class CheckpointClock:
    """Decides when a checkpoint is due: every ``seconds`` of run time (0:
    after every chunk). With ``seconds`` > 0 the interval also stretches to
    ``OVERHEAD_FACTOR`` times the last save's duration, so that saving a large
    state (a big batch, RLS's P) costs at most ~5 % of the run."""

    OVERHEAD_FACTOR = 20.0

    def __init__(self, seconds: float = 5.0):
        if not seconds >= 0:
            raise InputError(f"checkpoint interval must be >= 0 seconds, got {seconds}")
        self.seconds = float(seconds)
        self.last = time.monotonic()
        self.save_seconds = 0.0

    def due(self) -> bool:
        now = time.monotonic()
        interval = max(self.seconds, self.OVERHEAD_FACTOR * self.save_seconds) if self.seconds else 0.0
        if now - self.last >= interval:
            self.last = now
            return True
        return False

    def saved(self, seconds: float) -> None:
        """A save (checkpoint and manifests) took ``seconds``."""
        self.save_seconds = seconds


class GroupRecord:
    """The manifests and checkpoint of one batch group of a run (the
    ``checkpoint`` object of ``pipeline.run_chunks``).

    Args:
        folders, manifests: per batch member, its output folder and manifest
            (already written once, status ``incomplete``).
        checkpoint_path: the group's checkpoint file.
        clock: a ``CheckpointClock``.
        restored: the checkpoint this run resumes from (``load_checkpoint``), or None.
    """

    def __init__(self, folders: list, manifests: list, checkpoint_path: str, clock: CheckpointClock,
                 restored: dict | None = None):
        self.folders, self.manifests = folders, manifests
        self.checkpoint_path = checkpoint_path
        self.clock = clock
        self.restored = restored
        self.start = restored["stop"] if restored else 0
        self.members = manifests[0]["batch"]["members"]
        self.run_id = manifests[0]["run_id"]
        self._done = [set() for _ in folders]  # frames written by this run, per member
        self._prefix = [self.start] * len(folders)  # frames present contiguously from 0
        self._sums = {}  # stop -> roughness sums after the chunk ending there
        self._due = set()

    def wrote(self, member: int, index: int) -> None:
        """Frame ``index`` of ``member`` is on disk (called from writer threads)."""
        self._done[member].add(index)

    def prefix(self, member: int) -> int:
        """Frames on disk contiguously from frame 0."""
        p, done = self._prefix[member], self._done[member]
        while p in done:
            done.discard(p)
            p += 1
        self._prefix[member] = p
        return p

    def due(self, stop: int) -> bool:
        if self.clock.due():
            self._due.add(stop)
            return True
        return False

    def chunk_sums(self, stop: int, rough_raw, rough_corr) -> None:
        """The roughness sums of frames [0, stop), kept where a checkpoint is due."""
        if stop in self._due:
            self._due.discard(stop)
            self._sums[stop] = (np.array(rough_raw), np.array(rough_corr))

    def save(self, stop: int, state: dict) -> None:
        t0 = time.monotonic()
        rough_raw, rough_corr = self._sums.pop(stop)
        save_checkpoint(self.checkpoint_path, run_id=self.run_id, stop=stop, state=state, rough_raw=rough_raw,
                        rough_corr=rough_corr, members=self.members)
        for b, (folder, manifest) in enumerate(zip(self.folders, self.manifests)):
            manifest["checkpoint"] = {"file": os.path.relpath(self.checkpoint_path, folder), "frame": int(stop)}
            manifest["frames_written"] = self.prefix(b)
            manifest["updated"] = _now()
            write_manifest(folder, manifest)
        self.clock.saved(time.monotonic() - t0)

    def failed(self, exc: BaseException) -> None:
        """Record how far the run got; the manifests stay ``incomplete``. A
        manifest that cannot be written (disk full) keeps its last version."""
        for b, (folder, manifest) in enumerate(zip(self.folders, self.manifests)):
            manifest["frames_written"] = self.prefix(b)
            text = str(exc).strip()
            manifest["error"] = f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__
            manifest["updated"] = _now()
            try:
                write_manifest(folder, manifest)
            except OSError:
                pass
        m = self.manifests[0]
        where = f"checkpoint at frame {m['checkpoint']['frame']}" if m["checkpoint"] else "no checkpoint yet"
        # a note on the exception, not a log line: the CLI prints both on its one error line
        # a bad input (a NaN frame, a correction that diverged) stops a resumed run again at the same frame
        fix = "once its cause is fixed, " if isinstance(exc, InputError) else ""
        note = (f"{', '.join(self.folders)}: run incomplete, {min(self.prefix(b) for b in range(len(self.folders)))} "
                f"of {m['frames_in']} frames written ({where}); {fix}the same command with --resume continues it")
        try:
            exc.add_note(note)
        except AttributeError:  # Python 3.10
            exc.__notes__ = [*getattr(exc, "__notes__", []), note]

    def complete(self, infos: list) -> None:
        """Every frame and parameters.exr are on disk: status ``complete`` (the
        checkpoint is no longer needed)."""
        for folder, manifest, info in zip(self.folders, self.manifests, infos):
            manifest.update(status="complete", frames_written=info.frames_written, checkpoint=None, updated=_now(),
                            roughness={"raw": info.roughness_raw, "corrected": info.roughness_corrected},
                            invalid_pixels=info.invalid_pixels)
            if info.irradiance_range is not None:  # the statistical and Kalman methods
                manifest["irradiance_range"] = list(info.irradiance_range)
            if getattr(info, "kalman_model", None) is not None:  # --model-from adaptive: the model at the end
                manifest["kalman_model"] = dict(info.kalman_model)
            manifest.pop("error", None)
            write_manifest(folder, manifest)
        if os.path.exists(self.checkpoint_path):
            os.remove(self.checkpoint_path)
