"""The streaming pipeline behind ``nuc-warp correct``.

    reader thread -> staging ring (pinned on CUDA)
    -> host-to-device copy (copy stream)
    -> estimator, one CUDA graph replay per chunk where the estimator allows
       (compute stream)
    -> device-to-host copy into a pinned output ring (second copy stream)
    -> writer thread pool

On CUDA the three streams are ordered by events and two chunks are in flight
on the device, each with its own buffers and graph: while chunk k is
computed, chunk k+1 can be uploaded and chunk k-1 downloaded, and the main
thread hands chunk k-1 to the writers. Queues and rings are bounded, so memory
is O(depth * chunk) whatever the sequence length and a slow stage holds the
others back. The writer pool encodes EXR frames in parallel (OpenImageIO
releases the GIL). An error in any stage stops the run: the reader stops,
queued writes are cancelled, the error is raised; every file already written
is complete (each is renamed into place). On the CPU the same code runs as a
simple loop with the staging and output rings as the estimator's own buffers
(no copies, streams or graphs).
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass

import numpy as np
import warp as wp

from .errors import InputError
from .estimator import CONSTRAINT_EVERY
from .kernels import parameters as parameter_kernels
from .metrics import SUMS_PER_ROW, launch_roughness, nonfinite_from_sums, roughness_from_sums

BUFFER_BYTES = 128 << 20  # the most one staging or output buffer holds
# integer sources staged as raw counts and normalised on the GPU
RAW_STAGING = {np.dtype(np.uint16): wp.uint16, np.dtype(np.uint8): wp.uint8}


@dataclass(frozen=True)
class Job:
    """One unit of the plan: ``accumulate`` (non-causal first pass), ``finish``
    (end of a partial block) or ``correct`` frames [start, stop)."""

    kind: str
    start: int = 0
    stop: int = 0


def plan_jobs(num_frames: int, chunk_frames: int, lookahead: int, start: int = 0) -> list:
    """Chunks in processing order from frame ``start`` on (a block boundary
    with ``lookahead``); with ``lookahead`` (non-causal statistical method)
    each block is read twice: accumulated, then corrected."""
    if lookahead and start % lookahead:
        raise ValueError(f"start frame {start} is not a multiple of the lookahead {lookahead}")
    jobs = []
    span = lookahead or max(1, num_frames - start)
    for first in range(start, num_frames, span):
        last = min(first + span, num_frames)
        if lookahead:
            jobs += [Job("accumulate", s, min(s + chunk_frames, last)) for s in range(first, last, chunk_frames)]
            if last - first < lookahead:
                jobs.append(Job("finish"))
        jobs += [Job("correct", s, min(s + chunk_frames, last)) for s in range(first, last, chunk_frames)]
    return jobs


_STOP = object()


def chunk_length(chunk_frames: int, image_values: int) -> int:
    """Frames per chunk: ``chunk_frames``, capped so that a buffer of a whole
    batch stays under BUFFER_BYTES (pinned memory is slow to allocate), and
    rounded down to a multiple of CONSTRAINT_EVERY where possible (a chunk's
    CUDA graph then replays the long-run constraint at the same frames), else
    to an even number (LMS graphs need an even number of ping-pong swaps)."""
    n = max(1, min(chunk_frames, BUFFER_BYTES // (4 * image_values)))
    if n >= CONSTRAINT_EVERY:
        return n - n % CONSTRAINT_EVERY
    return n - 1 if n > 1 and n % 2 else n


def run_chunks(readers: list, estimator, chunk_frames: int, on_chunk, *, depth: int = 2,
               use_graphs: bool = True, scales=None, start: int = 0, checkpoint=None) -> None:
    """Stream every reader's frames through ``estimator``.

    Args:
        readers: ``FrameReader``s of the same shape (T, H, W), one per batch
            member, in the estimator's batch order.
        estimator: an ``Estimator`` for (B, H, W).
        chunk_frames: frames per chunk (see ``chunk_length``).
        on_chunk: ``f(start, corrected, rough_raw, rough_corrected)`` called in
            this thread for each corrected chunk: corrected float32
            (n, B, H, W) (valid until the returned futures are done),
            roughness float64 (n, B). Returns a list of futures (the writes).
            It is not called for a chunk holding a NaN/Inf corrected pixel
            (counted on the device with the roughness sums): the run stops
            with an InputError naming the sequence and the first such frame.
        scales: per batch member, a factor applied to the corrected frames
            before ``on_chunk`` (on the device on CUDA), e.g. the full scale.
        depth: chunks in flight between stages.
        use_graphs: replay each full chunk from a CUDA graph when the
            estimator allows it (``Estimator.graph_safe``).
        start: first frame to correct (a resumed run; the estimator holds
            the state after frame ``start - 1``); chunks stay aligned to
            multiples of the chunk length from 0.
        checkpoint: None, or an object with ``due(stop) -> bool``, asked
            after each corrected chunk [.., stop) (only at block ends with a
            lookahead), and ``save(stop, state)``, called in this thread with
            the estimator's ``state_dict`` as it was right after that chunk,
            once every frame before ``stop`` has been written (its futures
            are done; later chunks' writes are not waited for).
    """
    num_frames, height, width = readers[0].shape
    batch = len(readers)
    n_pix = batch * height * width
    dev = estimator.device
    cuda = dev.is_cuda
    chunk_frames = chunk_length(chunk_frames, n_pix)
    jobs = plan_jobs(num_frames, chunk_frames, estimator.lookahead, start)
    size = chunk_frames * n_pix
    scales = np.ones(batch, np.float32) if scales is None else np.asarray(scales, dtype=np.float32)
    scale_dev = wp.array(scales, dtype=wp.float32, device=dev)
    rescale = bool((scales != 1.0).any())

    def host_buffer(dtype=wp.float32):
        return wp.empty(size, dtype=dtype, device="cpu", pinned=cuda)

    # On CUDA, integer counts of one dtype travel as they are and are
    # normalised on the device: the reader thread only copies, and the
    # host-to-device copy moves 2 (or 1) bytes per pixel instead of 4.
    dtypes = {r.dtype for r in readers}
    raw = RAW_STAGING.get(dtypes.pop()) if cuda and len(dtypes) == 1 else None
    free_in = queue.Queue()
    for _ in range(depth + 1):
        free_in.put(host_buffer(raw or wp.float32))
    ready = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item):
        while not stop.is_set():
            try:
                ready.put(item, timeout=0.1)
                return
            except queue.Full:
                pass

    def read_loop():
        try:
            for job in jobs:
                if stop.is_set():
                    return
                if job.kind == "finish":
                    put((job, None))
                    continue
                buf = None
                while buf is None and not stop.is_set():
                    try:
                        buf = free_in.get(timeout=0.1)
                    except queue.Empty:
                        pass
                if buf is None:
                    return
                view = buf.numpy()[: (job.stop - job.start) * n_pix].reshape(-1, batch, height, width)
                for b, r in enumerate(readers):
                    if raw:
                        view[:, b] = r.read_counts(job.start, job.stop)
                    else:
                        r.read(job.start, job.stop, out=view[:, b])
                put((job, buf))
            put(_STOP)
        except BaseException as exc:  # handed to the main thread
            put(exc)

    reader = threading.Thread(target=read_loop, name="nuc-warp-reader", daemon=True)
    rows_max = chunk_frames * batch * height
    out_ring = [_HostSlot(size, rows_max, dev) for _ in range(depth + 1)]
    # CUDA: two chunks in flight on the device, each with its own buffers and graph
    dev_slots = [_DeviceSlot(size, rows_max, dev, raw) for _ in range(2)] if cuda else [None]
    if raw:
        inv_scales = wp.array([1.0 / r.full_scale for r in readers], dtype=wp.float32, device=dev)
    compute = wp.get_stream(dev) if cuda else None
    h2d = wp.Stream(dev) if cuda else None
    d2h = wp.Stream(dev) if cuda else None
    in_flight = []  # (job, input buffer, host slot, state) whose results are on their way to the host
    saves = []  # (stop, state, futures of the writes of every frame before stop)

    def step(frames, corrected, sums):
        if estimator.lookahead:
            estimator.correct(frames, corrected)
        else:
            estimator.process(frames, corrected)
        launch_roughness(frames, height, width, sums.sums_raw)
        launch_roughness(corrected, height, width, sums.sums_corr)

    def upload(ds, buf, count):
        """Queue the chunk's host-to-device copy (and normalisation) so that the
        compute stream may use ``ds.frames``; returns the frames and output views."""
        if not cuda:
            return buf[:count], None
        h2d.wait_event(ds.computed)  # the chunk that used ds before has been computed
        wp.copy(ds.counts if raw else ds.frames, buf, count=count, stream=h2d)
        h2d.record_event(ds.uploaded)
        compute.wait_event(ds.uploaded)
        compute.wait_event(ds.downloaded)  # ds.out is free again
        if raw:
            wp.launch(parameter_kernels.normalise_counts, count,
                      inputs=[ds.counts, height * width, batch, inv_scales], outputs=[ds.frames], device=dev,
                      stream=compute)
        return ds.frames[:count], ds.out[:count]

    def snapshot(job):
        """The estimator state after ``job`` when a checkpoint is due there.
        Called before the next chunk is queued; on CUDA it waits for the
        compute stream (the state's only writer) to finish ``job``, then
        copies: a stall only at checkpoints."""
        if checkpoint is None or job.stop >= num_frames:
            return None
        if estimator.lookahead and job.stop % estimator.lookahead:
            return None  # the non-causal method resumes at block boundaries only
        if not checkpoint.due(job.stop):
            return None
        if cuda:
            wp.synchronize_stream(compute)
        return estimator.state_dict()

    def save_written():
        while saves and all(f.done() for f in saves[0][2]):
            stop, state, futures = saves.pop(0)
            for f in futures:
                f.result()  # a failed write is raised, and no checkpoint claims its frame
            checkpoint.save(stop, state)

    def deliver(job, buf, hs, state=None):
        """Wait for a chunk's results on the host and hand them to on_chunk."""
        if cuda:
            wp.synchronize_event(hs.ready)
        free_in.put(buf)
        n = job.stop - job.start
        rows = n * batch * height
        sums_corr = hs.sums_corr.numpy()[: SUMS_PER_ROW * rows]
        _check_finite(nonfinite_from_sums(sums_corr, height).reshape(n, batch), job.start, readers)
        rough_raw = roughness_from_sums(hs.sums_raw.numpy()[: SUMS_PER_ROW * rows], height).reshape(n, batch)
        rough_corr = roughness_from_sums(sums_corr, height).reshape(n, batch)
        host = hs.out.numpy()[: n * n_pix].reshape(n, batch, height, width)
        if rescale and not cuda:
            host *= scales[None, :, None, None]
        hs.pending = list(on_chunk(job.start, host, rough_raw, rough_corr))
        if state is not None:  # chunks are delivered in order: these are the writes of frames < job.stop
            saves.append((job.stop, state, [f for slot in out_ring for f in slot.pending]))
        save_written()

    def drain():
        while in_flight:
            deliver(*in_flight.pop(0))
        if cuda:
            wp.synchronize_device(dev)

    reader.start()
    chunk = 0
    try:
        while True:
            item = ready.get()
            if item is _STOP:
                break
            if isinstance(item, BaseException):
                raise item
            job, buf = item
            if job.kind == "finish":
                drain()
                estimator.finish()
                continue
            n = job.stop - job.start
            count = n * n_pix
            ds = dev_slots[chunk % len(dev_slots)]
            hs = out_ring[chunk % len(out_ring)]
            chunk += 1
            if job.kind == "accumulate":
                drain()
                frames, _ = upload(ds, buf, count)
                estimator.accumulate(frames)
                if cuda:
                    wp.synchronize_device(dev)
                free_in.put(buf)
                continue
            _wait(hs.pending)  # the host slot's frames have been written
            frames, corrected = upload(ds, buf, count)
            if not cuda:  # the estimator works in the host slot's buffers
                corrected = hs.out[:count]
            sums = ds if cuda else hs
            if cuda and use_graphs and n == chunk_frames and estimator.graph_safe(n):
                if ds.graph is None:
                    with wp.ScopedCapture(device=dev, stream=compute) as capture:
                        step(frames, corrected, sums)
                    ds.graph = capture.graph
                else:
                    estimator.frames_seen += n  # the replay does what the capture recorded
                wp.capture_launch(ds.graph, stream=compute)
            else:
                step(frames, corrected, sums)
            if cuda:
                if rescale:
                    wp.launch(parameter_kernels.scale_images, count,
                              inputs=[corrected, height * width, batch, scale_dev], device=dev, stream=compute)
                compute.record_event(ds.computed)
                d2h.wait_event(ds.computed)
                wp.copy(hs.out, corrected, count=count, stream=d2h)
                rows = n * batch * height
                wp.copy(hs.sums_raw, ds.sums_raw, count=SUMS_PER_ROW * rows, stream=d2h)
                wp.copy(hs.sums_corr, ds.sums_corr, count=SUMS_PER_ROW * rows, stream=d2h)
                d2h.record_event(ds.downloaded)
                d2h.record_event(hs.ready)
                state = snapshot(job)
                # while the device works on this chunk, the previous one goes to the writers
                if in_flight:
                    deliver(*in_flight.pop(0))
                in_flight.append((job, buf, hs, state))
            else:
                deliver(job, buf, hs, snapshot(job))
        drain()
        for hs in out_ring:
            _wait(hs.pending)  # checkpoints still pending are dropped: the run is done
    except BaseException:
        for hs in out_ring:
            for f in hs.pending:
                f.cancel()
        raise
    finally:
        stop.set()
        reader.join()
        if cuda:
            wp.synchronize_device(dev)  # no copy may still target a buffer being freed


class _HostSlot:
    """Host side of one chunk on its way to the writers: the corrected frames
    (pinned on CUDA), the roughness sums (on the CPU the kernels write them
    here directly), and the pending writes."""

    def __init__(self, size, rows, dev):
        cuda = dev.is_cuda
        self.out = wp.empty(size, dtype=wp.float32, device="cpu", pinned=cuda)
        self.sums_raw = wp.empty(SUMS_PER_ROW * rows, dtype=wp.float64, device="cpu", pinned=cuda)
        self.sums_corr = wp.empty_like(self.sums_raw)
        self.pending = []
        self.ready = wp.Event(dev) if cuda else None  # its results have reached the host


class _DeviceSlot:
    """Device buffers of one chunk in flight, its CUDA graph, and the events
    that order the copy streams and the compute stream around it."""

    def __init__(self, size, rows, dev, raw):
        self.frames = wp.empty(size, dtype=wp.float32, device=dev)
        self.counts = wp.empty(size, dtype=raw, device=dev) if raw else None
        self.out = wp.empty(size, dtype=wp.float32, device=dev)
        self.sums_raw = wp.empty(SUMS_PER_ROW * rows, dtype=wp.float64, device=dev)
        self.sums_corr = wp.empty_like(self.sums_raw)
        self.graph = None
        self.uploaded, self.computed, self.downloaded = wp.Event(dev), wp.Event(dev), wp.Event(dev)


def _check_finite(nonfinite: np.ndarray, start: int, readers: list) -> None:
    """Stop before a chunk is written if any corrected pixel is NaN/Inf:
    nonfinite (n, B) counts per frame and sequence of the chunk at ``start``."""
    if nonfinite.any():
        t, b = np.argwhere(nonfinite)[0]
        raise InputError(
            f"{readers[b].path}: the correction diverged at frame {start + t} ({nonfinite[t, b]} NaN/Inf corrected "
            f"pixel(s)); stopped before writing frame {start} onward; check the method's parameters (e.g. a "
            f"smaller --lr) and the input's units (--bits, --full-scale)"
        )


def _wait(futures) -> None:
    """Wait for futures; the first failure is raised."""
    for f in futures:
        f.result()
    futures.clear()
