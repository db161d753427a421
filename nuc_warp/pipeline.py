"""The streaming pipeline behind ``nuc-warp correct``.

    reader thread -> staging ring (pinned on CUDA) -> host-to-device copy
    -> estimator (one CUDA graph replay per chunk where the estimator allows)
    -> device-to-host copy into an output ring -> writer thread pool

Queues and rings are bounded, so memory is O(depth * chunk) whatever the
sequence length and a slow stage holds the others back. The writer pool
encodes EXR frames in parallel (OpenImageIO releases the GIL). An error in any
stage stops the run: the reader stops, queued writes are cancelled, the error
is raised; every file already written is complete (each is renamed into place).
On the CPU the same code runs with the staging and output rings as the
estimator's own buffers (no copies, no graphs).
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass

import numpy as np
import warp as wp

from .kernels import parameters as parameter_kernels
from .metrics import launch_roughness, roughness_from_sums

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


def plan_jobs(num_frames: int, chunk_frames: int, lookahead: int) -> list:
    """Chunks in processing order; with ``lookahead`` (non-causal statistical
    method) each block is read twice: accumulated, then corrected."""
    jobs = []
    span = lookahead or num_frames
    for first in range(0, num_frames, span):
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
    even where possible (LMS graphs need an even number of ping-pong swaps)."""
    n = max(1, min(chunk_frames, BUFFER_BYTES // (4 * image_values)))
    return n - 1 if n > 1 and n % 2 else n


def run_chunks(readers: list, estimator, chunk_frames: int, on_chunk, *, depth: int = 2,
               use_graphs: bool = True, scales=None) -> None:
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
        scales: per batch member, a factor applied to the corrected frames
            before ``on_chunk`` (on the device on CUDA), e.g. the full scale.
        depth: chunks in flight between stages.
        use_graphs: replay each full chunk from a CUDA graph when the
            estimator allows it (``Estimator.graph_safe``).
    """
    num_frames, height, width = readers[0].shape
    batch = len(readers)
    n_pix = batch * height * width
    dev = estimator.device
    cuda = dev.is_cuda
    chunk_frames = chunk_length(chunk_frames, n_pix)
    jobs = plan_jobs(num_frames, chunk_frames, estimator.lookahead)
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
    out_ring = [host_buffer() for _ in range(depth + 1)]
    pending = [[] for _ in out_ring]
    dev_in = wp.empty(size, dtype=wp.float32, device=dev) if cuda else None
    if raw:
        dev_counts = wp.empty(size, dtype=raw, device=dev)
        inv_scales = wp.array([1.0 / r.full_scale for r in readers], dtype=wp.float32, device=dev)
    dev_out = wp.empty(size, dtype=wp.float32, device=dev) if cuda else None
    sums_raw = wp.empty(3 * chunk_frames * batch * height, dtype=wp.float64, device=dev)
    sums_corr = wp.empty_like(sums_raw)
    graph = None
    slot = 0

    def step(frames, corrected):
        if estimator.lookahead:
            estimator.correct(frames, corrected)
        else:
            estimator.process(frames, corrected)
        launch_roughness(frames, height, width, sums_raw)
        launch_roughness(corrected, height, width, sums_corr)

    reader.start()
    try:
        while True:
            item = ready.get()
            if item is _STOP:
                break
            if isinstance(item, BaseException):
                raise item
            job, buf = item
            if job.kind == "finish":
                estimator.finish()
                continue
            n = job.stop - job.start
            count = n * n_pix
            _wait(pending[slot])
            out = out_ring[slot]
            if raw:
                wp.copy(dev_counts, buf, count=count)
                wp.launch(parameter_kernels.normalise_counts, count,
                          inputs=[dev_counts, height * width, batch, inv_scales], outputs=[dev_in], device=dev)
                frames, corrected = dev_in[:count], dev_out[:count]
            elif cuda:
                wp.copy(dev_in, buf, count=count)
                frames, corrected = dev_in[:count], dev_out[:count]
            else:
                frames, corrected = buf[:count], out[:count]
            if job.kind == "accumulate":
                estimator.accumulate(frames)
                wp.synchronize_device(dev)
                free_in.put(buf)
                continue
            if cuda and use_graphs and n == chunk_frames and estimator.graph_safe(n):
                if graph is None:
                    with wp.ScopedCapture(device=dev) as capture:
                        step(frames, corrected)
                    graph = capture.graph
                else:
                    estimator.frames_seen += n  # the replay does what the capture recorded
                wp.capture_launch(graph)
            else:
                step(frames, corrected)
            if cuda and rescale:
                wp.launch(parameter_kernels.scale_images, count,
                          inputs=[corrected, height * width, batch, scale_dev], device=dev)
            if cuda:
                wp.copy(out, corrected, count=count)
            wp.synchronize_device(dev)
            free_in.put(buf)
            rows = n * batch * height
            rough_raw = roughness_from_sums(sums_raw.numpy()[: 3 * rows], height).reshape(n, batch)
            rough_corr = roughness_from_sums(sums_corr.numpy()[: 3 * rows], height).reshape(n, batch)
            host = out.numpy()[:count].reshape(n, batch, height, width)
            if rescale and not cuda:
                host *= scales[None, :, None, None]
            pending[slot] = list(on_chunk(job.start, host, rough_raw, rough_corr))
            slot = (slot + 1) % len(out_ring)
        for futures in pending:
            _wait(futures)
    except BaseException:
        for futures in pending:
            for f in futures:
                f.cancel()
        raise
    finally:
        stop.set()
        reader.join()


def _wait(futures) -> None:
    """Wait for futures; the first failure is raised."""
    for f in futures:
        f.result()
    futures.clear()
