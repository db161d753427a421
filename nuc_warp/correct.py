"""The correction driver: reader -> device -> estimator -> EXR writer.

``correct_sequences`` corrects one or more sequences; sequences of the same
shape (T, H, W) run together as one batch (one kernel launch per frame for the
whole batch). Everything that can be checked is checked before the first
output is written: input files, their shapes, float data for NaN/Inf, output
targets (never an input file, by real path), the device, and that the output
folder can be created and written (a probe file).
"""

from __future__ import annotations

import logging
import os
import re
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from . import __version__
from . import manifest as run_manifest
from .errors import InputError
from .exr import HALF_MAX, PIXEL_TYPES, FrameWriter, _attribute_value, check_compression, check_targets, write_exr
from .io import check_utf8_path
from .kalman import KalmanEstimator, resolve_parameters as kalman_parameters
from .lms import LMSEstimator
from .pipeline import run_chunks
from .rls import RLSEstimator
from .statistical import StatisticalEstimator

ESTIMATORS = {"lms": LMSEstimator, "rls": RLSEstimator, "statistical": StatisticalEstimator,
              "kalman": KalmanEstimator}
UNITS = ("counts", "normalized")
_DEVICE_NAME = re.compile(r"cpu|cuda(?::(\d+))?")

log = logging.getLogger(__name__)

# Corrected counts may exceed the full scale (a gain correction above 1): half
# output is the default only while twice the full scale stays within half.
HALF_HEADROOM = 2.0
# a NUC removes fixed-pattern noise: corrected frames much rougher than the raw
# ones mean wrong parameters (an irradiance range that misses the data, ...)
ROUGHER_WARNING = 1.5
INVALID_WARNING = 0.1  # the summary warns when more of a frame's pixels than this have no valid gain


def default_device() -> str:
    """``cuda:0`` when a CUDA device is present, else ``cpu``."""
    wp.init()
    return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"


def resolve_device(device=None) -> wp.Device:
    """The Warp device for ``device`` (None: ``default_device``): ``cpu``,
    ``cuda`` (the current CUDA device) or ``cuda:N``.

    Raises:
        InputError: an unknown name, or a CUDA device that is not present.
    """
    if isinstance(device, wp.Device):
        return device
    if device is None:
        return wp.get_device(default_device())
    name = str(device).strip().lower()
    m = _DEVICE_NAME.fullmatch(name)
    if m is None:
        raise InputError(f"unknown device '{device}': expected cpu, cuda or cuda:N")
    wp.init()
    if name != "cpu":
        count = wp.get_cuda_device_count()
        if count == 0:
            raise InputError(f"device {name}: no CUDA device is present (no GPU or no CUDA driver): "
                             f"use --device cpu")
        if m.group(1) is not None and int(m.group(1)) >= count:
            raise InputError(f"device {name} is not present: this machine has {count} CUDA device(s), "
                             f"cuda:0 to cuda:{count - 1}")
    return wp.get_device(name)


def probe_output_folder(folder: str) -> None:
    """Check that ``folder`` can be created and written, before any output:
    create it (and missing parents), write and remove a probe file, then
    remove again the folders it created (a failed later check leaves nothing).

    Raises:
        InputError: a file is in the way, the folder is read-only, the disk
            is full, or the name is not valid UTF-8.
    """
    check_utf8_path(folder, "output folder")
    path = os.path.normpath(folder)
    missing = []
    existing = path
    while not os.path.exists(existing):
        missing.append(existing)
        existing = os.path.dirname(existing) or "."
    if not os.path.isdir(existing):
        where = "is a file" if existing == path else f"is below {existing}, a file"
        raise InputError(f"output folder {folder} {where}, not a folder: choose another output folder")
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, f".nuc-warp-probe.{os.getpid()}")
        try:
            with open(probe, "wb") as f:
                f.write(bytes(4096))
                f.flush()
                os.fsync(f.fileno())
        finally:
            if os.path.exists(probe):
                os.remove(probe)
    except OSError as exc:
        raise InputError(f"output folder {folder} is not writable: {exc.strerror or exc}") from None
    finally:
        for d in missing:  # deepest first
            try:
                os.rmdir(d)
            except OSError:
                pass


COMPILE_NOTICE = "compiling kernels (first run only) ..."
SLOW_LOAD_SECONDS = 2.0  # a load this long compiled something (when the cache could not be read)


def kernel_modules(method: str) -> tuple:
    """The Warp modules a run of ``method`` launches: the estimator's, the
    roughness sums (metrics) and the pipeline's normalisation (parameters)."""
    from .kernels import parameters, roughness

    return tuple(dict.fromkeys(ESTIMATORS[method].kernel_modules + (roughness, parameters)))


def in_kernel_cache(module, device) -> bool | None:
    """Whether Warp has ``module`` compiled for ``device`` (loaded in this
    process, or its binary in ``wp.config.kernel_cache_dir``); None when
    this Warp's internals cannot tell (they are not a public API)."""
    try:
        from warp._src.context import _resolve_launch_block_dim

        m = wp.get_module(module.__name__)
        # the variant wp.load_module loads: a CPU launch's block_dim, else the module's
        block_dim = _resolve_launch_block_dim(device, None if device.is_cpu else m.options["block_dim"])
        if (device.context, block_dim) in m.execs:
            return True
        folder = os.path.join(wp.config.kernel_cache_dir, m.get_module_identifier(block_dim=block_dim))
        return os.path.exists(os.path.join(folder, m._get_compile_output_name(device, block_dim=block_dim)))
    except Exception:  # noqa: BLE001 - any change of Warp's internals: unsure
        return None


def load_kernels(modules, device, notice: bool = True) -> None:
    """Load ``modules`` on ``device`` now (compiling what the kernel cache
    lacks), so that a progress bar started afterwards times frames, not the
    compiler. With ``notice``, say so on stderr first when some module is not
    in the cache; if the cache cannot be read, only after a slow load."""
    cached = [in_kernel_cache(m, device) for m in modules]
    if notice and False in cached:
        print(COMPILE_NOTICE, file=sys.stderr, flush=True)
    start = time.perf_counter()
    for module in modules:
        wp.load_module(module, device=device)
    seconds = time.perf_counter() - start
    if notice and None in cached and False not in cached and seconds > SLOW_LOAD_SECONDS:
        print(f"compiled kernels in {seconds:.0f} s (first run only)", file=sys.stderr, flush=True)


def make_estimator(method: str, batch: int, height: int, width: int, device, **params):
    """An estimator by name (``lms``, ...) with its parameters."""
    if method not in ESTIMATORS:
        raise InputError(f"unknown method '{method}': expected one of {', '.join(sorted(ESTIMATORS))}")
    cls = ESTIMATORS[method]
    if method == "kalman" and "adapt_every" in params:  # --model-from adaptive (kalman.resolve_parameters)
        from .kalman_adaptive import AdaptiveKalmanEstimator as cls
    try:
        return cls(batch, height, width, device, **params)
    except TypeError as exc:
        raise InputError(f"bad parameter for method '{method}': {exc}") from None


@dataclass
class SequenceSummary:
    """What happened to one input sequence."""

    name: str
    output: str
    frames_in: int
    frames_written: int = 0
    roughness_raw: float = 0.0
    roughness_corrected: float = 0.0
    invalid_pixels: int | None = None
    image_pixels: int = 0  # H * W: what invalid_pixels is a part of
    note: str = ""  # e.g. how a resumed run started
    frames_processed: int | None = None  # frames corrected by this run (fewer when resumed); None: frames_in
    full_scale: float = 1.0
    full_scale_source: str = ""
    pixel_type: str = "half"
    pixel_type_reason: str = ""  # why float was chosen by default ("" when given)
    clamped_pixels: int = 0  # half output: pixels clamped to +-HALF_MAX
    irradiance_range: list | None = None  # statistical, kalman: [Tmin, Tmax] of this sequence (given or estimated)
    kalman_model: dict | None = None  # --model-from adaptive: the model in force at the end and its refits


@dataclass
class CorrectionSummary:
    """Totals of a ``correct_sequences`` run."""

    method: str
    device: str
    sequences: list = field(default_factory=list)
    seconds: float = 0.0

    @property
    def frames_in(self) -> int:
        return sum(s.frames_in for s in self.sequences)

    @property
    def frames_written(self) -> int:
        return sum(s.frames_written for s in self.sequences)

    @property
    def frames_processed(self) -> int:
        """Frames corrected by this run: a resumed run skips those before its
        checkpoint, a run found complete already corrects none."""
        return sum(s.frames_in if s.frames_processed is None else s.frames_processed for s in self.sequences)

    @property
    def frames_per_second(self) -> float:
        return self.frames_processed / self.seconds if self.seconds > 0 else 0.0

    def lines(self) -> list:
        out = []
        for s in self.sequences:
            invalid = "" if s.invalid_pixels is None else f"; {s.invalid_pixels} pixel(s) without a valid gain"
            note = f" ({s.note})" if s.note else ""
            scale = f"; full scale {s.full_scale:.6g} from the data" if s.full_scale_source == "data" else ""
            pixels = f"; float EXR ({s.pixel_type_reason})" if s.pixel_type_reason else ""
            clamped = f"; {s.clamped_pixels} pixel(s) clamped to the half range +-{HALF_MAX:g}" \
                if s.clamped_pixels else ""
            if s.kalman_model is not None:
                failed = s.kalman_model["refit_failures"]
                note += (f"; kalman model refitted {s.kalman_model['refits']} time(s)"
                         + (f", {failed} refit(s) failed and kept the model" if failed else ""))
            warnings = ""
            if s.kalman_model is not None and s.kalman_model["refits"] == 0:
                warnings = ("; WARNING: no refit of the Kalman model succeeded, so the filter kept its prior: the "
                            "frames are the causal statistical method's (last failure: "
                            f"{s.kalman_model['last_failure'] or 'none'})")
            # e.g. --tmin/--tmax that miss the data; a flat raw sequence (roughness 0) has nothing to compare
            if s.roughness_raw > 0 and s.roughness_corrected > ROUGHER_WARNING * s.roughness_raw:
                warnings += (f"; WARNING: the corrected frames are {s.roughness_corrected / s.roughness_raw:.3g}x as "
                           f"rough as the raw ones: check the method's parameters")
            if s.invalid_pixels and s.image_pixels and s.invalid_pixels > INVALID_WARNING * s.image_pixels:
                warnings += (f"; WARNING: {s.invalid_pixels / s.image_pixels:.0%} of the pixels have no valid gain "
                            f"in the last block (its variance does not exceed the read noise: a static scene, a "
                            f"short last block or an irradiance range that misses the data?), so they keep the "
                            f"previous estimate (the Kalman filter: its prediction)")
            out.append(f"{s.name}: {s.frames_written}/{s.frames_in} frames -> {s.output}{note}; mean roughness "
                       f"raw {s.roughness_raw:.5f} corrected {s.roughness_corrected:.5f}{invalid}{scale}{pixels}"
                       f"{clamped}{warnings}")
        processed = self.frames_processed
        this_run = "" if processed == self.frames_in else f" ({processed} corrected by this run)"
        rate = f", {self.frames_per_second:.1f} frames/s" if processed else ""
        out.append(f"{self.method} on {self.device}: {self.frames_in} frames in, {self.frames_written} written"
                   f"{this_run}, {self.seconds:.2f} s{rate}")
        return out


def output_folders(readers: list, outdir: str) -> list:
    """One folder per sequence: ``outdir`` itself for a single sequence, else
    ``outdir/<name>`` (names must then be unique)."""
    if len(readers) == 1:
        return [outdir]
    names = [r.name for r in readers]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise InputError(f"several inputs are named {dupes[0]!r}: outputs would collide; rename them")
    return [os.path.join(outdir, n) for n in names]


def output_pixel_type(reader, units: str, pixel_type: str | None = None) -> tuple:
    """The EXR pixel type of a sequence's frames and why, ``(type, reason)``.

    Given ``half`` or ``float``, that (reason ""). By default half, except
    float for float input (its precision is unknown: half keeps 11 bits, 0.25 K
    steps at 300 K) and for counts whose full scale times HALF_HEADROOM exceeds
    half's largest value (16-bit counts near full scale would become +Inf).
    """
    if pixel_type is not None:
        if pixel_type not in PIXEL_TYPES:
            raise InputError(f"pixel type must be one of {PIXEL_TYPES}, got '{pixel_type}'")
        return pixel_type, ""
    if reader.dtype.kind == "f":
        return "float", "float input"
    if units == "counts" and reader.full_scale * HALF_HEADROOM > HALF_MAX:
        return "float", f"counts up to {HALF_HEADROOM:g} x full scale {reader.full_scale:g} exceed half's {HALF_MAX:g}"
    return "half", ""


def correct_sequences(readers: list, outdir: str, *, method: str = "lms", device=None,
                      method_params: dict | None = None, chunk_frames: int = 32, pixel_type: str | None = None,
                      compression: str = "zip", allow_lossy: bool = False, units: str = "counts",
                      overwrite: bool = False, progress: bool = False, writer_threads: int | None = None,
                      use_graphs: bool = True, resume: bool = False,
                      checkpoint_seconds: float = 5.0, folders: list | None = None) -> CorrectionSummary:
    """Correct sequences and write one EXR per frame plus a parameter map.

    Args:
        readers: open ``FrameReader``s.
        outdir: output folder (see ``output_folders``); may not be the folder
            of an input.
        method: estimator name; ``method_params`` its keyword parameters.
        device: Warp device (default: CUDA when present, else CPU).
        chunk_frames: frames read, copied and corrected per chunk; memory is
            bounded by the pipeline's rings (8 buffers of one chunk of the
            batch, each capped at 128 MB), not by the sequence length.
        pixel_type, compression, allow_lossy: EXR encoding; pixel type
            ``half``, ``float`` or None (per sequence, ``output_pixel_type``).
            Half frames are clamped to +-HALF_MAX (counted in the summary),
            so no frame holds an Inf.
        units: ``counts`` (corrected * full scale) or ``normalized``.
        overwrite: replace existing outputs; the frames of the earlier run
            in a folder (named by its run.json) that this run does not
            rewrite are removed, other files are never touched.
        progress: show a tqdm progress bar with frames/s; or an object with
            ``update(n)``, told of every frame written (from writer threads).
        writer_threads: EXR encoder threads (default: the CPU count, >= 2).
        use_graphs: on CUDA, replay each full chunk from a CUDA graph where
            the method allows it (LMS with an even chunk, RLS).
        resume: continue the interrupted run in ``outdir`` from its last
            checkpoint (inputs and options must match its run.json); a
            sequence whose run.json says complete is left as it is.
        checkpoint_seconds: run time between two checkpoints (0: every chunk).
        folders: each sequence's output folder instead of ``outdir/<name>``
            (a group of a distributed batch): ``outdir`` then holds only the
            checkpoints and no batch run.json.

    Writes, per sequence: ``frame_NNNNNN.exr`` (one channel Y) and
    ``parameters.exr`` (channels gain, offset: the detector a and b in force
    after the last frame, b in output units; the statistical method adds
    ``invalid``, 1 where the last block gave no valid gain), and ``run.json``
    (see nuc_warp/manifest.py), ``complete`` once all of them are on disk.
    """
    if not readers:
        raise InputError("no input sequence")
    if units not in UNITS:
        raise InputError(f"units must be one of {UNITS}, got '{units}'")
    compression = check_compression(compression, allow_lossy)
    if chunk_frames < 1:
        raise InputError(f"chunk size must be >= 1 frame, got {chunk_frames}")
    if writer_threads is not None and writer_threads < 1:
        raise InputError(f"writer threads must be >= 1, got {writer_threads}")
    if resume and overwrite:
        raise InputError("--resume continues the earlier run, --overwrite replaces it: give one of them")
    clock = run_manifest.CheckpointClock(checkpoint_seconds)
    device = resolve_device(device)
    method_params = dict(method_params or {})
    own_folders = folders is None
    folders = output_folders(readers, outdir) if own_folders else list(folders)
    if len(folders) != len(readers):
        raise ValueError(f"{len(readers)} sequences but {len(folders)} folders")
    protected = [f for r in readers for f in r.files]
    real_outputs = {os.path.realpath(fo) for fo in folders + [outdir]}
    for r in readers:  # real paths: a symlink to the input folder is the input folder
        input_dirs = {os.path.dirname(os.path.realpath(f)) for f in r.files}
        if real_outputs & input_dirs:
            raise InputError(f"output folder {outdir} is the folder of input {r.path}: choose another one")

    writers = []
    pixel_types = [output_pixel_type(r, units, pixel_type) for r in readers]
    for r, folder, (ptype, _) in zip(readers, folders, pixel_types):
        attrs = {"nucwarp:source": os.path.abspath(r.path), "nucwarp:method": method,
                 "nucwarp:parameters": method_params, "nucwarp:version": __version__,
                 "nucwarp:units": units, "nucwarp:full_scale": r.full_scale,
                 "nucwarp:full_scale_source": r.full_scale_source}
        w = FrameWriter(folder, r.num_frames, pixel_type=ptype, compression=compression, attributes=attrs,
                        overwrite=overwrite or resume)  # resume: rewrites its own frames from the checkpoint on
        w.check(protected)
        check_targets([os.path.join(folder, "parameters.exr")], protected)
        if not (overwrite or resume) and os.path.exists(os.path.join(folder, "parameters.exr")):
            raise InputError(f"{os.path.join(folder, 'parameters.exr')} exists already: pass --overwrite to replace it")
        if not (overwrite or resume) and os.path.exists(os.path.join(folder, run_manifest.MANIFEST)):
            raise InputError(f"{os.path.join(folder, run_manifest.MANIFEST)} exists already (an earlier run): pass "
                             "--resume to continue it or --overwrite to replace it")
        writers.append(w)

    groups = {}
    for k, r in enumerate(readers):
        groups.setdefault(r.shape, []).append(k)
    # estimators are built (and their parameters checked) before any write
    # (the Kalman filter's model: given, or fitted by a first pass over the group)
    estimators = {shape: make_estimator(method, len(members), shape[1], shape[2], device,
                                        **(kalman_parameters(method_params, [readers[k] for k in members], device,
                                                             chunk_frames) if method == "kalman" else method_params))
                  for shape, members in groups.items()}
    if method in ("statistical", "kalman"):
        _warn_short_sequences(readers, next(iter(estimators.values())))
        for shape, members in groups.items():  # its error messages name the sequence
            estimators[shape].image_names = [readers[k].name for k in members]
    if method == "kalman":  # every frame says which model corrected it (fitted or read above, per sequence)
        for shape, members in groups.items():
            for b, k in enumerate(members):
                writers[k].attributes["nucwarp:parameters"] = _attribute_value(estimators[shape].image_parameters(b))
    for folder in folders:
        probe_output_folder(folder)
    for r in readers:
        r.validate()
    batch_root = outdir if len(readers) > 1 and own_folders else None
    if batch_root:
        old_root = run_manifest.read_manifest(outdir)
        if old_root is not None and not (overwrite or resume):
            raise InputError(f"{os.path.join(outdir, run_manifest.MANIFEST)} exists already (an earlier run): pass "
                             "--resume to continue it or --overwrite to replace it")
    records = _start_records(readers, folders, writers, outdir, groups, estimators, method, units, chunk_frames,
                             str(device), clock, resume, overwrite)
    if batch_root:
        if overwrite and old_root is not None:  # an earlier single run in the root folder
            run_manifest.remove_earlier_outputs(outdir, old_root, keep=set())
        run_manifest.write_batch_manifest(outdir, readers, folders, "incomplete")

    summary = CorrectionSummary(method, str(device))
    external_bar = hasattr(progress, "update")  # a caller's counter (the distributed driver's progress events)
    load_kernels(kernel_modules(method), device, notice=progress is True)
    bar = progress if external_bar else progress_bar(sum(r.num_frames for r in readers), progress)
    pool = ThreadPoolExecutor(writer_threads or max(2, os.cpu_count() or 1), thread_name_prefix="nuc-warp-writer")
    start = time.perf_counter()
    try:
        for (shape, members), record in zip(groups.items(), records):
            if isinstance(record, list):  # complete already (resume)
                summary.sequences.extend(record)
                continue
            try:
                _correct_group([readers[k] for k in members], [writers[k] for k in members], estimators[shape],
                               chunk_frames, units, summary, bar, pool, use_graphs, record)
            except BaseException as exc:
                pool.shutdown(wait=True, cancel_futures=True)  # every write that will land has landed
                record.failed(exc)
                raise
            for k, info in zip(members, summary.sequences[-len(members):]):
                info.full_scale, info.full_scale_source = readers[k].full_scale, readers[k].full_scale_source
                info.pixel_type, info.pixel_type_reason = pixel_types[k]
                info.clamped_pixels = writers[k].clamped
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        if bar is not None and not external_bar:
            bar.close()
    summary.seconds = time.perf_counter() - start
    for s in summary.sequences:
        if s.frames_written != s.frames_in:
            raise RuntimeError(f"{s.name}: {s.frames_in} frames in but {s.frames_written} written")
    if batch_root:
        run_manifest.write_batch_manifest(outdir, readers, folders, "complete")
    return summary


def _start_records(readers, folders, writers, outdir, groups, estimators, method, units, chunk_frames, device,
                   clock, resume, overwrite) -> list:
    """Per batch group, its ``GroupRecord`` with the manifests written
    (``incomplete``) and the checkpoint to resume from; on resume, a group
    whose sequences are all complete gets their summaries instead. Checks
    every folder before changing any."""
    plans = []
    for g, (shape, members) in enumerate(groups.items()):
        names = [readers[k].name for k in members]
        plan = []
        for i, k in enumerate(members):
            new = run_manifest.new_manifest(
                reader=readers[k], folder=folders[k], group=g, members=names, method=method,
                parameters=estimators[shape].image_parameters(i), units=units, pixel_type=writers[k].pixel_type,
                compression=writers[k].compression, chunk_frames=chunk_frames, device=device,
                digits=writers[k].digits)
            old = run_manifest.read_manifest(folders[k])
            if resume:
                if old is None:
                    raise InputError(f"{folders[k]} has no {run_manifest.MANIFEST}: nothing to resume "
                                     "(run without --resume)")
                run_manifest.check_resumable(old, new, folders[k])
                missing = run_manifest.missing_outputs(folders[k], old) if old["status"] == "complete" else []
                if missing:  # "complete already" would claim files that are gone; no checkpoint is left
                    raise InputError(f"cannot resume {folders[k]}: its {run_manifest.MANIFEST} says complete, but "
                                     f"{len(missing)} of its files are gone (e.g. {missing[0]}); pass --overwrite to "
                                     f"run it again")
                new.update(run_id=old["run_id"], started=old["started"])
            plan.append((k, new, old))
        plans.append(plan)

    for folder in {outdir, *folders}:  # temporary files of a killed earlier run, once every folder is checked
        run_manifest.remove_stale_temporaries(folder)
    records = []
    for g, plan in enumerate(plans):
        ckpt = os.path.join(outdir, run_manifest.checkpoint_name(g))
        ks = [k for k, _, _ in plan]
        if resume and all(old["status"] == "complete" for _, _, old in plan):
            records.append([SequenceSummary(readers[k].name, folders[k], readers[k].num_frames,
                                            old["frames_written"], old["roughness"]["raw"],
                                            old["roughness"]["corrected"], old.get("invalid_pixels"),
                                            note="complete already: nothing to do", frames_processed=0,
                                            irradiance_range=old.get("irradiance_range"),
                                            image_pixels=readers[k].height * readers[k].width)
                            for k, _, old in plan])
            continue
        restored = None
        if resume:
            restored = run_manifest.load_checkpoint(ckpt, plan[0][1]["run_id"], plan[0][1]["batch"]["members"])
            missing = next((writers[k].path(i) for k in ks for i in range(restored["stop"] if restored else 0)
                            if not os.path.exists(writers[k].path(i))), None)
            if missing:
                logging.warning("%s is missing (removed after the run?): resuming from frame 0, not from the "
                                "checkpoint at frame %d", missing, restored["stop"])
                restored = None
        for k, new, old in plan:
            os.makedirs(folders[k], exist_ok=True)
            if overwrite and old is not None:
                keep = {os.path.basename(t) for t in writers[k].targets()} | {"parameters.exr"}
                run_manifest.remove_earlier_outputs(folders[k], old, keep)
            new["frames_written"] = restored["stop"] if restored else 0
            if restored:
                new["checkpoint"] = {"file": os.path.relpath(ckpt, folders[k]), "frame": restored["stop"]}
            run_manifest.write_manifest(folders[k], new)
        if not resume and os.path.exists(ckpt):
            os.remove(ckpt)  # an earlier run's: never resume from it
        records.append(run_manifest.GroupRecord([folders[k] for k in ks], [new for _, new, _ in plan], ckpt, clock,
                                                restored))
    return records


def _warn_short_sequences(readers, estimator) -> None:
    """The causal statistical method corrects block k with block k-1's
    estimate: a sequence of at most one block comes out uncorrected."""
    for r in readers:
        if estimator.causal and r.num_frames <= estimator.block:
            what = ("corrects them with its prior mean only" if estimator.method == "kalman"
                    else "leaves them uncorrected")
            log.warning("%s: %d frames, not more than one block (--block %d): the causal %s method %s; use a "
                        "shorter --block or --noncausal", r.path, r.num_frames, estimator.block, estimator.method, what)
        elif r.num_frames < 2:
            log.warning("%s: 1 frame: the %s method needs at least 2 to estimate anything", r.path,
                        estimator.method)


def _correct_group(readers, writers, estimator, chunk_frames, units, summary, bar, pool, use_graphs, record):
    num_frames = readers[0].num_frames
    batch = len(readers)
    infos = [SequenceSummary(r.name, w.folder, r.num_frames, image_pixels=r.height * r.width)
             for r, w in zip(readers, writers)]
    rough_raw = np.zeros(batch)
    rough_corr = np.zeros(batch)
    scales = [np.float32(r.full_scale if units == "counts" else 1.0) for r in readers]
    first = record.start
    if record.restored is not None:
        estimator.load_state_dict(record.restored["state"])
        rough_raw[:] = record.restored["rough_raw"]
        rough_corr[:] = record.restored["rough_corr"]
        for info in infos:
            info.note = f"resumed at frame {first}"
            info.frames_processed = num_frames - first
        if bar is not None:
            bar.update(first * batch)

    def write(b, w, index, frame):
        w.write(index, frame)
        record.wrote(b, index)
        if bar is not None:
            bar.update(1)

    def on_chunk(start, corrected, raw, corr):
        rough_raw[:] += raw.sum(axis=0)
        rough_corr[:] += corr.sum(axis=0)
        record.chunk_sums(start + corrected.shape[0], rough_raw, rough_corr)
        return [pool.submit(write, b, w, start + t, corrected[t, b])
                for t in range(corrected.shape[0]) for b, w in enumerate(writers)]

    run_chunks(readers, estimator, chunk_frames, on_chunk, depth=3, use_graphs=use_graphs, scales=scales,
               start=first, checkpoint=record)
    for info, w in zip(infos, writers):
        info.frames_written = first + w.written
    estimator.finish()
    gain, offset = estimator.parameter_maps()
    invalid = estimator.invalid_mask()
    t_min, t_max = getattr(estimator, "t_min", None), getattr(estimator, "t_max", None)
    maps = []
    for b, (r, w) in enumerate(zip(readers, writers)):
        extra = {}
        if t_min is not None:  # this sequence's own range (the statistical and Kalman methods)
            infos[b].irradiance_range = [float(t_min[b]), float(t_max[b])]
            extra["nucwarp:irradiance_range"] = infos[b].irradiance_range
        if hasattr(estimator, "adaptive_model"):  # the adaptive Kalman filter's model at the end
            infos[b].kalman_model = estimator.adaptive_model(b)
            extra["nucwarp:kalman_model"] = infos[b].kalman_model
        planes, channels = [gain[b], offset[b] * scales[b]], ["gain", "offset"]
        if invalid is not None:
            planes.append(invalid[b].astype(np.float32))
            channels.append("invalid")
            infos[b].invalid_pixels = int(invalid[b].sum())
        maps.append(pool.submit(write_exr, os.path.join(w.folder, "parameters.exr"), np.stack(planes, axis=-1),
                                pixel_type="float", compression=w.compression, channels=tuple(channels),
                                attributes={**w.attributes, "nucwarp:frames": num_frames, **extra}))
        infos[b].roughness_raw = rough_raw[b] / num_frames
        infos[b].roughness_corrected = rough_corr[b] / num_frames
    for f in maps:
        f.result()
    record.complete(infos)
    summary.sequences.extend(infos)


def progress_bar(total: int, enabled: bool, desc: str | None = None):
    """A tqdm bar counting frames (shows frames/s), or None when disabled."""
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", desc=desc, dynamic_ncols=True)
