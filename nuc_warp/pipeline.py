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
is complete (each is renamed into place). On the CPU a simple loop runs
instead, with the staging and output rings as the estimator's own buffers (no
copies, streams or graphs). Both halves (``_CpuPipeline``, ``_CudaPipeline``)
share the reader thread, the delivery to the writers and the checkpoints
(``_Pipeline``).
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
    args = (readers, estimator, chunk_frames, on_chunk, depth, scales, start, checkpoint)
    pipeline = _CudaPipeline(*args, use_graphs=use_graphs) if estimator.device.is_cuda else _CpuPipeline(*args)
    pipeline.run()


class _Pipeline:
    """What the CPU loop and the CUDA stream pipeline share: the plan, the
    reader thread, the ring of host slots on their way to the writers,
    delivery in order, the NaN/Inf stop and checkpoints.

    A half implements the four methods below ``run``; ``accumulate`` and
    ``correct`` take the k-th chunk of the run, read into the staging buffer
    ``buf``, and return ``buf`` with ``reader.release``: ``correct`` through
    ``deliver``, which hands the chunks to ``on_chunk`` in order.
    """

    def __init__(self, readers, estimator, chunk_frames, on_chunk, depth, scales, start, checkpoint, raw=None):
        self.readers, self.estimator, self.on_chunk, self.checkpoint = readers, estimator, on_chunk, checkpoint
        self.num_frames, self.height, self.width = readers[0].shape
        self.batch = len(readers)
        self.n_pix = self.batch * self.height * self.width
        self.chunk_frames = chunk_length(chunk_frames, self.n_pix)
        jobs = plan_jobs(self.num_frames, self.chunk_frames, estimator.lookahead, start)
        self.scales = np.ones(self.batch, np.float32) if scales is None else np.asarray(scales, dtype=np.float32)
        self.rescale = bool((self.scales != 1.0).any())
        self.size = self.chunk_frames * self.n_pix
        self.rows = self.chunk_frames * self.batch * self.height
        pinned = estimator.device.is_cuda  # pinned host memory: asynchronous copies
        staging = [wp.empty(self.size, dtype=raw or wp.float32, device="cpu", pinned=pinned) for _ in range(depth + 1)]
        self.reader = _Reader(readers, jobs, staging, depth, self.frames_view, raw is not None)
        self.out_ring = [_HostSlot(self.size, self.rows, estimator.device) for _ in range(depth + 1)]
        self.saves = []  # (stop, state, futures of the writes of every frame before stop)

    def run(self) -> None:
        self.reader.start()
        try:
            k = 0  # chunks so far: they take the slots in turn
            for job, buf in self.reader:
                if job.kind == "finish":
                    self.drain()
                    self.estimator.finish()
                    continue
                if job.kind == "accumulate":
                    self.drain()
                    self.accumulate(job, buf, k)
                else:
                    self.correct(job, buf, k)
                k += 1
            self.drain()
            for hs in self.out_ring:
                _wait(hs.pending)  # checkpoints still pending are dropped: the run is done
        except BaseException:
            for hs in self.out_ring:
                for f in hs.pending:
                    f.cancel()
            raise
        finally:
            self.reader.close()
            self.close()

    def accumulate(self, job: Job, buf: wp.array, k: int) -> None:
        """The estimator's first pass over a chunk (``Estimator.accumulate``)."""
        raise NotImplementedError

    def correct(self, job: Job, buf: wp.array, k: int) -> None:
        """Correct a chunk (``step``) and queue its delivery."""
        raise NotImplementedError

    def drain(self) -> None:
        """Deliver every chunk queued so far; the device is then idle."""
        raise NotImplementedError

    def close(self) -> None:
        """After the run or an error: no copy targets a buffer of the run."""
        raise NotImplementedError

    def frames_view(self, array: wp.array, job: Job) -> np.ndarray:
        """The job's frames in a host buffer, as NumPy (n, B, H, W)."""
        n = job.stop - job.start
        return array.numpy()[: n * self.n_pix].reshape(n, self.batch, self.height, self.width)

    def step(self, frames: wp.array, corrected: wp.array, sums) -> None:
        """Correct a chunk and sum the roughness of its raw and corrected
        frames into ``sums.sums_raw``, ``sums.sums_corr`` (a CUDA graph
        records these launches)."""
        self.estimator.correct(frames, corrected)
        launch_roughness(frames, self.height, self.width, sums.sums_raw)
        launch_roughness(corrected, self.height, self.width, sums.sums_corr)

    def checkpoint_due(self, job: Job) -> bool:
        if self.checkpoint is None or job.stop >= self.num_frames:
            return False
        if self.estimator.lookahead and job.stop % self.estimator.lookahead:
            return False  # the non-causal method resumes at block boundaries only
        return self.checkpoint.due(job.stop)

    def snapshot(self, job: Job):
        """The estimator state after ``job`` when a checkpoint is due there
        (called before the next chunk is queued), else None."""
        return self.estimator.state_dict() if self.checkpoint_due(job) else None

    def deliver(self, job: Job, buf: wp.array, hs: "_HostSlot", state) -> None:
        """Hand a corrected chunk, on the host in ``hs``, to on_chunk (unless it
        holds NaN/Inf), release its staging buffer, and save the checkpoints
        whose frames are all written (``state``: this chunk's, or None)."""
        self.reader.release(buf)
        n = job.stop - job.start
        count = SUMS_PER_ROW * n * self.batch * self.height
        sums_corr = hs.sums_corr.numpy()[:count]
        _check_finite(nonfinite_from_sums(sums_corr, self.height).reshape(n, self.batch), job.start, self.readers)
        rough_raw = roughness_from_sums(hs.sums_raw.numpy()[:count], self.height).reshape(n, self.batch)
        rough_corr = roughness_from_sums(sums_corr, self.height).reshape(n, self.batch)
        hs.pending = list(self.on_chunk(job.start, self.frames_view(hs.out, job), rough_raw, rough_corr))
        if state is not None:  # chunks are delivered in order: these are the writes of frames < job.stop
            self.saves.append((job.stop, state, [f for slot in self.out_ring for f in slot.pending]))
        while self.saves and all(f.done() for f in self.saves[0][2]):
            stop, state, futures = self.saves.pop(0)
            for f in futures:
                f.result()  # a failed write is raised, and no checkpoint claims its frame
            self.checkpoint.save(stop, state)


class _CpuPipeline(_Pipeline):
    """The CPU half: a plain loop, one chunk at a time. The estimator reads
    the staging buffer and writes the corrected frames and roughness sums
    straight into a host slot (no copies, streams or graphs)."""

    def accumulate(self, job, buf, k):
        self.estimator.accumulate(buf[: (job.stop - job.start) * self.n_pix])
        self.reader.release(buf)

    def correct(self, job, buf, k):
        hs = self.out_ring[k % len(self.out_ring)]
        count = (job.stop - job.start) * self.n_pix
        _wait(hs.pending)  # the host slot's frames have been written
        self.step(buf[:count], hs.out[:count], hs)
        if self.rescale:
            frames = self.frames_view(hs.out, job)
            frames *= self.scales[None, :, None, None]
        self.deliver(job, buf, hs, self.snapshot(job))

    def drain(self):
        pass  # nothing in flight: each chunk is delivered as soon as it is corrected

    def close(self):
        pass


class _CudaPipeline(_Pipeline):
    """The CUDA half: each chunk is uploaded on a copy stream, corrected on
    the compute stream (replayed from a CUDA graph where the estimator allows)
    and downloaded into a pinned host slot on a second copy stream; events
    order the streams. Two chunks are in flight on the device, each in a
    ``_DeviceSlot`` with its own buffers and graph, and the previous chunk is
    delivered while the device works on the current one.

    Integer counts of one dtype travel as they are and are normalised on the
    device: the reader thread only copies, and the host-to-device copy moves
    2 (or 1) bytes per pixel instead of 4.
    """

    def __init__(self, readers, *args, use_graphs):
        dtypes = {r.dtype for r in readers}
        raw = RAW_STAGING.get(dtypes.pop()) if len(dtypes) == 1 else None
        super().__init__(readers, *args, raw=raw)
        self.raw, self.use_graphs = raw, use_graphs
        dev = self.device = self.estimator.device
        self.slots = [_DeviceSlot(self.size, self.rows, dev, raw) for _ in range(2)]
        self.scale_dev = wp.array(self.scales, dtype=wp.float32, device=dev)
        if raw:
            self.inv_scales = wp.array([1.0 / r.full_scale for r in readers], dtype=wp.float32, device=dev)
        self.compute, self.h2d, self.d2h = wp.get_stream(dev), wp.Stream(dev), wp.Stream(dev)
        self.in_flight = []  # (job, staging buffer, host slot, state) of chunks on their way to the host

    def accumulate(self, job, buf, k):
        frames, _ = self.upload(self.slots[k % len(self.slots)], buf, job)
        self.estimator.accumulate(frames)
        wp.synchronize_device(self.device)
        self.reader.release(buf)

    def correct(self, job, buf, k):
        ds, hs = self.slots[k % len(self.slots)], self.out_ring[k % len(self.out_ring)]
        n = job.stop - job.start
        _wait(hs.pending)  # the host slot's frames have been written
        frames, corrected = self.upload(ds, buf, job)
        self.compute_chunk(ds, frames, corrected, n)
        self.download(ds, hs, corrected, n)
        state = self.snapshot(job)
        if self.in_flight:  # while the device works on this chunk, the previous one goes to the writers
            self.deliver_oldest()
        self.in_flight.append((job, buf, hs, state))

    def upload(self, ds, buf, job):
        """Queue the chunk's host-to-device copy (and normalisation) so that the
        compute stream may use ``ds.frames``; returns the frames and output views."""
        count = (job.stop - job.start) * self.n_pix
        self.h2d.wait_event(ds.computed)  # the chunk that used ds before has been computed
        wp.copy(ds.counts if self.raw else ds.frames, buf, count=count, stream=self.h2d)
        self.h2d.record_event(ds.uploaded)
        self.compute.wait_event(ds.uploaded)
        self.compute.wait_event(ds.downloaded)  # ds.out is free again
        if self.raw:
            wp.launch(parameter_kernels.normalise_counts, count,
                      inputs=[ds.counts, self.height * self.width, self.batch, self.inv_scales], outputs=[ds.frames],
                      device=self.device, stream=self.compute)
        return ds.frames[:count], ds.out[:count]

    def compute_chunk(self, ds, frames, corrected, n):
        """``step`` and the scaling on the compute stream: a full chunk is
        captured once per slot as a CUDA graph and replayed after, where the
        estimator allows; ``Estimator.replayed`` then advances its counters."""
        if self.use_graphs and n == self.chunk_frames and self.estimator.graph_safe(n):
            if ds.graph is None:
                with wp.ScopedCapture(device=self.device, stream=self.compute) as capture:
                    self.step(frames, corrected, ds)
                ds.graph = capture.graph
            else:
                self.estimator.replayed(n)  # the replay does what the capture recorded
            wp.capture_launch(ds.graph, stream=self.compute)
        else:
            self.step(frames, corrected, ds)
        if self.rescale:
            wp.launch(parameter_kernels.scale_images, corrected.shape[0],
                      inputs=[corrected, self.height * self.width, self.batch, self.scale_dev], device=self.device,
                      stream=self.compute)

    def download(self, ds, hs, corrected, n):
        """Queue the copies of the chunk's results into ``hs`` after its compute."""
        self.compute.record_event(ds.computed)
        self.d2h.wait_event(ds.computed)
        wp.copy(hs.out, corrected, count=corrected.shape[0], stream=self.d2h)
        sums = SUMS_PER_ROW * n * self.batch * self.height
        wp.copy(hs.sums_raw, ds.sums_raw, count=sums, stream=self.d2h)
        wp.copy(hs.sums_corr, ds.sums_corr, count=sums, stream=self.d2h)
        self.d2h.record_event(ds.downloaded)
        self.d2h.record_event(hs.ready)

    def snapshot(self, job):
        """As ``_Pipeline.snapshot``, once the compute stream (the state's only
        writer) has finished ``job``: a stall only at checkpoints."""
        if not self.checkpoint_due(job):
            return None
        wp.synchronize_stream(self.compute)
        return self.estimator.state_dict()

    def deliver_oldest(self):
        job, buf, hs, state = self.in_flight.pop(0)
        wp.synchronize_event(hs.ready)  # its results have reached the host
        self.deliver(job, buf, hs, state)

    def drain(self):
        while self.in_flight:
            self.deliver_oldest()
        wp.synchronize_device(self.device)

    def close(self):
        wp.synchronize_device(self.device)  # no copy may still target a buffer being freed


class _Reader:
    """The reader thread: reads the plan's chunks, in order, into free staging
    buffers and hands ``(job, buffer)`` (``(job, None)`` for a ``finish``)
    through a bounded queue; iterating yields them and raises the thread's
    error. ``raw``: buffers of integer counts (``FrameReader.read_counts``)."""

    def __init__(self, readers, jobs, buffers, depth, view, raw):
        self.readers, self.jobs, self.view, self.raw = readers, jobs, view, raw
        self.free = queue.Queue()
        for buf in buffers:
            self.free.put(buf)
        self.ready = queue.Queue(maxsize=depth)
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self._loop, name="nuc-warp-reader", daemon=True)

    def start(self):
        self.thread.start()

    def release(self, buf):
        """A staging buffer may be refilled."""
        self.free.put(buf)

    def close(self):
        self.stopped.set()
        self.thread.join()

    def __iter__(self):
        while True:
            item = self.ready.get()
            if item is _STOP:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def _put(self, item):
        while not self.stopped.is_set():
            try:
                self.ready.put(item, timeout=0.1)
                return
            except queue.Full:
                pass

    def _free_buffer(self):
        """A free staging buffer, or None once the run is stopped."""
        while not self.stopped.is_set():
            try:
                return self.free.get(timeout=0.1)
            except queue.Empty:
                pass
        return None

    def _loop(self):
        try:
            for job in self.jobs:
                if self.stopped.is_set():
                    return
                if job.kind == "finish":
                    self._put((job, None))
                    continue
                buf = self._free_buffer()
                if buf is None:
                    return
                view = self.view(buf, job)
                for b, r in enumerate(self.readers):
                    if self.raw:
                        view[:, b] = r.read_counts(job.start, job.stop)
                    else:
                        r.read(job.start, job.stop, out=view[:, b])
                self._put((job, buf))
            self._put(_STOP)
        except BaseException as exc:  # handed to the main thread
            self._put(exc)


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
