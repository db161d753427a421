"""The estimator interface shared by LMS, RLS, the statistical algorithm and the Kalman filter.

An estimator holds per-pixel state for a batch of B sequences of H x W frames
on one Warp device and corrects frames chunk by chunk. Every estimator keeps
its correction as ``x = g*y + o`` (the statistical method's ``(y - b)/a`` is
the same with ``g = 1/a``, ``o = -b/a``), so the detector parameters
``a = 1/g``, ``b = -o/g`` are available from all of them in the same way.

Frames travel as flat float32 arrays in normalised units: a chunk of n frames
is (n * B * H * W,), frame after frame, image after image.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .errors import InputError
from .kernels import constraint as constraint_kernels
from .kernels import parameters as parameter_kernels

CONSTRAINTS = ("mean", "none")
# variants of the mean constraint: "image" (one CPU thread per image, C++
# loops; the CPU default) and "tiles" (block reductions; the CUDA default,
# also correct on the CPU, where Warp runs one thread per block)
CONSTRAINT_KERNELS = ("image", "tiles")
# Frames between two applications of the mean constraint, counted on the
# absolute frame index (``frames_seen``) so that results do not depend on the
# chunk size. The drift it stops takes thousands of frames; every 8 frames
# keeps its cost a fraction of a step's (bench/longrun.py, bench/run.py).
CONSTRAINT_EVERY = 8


class Estimator:
    """Base class: subclasses implement ``step``.

    Args:
        batch, height, width: B sequences of H x W frames.
        device: Warp device of the state.
        sample_every: frames between two detector-parameter samples passed to
            the observers (0: never); the statistical method samples once per
            block whatever this is.

    Attributes:
        gain, offset: correction g, o; wp.array float32 (B*H*W,).
        frames_seen: frames processed so far (per sequence); ``process`` and
            ``replayed`` advance it.
        observers: callables ``f(sample_index, a, b)`` with a, b wp.array float32
            (B*H*W,) on the device, valid only during the call.
    """

    method = "base"
    constraint = "none"  # LMS and RLS: "mean" (``set_constraint``)
    # Per-pixel state (names of wp.array attributes) and host scalars that
    # ``state_dict``/``load_state_dict`` save and restore (checkpoints):
    # subclasses extend both tuples with everything their step reads.
    state_arrays: tuple = ("gain", "offset")
    state_scalars: tuple = ("frames_seen", "samples")
    # The step's kernel variants (a VariantTable, nuc_warp/variants.py) and
    # the window radius they compute (LMS, RLS: window // 2).
    variants = None
    radius = 0
    # The Warp modules the estimator launches kernels of (the driver loads
    # them before a run): subclasses add theirs.
    kernel_modules: tuple = (parameter_kernels,)

    def __init__(self, batch: int, height: int, width: int, device=None, sample_every: int = 0):
        if batch < 1 or height < 1 or width < 1:
            raise InputError(f"bad batch shape ({batch}, {height}, {width})")
        if sample_every < 0:
            raise InputError(f"sample_every must be >= 0, got {sample_every}")
        self.batch, self.height, self.width = batch, height, width
        self.num_pixels = batch * height * width
        self.device = wp.get_device(device)
        self.sample_every = sample_every
        self.frames_seen = 0
        self.samples = 0
        self.observers = []
        self._a = wp.empty(self.num_pixels, dtype=wp.float32, device=self.device)
        self._b = wp.empty(self.num_pixels, dtype=wp.float32, device=self.device)

    @property
    def parameters(self) -> dict:
        """The method's parameters, for metadata and reports."""
        return {}

    def image_parameters(self, image: int) -> dict:
        """The parameters of image ``image`` of the batch (its sequence's
        manifest): those of a run of that sequence alone. The statistical and
        Kalman methods have per-image values (the irradiance range, the
        self-fitted model); the others share ``parameters``."""
        return self.parameters

    @property
    def kernel(self) -> str:
        """The step's kernel variant, a name of ``variants`` (default: the
        table's choice for this estimator); tests and bench/ set it to compare
        variants. Setting a name the table does not have, or one that does not
        run on this device or window, raises InputError."""
        return self._kernel

    @kernel.setter
    def kernel(self, name: str) -> None:
        self._kernel = self.variants.check(name, self.device, self.radius)

    def step(self, frames: wp.array, frame_offset: int, corrected: wp.array) -> None:
        """Correct one frame of the batch (at ``frame_offset`` in ``frames``) into
        ``corrected`` at the same position, and update the state."""
        raise NotImplementedError

    def process(self, frames: wp.array, corrected: wp.array | None = None) -> wp.array:
        """Correct a chunk: frames float32 (n*B*H*W,) on the estimator's device.

        With the mean constraint on (``constraint == "mean"``), it runs after
        every frame whose index ``frames_seen`` reaches a multiple of
        CONSTRAINT_EVERY, on the device (a CUDA graph of the chunk records it).

        Returns:
            corrected frames, float32 (n*B*H*W,), normalised units.
        """
        self._check_frames(frames)
        if corrected is None:
            corrected = wp.empty_like(frames)
        for t in range(frames.shape[0] // self.num_pixels):
            self.step(frames, t * self.num_pixels, corrected)
            self.frames_seen += 1
            if self.constraint == "mean" and self.frames_seen % CONSTRAINT_EVERY == 0:
                self.apply_constraint()
            if self.sample_every and self.frames_seen % self.sample_every == 0:
                self._notify()
        return corrected

    @property
    def lookahead(self) -> int:
        """Frames the driver must feed to ``accumulate`` before correcting them
        with ``correct`` (0: a causal estimator, no first pass)."""
        return 0

    def accumulate(self, frames: wp.array) -> None:
        """The first of a non-causal estimator's two passes (``lookahead`` >
        0): add a chunk to the estimate without correcting it; ``correct``
        then corrects the same frames. A causal estimator learns as it
        corrects and has no first pass: raises ValueError."""
        raise ValueError(f"the {self.method} estimator is causal (lookahead 0): it has no first pass; "
                         f"call correct")

    def correct(self, frames: wp.array, corrected: wp.array | None = None) -> wp.array:
        """Correct a chunk for output (what the pipeline calls for every chunk
        it writes): ``process`` for a causal estimator; with a lookahead, the
        second pass, after ``accumulate`` of the same frames."""
        return self.process(frames, corrected)

    def graph_safe(self, num_frames: int) -> bool:
        """Whether ``process`` of ``num_frames`` frames may be captured once as
        a CUDA graph and replayed on later chunks: no host logic per frame,
        and nothing on the host changes but what ``replayed`` advances."""
        return False

    def replayed(self, num_frames: int) -> None:
        """Advance the host-side counters as ``process`` of ``num_frames``
        frames does, for a CUDA graph replay that has just done its device
        work (a graph of ``process`` captured while ``graph_safe(num_frames)``;
        the constraint's schedule follows ``frames_seen``). A subclass whose
        graph-safe ``process`` advances more on the host extends this."""
        self.frames_seen += num_frames

    def constraint_fits(self, num_frames: int) -> bool:
        """Whether chunks of ``num_frames`` from here on see the mean
        constraint at the same places of every chunk (a graph of one replays
        the others): always without the constraint, else when the chunk and
        the frame index are multiples of CONSTRAINT_EVERY."""
        return self.constraint != "mean" or (num_frames % CONSTRAINT_EVERY == 0
                                             and self.frames_seen % CONSTRAINT_EVERY == 0)

    def set_constraint(self, constraint: str) -> None:
        """Choose the long-run constraint of the correction (LMS, RLS):

        - ``mean``: per image of the batch keep mean(g) = 1 and mean(o) = 0
          (g <- g + 1 - mean(g), o <- o - mean(o), kernels/constraint.py)
          every CONSTRAINT_EVERY frames. LMS and RLS admit the trivial
          solution g -> 0, o -> local mean (the error vanishes on a flat
          image) and drift toward it; the shift is uniform over the image,
          so it stops that drift without touching the pixel-to-pixel
          correction (kernels/constraint.py says why a shift, not g/mean(g)).
        - ``none``: the plain method.
        """
        if constraint not in CONSTRAINTS:
            raise InputError(f"constraint must be one of {CONSTRAINTS}, got '{constraint}'")
        self.constraint = constraint
        # the variant (kernels/constraint.py): tests and bench/ set it to compare them
        self.constraint_kernel = "image" if self.device.is_cpu else "tiles"
        self._partial_gain = wp.empty(self.batch * constraint_kernels.TILES, dtype=wp.float64, device=self.device)
        self._partial_offset = wp.empty_like(self._partial_gain)

    def apply_constraint(self) -> None:
        """Shift g and o now (the ``mean`` constraint; see ``set_constraint``)
        with the variant ``constraint_kernel`` (CONSTRAINT_KERNELS)."""
        n = self.height * self.width
        if self.constraint_kernel == "image":
            wp.launch(constraint_kernels.constrain_mean_image, self.batch, inputs=[n],
                      outputs=[self.gain, self.offset], device=self.device)
        elif self.constraint_kernel == "tiles":
            grid = (self.batch, constraint_kernels.TILES)
            wp.launch_tiled(constraint_kernels.sum_gain_offset_tiles, dim=grid, inputs=[n, self.gain, self.offset],
                            outputs=[self._partial_gain, self._partial_offset],
                            block_dim=constraint_kernels.BLOCK_DIM, device=self.device)
            wp.launch_tiled(constraint_kernels.constrain_mean_tiles, dim=grid,
                            inputs=[n, self._partial_gain, self._partial_offset], outputs=[self.gain, self.offset],
                            block_dim=constraint_kernels.BLOCK_DIM, device=self.device)
        else:
            raise InputError(f"constraint kernel must be one of {CONSTRAINT_KERNELS}, got '{self.constraint_kernel}'")

    def finish(self) -> None:
        """End of the sequence (the statistical method uses a partial block)."""

    def invalid_mask(self):
        """(B, H, W) uint8 of pixels without a valid estimate, or None."""
        return None

    def _check_frames(self, frames: wp.array) -> None:
        if frames.device != self.device:
            raise InputError(f"frames are on {frames.device}, the estimator on {self.device}")
        if frames.dtype != wp.float32 or frames.ndim != 1 or frames.shape[0] % self.num_pixels:
            raise InputError(
                f"expected flat float32 frames of a multiple of {self.num_pixels} values, "
                f"got {frames.dtype.__name__} shape {frames.shape}"
            )

    def detector_parameters(self) -> tuple:
        """(a, b): detector gain and offset implied by the correction, as
        wp.array float32 (B*H*W,) (scratch buffers, overwritten on the next
        call)."""
        wp.launch(parameter_kernels.correction_to_detector, self.num_pixels,
                  inputs=[self.gain, self.offset], outputs=[self._a, self._b], device=self.device)
        return self._a, self._b

    def parameter_maps(self) -> tuple:
        """(a, b) as NumPy float32 arrays (B, H, W)."""
        a, b = self.detector_parameters()
        shape = (self.batch, self.height, self.width)
        return a.numpy().reshape(shape), b.numpy().reshape(shape)

    def state_dict(self) -> dict:
        """The estimator's state as host copies: ``state_arrays`` as NumPy
        arrays (their own dtype and flat shape), ``state_scalars`` as Python
        values. ``load_state_dict`` of the result restores the estimator
        exactly (same shape, method and parameters)."""
        state = {name: getattr(self, name).numpy().copy() for name in self.state_arrays}
        state.update({name: getattr(self, name) for name in self.state_scalars})
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore a ``state_dict``; raises InputError on a missing entry or a
        shape/dtype that does not match this estimator."""
        for name in self.state_arrays:
            if name not in state:
                raise InputError(f"saved state has no '{name}'")
            target = getattr(self, name)
            values = np.asarray(state[name])
            if values.shape != tuple(target.shape) or values.dtype != np.dtype(wp.dtype_to_numpy(target.dtype)):
                raise InputError(f"saved state '{name}' is {values.dtype} {values.shape}, expected "
                                 f"{np.dtype(wp.dtype_to_numpy(target.dtype))} {tuple(target.shape)}")
            wp.copy(target, wp.array(np.ascontiguousarray(values), dtype=target.dtype, device=self.device))
        for name in self.state_scalars:
            if name not in state:
                raise InputError(f"saved state has no '{name}'")
            value = state[name]
            setattr(self, name, value.item() if isinstance(value, np.ndarray) else value)

    def _notify(self) -> None:
        if self.observers:
            a, b = self.detector_parameters()
            for observer in self.observers:
                observer(self.samples, a, b)
        self.samples += 1


def strip_rows(num_pixels: int) -> int:
    """Rows per thread of the "strips" kernels for B*H*W pixels: longer strips
    move less halo, shorter ones give more threads. Measured on an H100
    (bench/results/h100_rows_sweep.txt): with up to 2^16 4-pixel quads 1 row is best,
    up to 2^20 quads 2 rows, above that 4 rows."""
    quads = num_pixels // 4
    return 1 if quads <= 1 << 16 else (2 if quads < 1 << 20 else 4)


def collect_history(estimator: Estimator) -> list:
    """Attach an observer that copies every parameter sample to the host.

    Returns the list it fills with (a, b) NumPy float32 (B, H, W) pairs; for
    small data and tests (the model code accumulates on the device instead).
    Each sample is a copy: on the CPU ``numpy()`` is a view of the estimator's
    buffer, which the next sample overwrites.
    """
    history = []
    shape = (estimator.batch, estimator.height, estimator.width)
    estimator.observers.append(lambda k, a, b: history.append((a.numpy().reshape(shape).copy(),
                                                               b.numpy().reshape(shape).copy())))
    return history


def to_device_frames(frames: np.ndarray, device) -> wp.array:
    """Host frames (n, B, H, W) or (n, H, W) float32 -> flat wp.array on ``device``."""
    frames = np.ascontiguousarray(frames, dtype=np.float32).reshape(-1)
    return wp.array(frames, dtype=wp.float32, device=device)
