"""Driver of the statistical block NUC algorithm (Hayat, Torres et al. 1999)."""

from __future__ import annotations

import numpy as np
import warp as wp

from .errors import InputError
from .estimator import Estimator
from .kernels import block_stats as block_kernels
from .variants import Variant, VariantTable


# The accumulation's kernel variants (kernels/block_stats.py): each adds a
# run of frames to the block moments (and corrects them when asked).

def _launch_image(est, inputs, outputs):
    wp.launch(block_kernels.accumulate_moments_image, est.batch, inputs=inputs + [est.height, est.width],
              outputs=outputs, device=est.device)


def _launch_x4(est, inputs, outputs):
    wp.launch(block_kernels.accumulate_moments_x4, est.num_pixels // 4, inputs=inputs, outputs=outputs,
              device=est.device)


def _launch_pixels(est, inputs, outputs):
    wp.launch(block_kernels.accumulate_moments, est.num_pixels, inputs=inputs, outputs=outputs, device=est.device)


# Blocks of invalid counts the device buffer holds at first (doubled when full).
INVALID_SLOTS = 256


# The variants in order of preference (nuc_warp/variants.py has the rule):
# ``image`` on the CPU (one thread per image, vectorised C++ loops); on CUDA
# ``x4`` (4 pixels per thread, 16-byte loads) when B*H*W % 4 == 0, else (and
# for a buffer that is not 16-byte aligned) ``pixels``.
KERNELS = VariantTable("statistical", [
    Variant("image", _launch_image, devices=("cpu",), default_on=("cpu",)),
    Variant("x4", _launch_x4, default_on=("cuda",), quads=True, fallback="pixels"),
    Variant("pixels", _launch_pixels, default_on=("cuda",)),
])


class StatisticalEstimator(Estimator):
    """Per-pixel mean and variance over blocks of L frames give (a, b) under a
    uniform irradiance in [Tmin, Tmax]; the correction is ``(y - b)/a``.

    Args:
        batch, height, width, device: see ``Estimator``; the parameters are
            sampled once per block, when it ends.
        block: L, frames per block (>= 2).
        t_min, t_max: the irradiance range in normalised units: one value for
            every image of the batch, or a sequence of B values (one per
            image). If either is None, both are estimated per image from its
            own first block, assuming the image's average detector is the
            identity (mean a = 1, mean b = 0): (Tmin + Tmax)/2 = mean over
            its pixels of the block means, and Tmax - Tmin = sqrt(12 *
            (median over its pixels of s^2 - sigma_v^2)), over the pixels
            whose s^2 exceeds sigma_v^2. The correction then equalises every
            pixel to its array's average response, and a sequence's result
            does not depend on the others of its batch.
        noise_var: sigma_v^2 in normalised units^2 (default 0; measure it on a
            flat-field sequence with ``temporal_noise_variance``).
        smoothing: s in [0, 1): each block's estimate is blended with the
            previous one, a <- s*a_prev + (1 - s)*a_block.
        causal: correct block k with the estimate of block k-1 (one pass,
            the first block stays uncorrected, a = 1, b = 0). Otherwise the
            driver reads each block twice and corrects it with its own estimate.
        min_gain: smallest a accepted as valid (default 1e-3).

    Pixels whose block variance does not exceed sigma_v^2 (dead, saturated or
    static) get no valid gain: they keep the previous block's estimate (the
    identity before any valid block), are flagged in ``invalid`` and counted
    in ``invalid_counts``; their corrected output stays finite.

    Attributes:
        t_min, t_max: the range of each image, NumPy float64 (B,); None
            until the first block ends when estimated.
        range_min, range_max: the same as wp.array float32 (B,) on the
            device, read by the block-end kernel.
        image_names: names of the batch's images for error messages (the
            driver sets them; default "image k of the batch").
        gain, offset: correction g = 1/a, o = -b/a, wp.array float32 (B*H*W,).
        detector_gain, detector_offset: a, b, wp.array float32 (B*H*W,).
        invalid: wp.array int32 (B*H*W,), 1 where the last block was invalid.
        invalid_counts: invalid pixels of each finished block, per sequence: a
            list with an int64 (B,) array per block. Counted on the device at
            each block end (no host round trip, so a CUDA graph may capture
            one) and read to the host only when this is read.
        kernel: the accumulation's variant, a name of ``KERNELS`` (default:
            its choice for the device and B*H*W); tests and bench/ set it to
            compare variants.
    """

    method = "statistical"
    variants = KERNELS
    kernel_modules = Estimator.kernel_modules + (block_kernels,)
    state_arrays = ("gain", "offset", "detector_gain", "detector_offset", "shift", "mean", "m2", "estimated",
                    "invalid")
    state_scalars = ("frames_seen", "samples", "in_block")
    # the per-image range (host float64 (B,) or None), saved beside the scalars
    range_state = ("t_min", "t_max")

    def __init__(self, batch, height, width, device=None, *, block: int = 64, t_min: float | None = None,
                 t_max: float | None = None, noise_var: float = 0.0, smoothing: float = 0.0, causal: bool = True,
                 min_gain: float = 1e-3):
        # one parameter sample per block, taken when the block ends
        super().__init__(batch, height, width, device, sample_every=0)
        if block < 2:
            raise InputError(f"block length must be >= 2 frames, got {block}")
        if (t_min is None) != (t_max is None):
            raise InputError("give both --tmin and --tmax, or neither (estimated from the data)")
        if not noise_var >= 0:
            raise InputError(f"noise variance must be >= 0, got {noise_var}")
        if not 0 <= smoothing < 1:
            raise InputError(f"smoothing must be in [0, 1), got {smoothing}")
        self.block = int(block)
        self.estimate_range = t_min is None
        self.image_names = None
        self.range_min = wp.zeros(batch, dtype=wp.float32, device=self.device)
        self.range_max = wp.zeros(batch, dtype=wp.float32, device=self.device)
        self.t_min = self.t_max = None
        if t_min is not None:
            self.set_range(t_min, t_max)
        self.noise_var, self.smoothing = float(noise_var), float(smoothing)
        self.causal, self.min_gain = bool(causal), float(min_gain)
        n, dev = self.num_pixels, self.device
        self.gain = wp.ones(n, dtype=wp.float32, device=dev)
        self.offset = wp.zeros(n, dtype=wp.float32, device=dev)
        self.detector_gain = wp.ones(n, dtype=wp.float32, device=dev)
        self.detector_offset = wp.zeros(n, dtype=wp.float32, device=dev)
        self.shift = wp.zeros(n, dtype=wp.float32, device=dev)
        self.mean = wp.zeros(n, dtype=wp.float32, device=dev)
        self.m2 = wp.zeros(n, dtype=wp.float32, device=dev)
        self.estimated = wp.zeros(n, dtype=wp.int32, device=dev)
        self.invalid = wp.zeros(n, dtype=wp.int32, device=dev)
        # invalid pixels per finished block and image, counted on the device
        # (by the block-end kernel) in slot k * B + image; the first ``blocks_finished`` blocks are used
        self._invalid_sums = wp.zeros(INVALID_SLOTS * batch, dtype=wp.int32, device=dev)
        self.blocks_finished = 0
        self.in_block = 0
        self.last_block_frames = 0
        self.kernel = KERNELS.default(self.device, 0, n)  # the accumulation's variant (``KERNELS``)

    @property
    def parameters(self) -> dict:
        """The parameters of the batch: a per-image value (the range) is one
        number where all images share it, else a list of B."""
        return {"block": self.block, "t_min": _shared(self.t_min), "t_max": _shared(self.t_max),
                "noise_var": self.noise_var, "smoothing": self.smoothing, "causal": self.causal}

    def image_parameters(self, image: int) -> dict:
        """The parameters of image ``image`` of the batch (the manifest of its
        sequence): those of a run of that sequence alone."""
        return {**self.parameters, "t_min": _at(self.t_min, image), "t_max": _at(self.t_max, image)}

    def image_name(self, image: int) -> str:
        return self.image_names[image] if self.image_names else f"image {image} of the batch"

    def set_range(self, t_min, t_max) -> None:
        """Set the irradiance range: one value for every image or B values
        (host float64 ``t_min``/``t_max`` and the device ``range_min``/``range_max``)."""
        lo, hi = (np.broadcast_to(np.asarray(v, dtype=np.float64).reshape(-1), (self.batch,)).copy()
                  if np.size(v) in (1, self.batch) else None for v in (t_min, t_max))
        if lo is None or hi is None:
            raise InputError(f"the irradiance range is one value or one per sequence ({self.batch}), got "
                             f"{np.size(t_min)} and {np.size(t_max)}")
        bad = np.flatnonzero(~(hi > lo))
        if bad.size:
            k = int(bad[0])
            where = f" ({self.image_name(k)})" if np.size(t_min) > 1 else ""
            raise InputError(f"tmax must be > tmin, got tmin={lo[k]:g} tmax={hi[k]:g}{where}")
        self.t_min, self.t_max = lo, hi
        for target, values in ((self.range_min, lo), (self.range_max, hi)):  # in place: launches keep their arrays
            wp.copy(target, wp.array(values.astype(np.float32), dtype=wp.float32, device=self.device))

    @property
    def invalid_counts(self) -> list:
        """Invalid pixels of each finished block, per sequence: an int64 (B,)
        array per block (read from the device now, a synchronising copy)."""
        k = self.blocks_finished
        sums = self._invalid_sums.numpy()[:k * self.batch].reshape(k, self.batch).astype(np.int64)
        return list(sums)

    def _invalid_slot(self) -> int:
        """The finished block's first slot (block * B) in the device counts,
        which the block-end kernel adds its invalid pixels to; grows the slots
        on the device (no host round trip, a CUDA graph may capture it)."""
        slot = self.blocks_finished * self.batch
        if slot + self.batch > self._invalid_sums.shape[0]:
            grown = wp.zeros(2 * self._invalid_sums.shape[0], dtype=wp.int32, device=self.device)
            wp.copy(grown, self._invalid_sums, count=self._invalid_sums.shape[0])
            self._invalid_sums = grown
        return slot

    @property
    def lookahead(self) -> int:
        """Frames the driver must accumulate before correcting them (0: causal)."""
        return 0 if self.causal else self.block

    def step(self, frames, frame_offset, corrected):
        self._accumulate(frames, frame_offset, 1, corrected, write=True)

    def process(self, frames, corrected=None):
        """Causal correction of a chunk: one launch per run of frames up to
        the next block end (the moments stay in registers over the run)."""
        corrected = wp.empty_like(frames) if corrected is None else corrected
        self._runs(frames, corrected, write=True)
        return corrected

    def accumulate(self, frames: wp.array) -> None:
        """Non-causal first pass: add a chunk to the block moments only (a
        block's estimate is made when its last frame is added)."""
        if not self.lookahead:
            super().accumulate(frames)  # raises: the causal method has one pass
        self._runs(frames, frames, write=False)

    def _runs(self, frames, corrected, write):
        self._check_frames(frames)
        total = frames.shape[0] // self.num_pixels
        t = 0
        while t < total:
            run = min(total - t, self.block - self.in_block)
            self._accumulate(frames, t * self.num_pixels, run, corrected, write)
            self.frames_seen += run
            t += run

    def correct(self, frames: wp.array, corrected: wp.array | None = None) -> wp.array:
        """Causal: ``process``. Non-causal, the second pass: correct a chunk
        with the current estimate (of its block, accumulated first)."""
        from .kernels import parameters as parameter_kernels

        if not self.lookahead:
            return self.process(frames, corrected)
        corrected = wp.empty_like(frames) if corrected is None else corrected
        for t in range(frames.shape[0] // self.num_pixels):
            wp.launch(parameter_kernels.apply_correction, self.num_pixels,
                      inputs=[frames, t * self.num_pixels, self.gain, self.offset], outputs=[corrected],
                      device=self.device)
        return corrected

    def finish(self) -> None:
        """End of the sequence: a partial last block of >= 2 frames is used."""
        if self.in_block >= 2:
            self._finish_block()
        self.in_block = 0

    def _accumulate(self, frames, frame_offset, num_frames, corrected, write):
        inputs = [frames, frame_offset, num_frames, float(self.in_block + 1), self.gain, self.offset, int(write)]
        self.in_block += num_frames
        outputs = [self.shift, self.mean, self.m2, corrected]
        arrays = (frames, corrected, self.gain, self.offset, *outputs[:3])
        self.variants.for_step(self.kernel, self.num_pixels, frame_offset, arrays).launch(self, inputs, outputs)
        if self.in_block == self.block:
            self._finish_block()

    def _finish_block(self):
        n = float(self.in_block)
        if self.t_min is None:
            self.set_range(*self._estimate_range(n))
        self.launch_block_end(n, self._invalid_slot())
        self.blocks_finished += 1
        self.last_block_frames = int(n)  # L of the sample being notified (the last block may be shorter)
        self.in_block = 0
        self._notify()

    def launch_block_end(self, n: float, slot: int) -> None:
        """The block-end kernel on the moments of ``n`` frames, counting the
        invalid pixels in ``slot`` (no host work: ``_finish_block`` adds the
        observers)."""
        wp.launch(block_kernels.finish_block, self.num_pixels,
                  inputs=[n, self.height * self.width, self.range_min, self.range_max, self.noise_var,
                          self.min_gain, self.smoothing, self.shift, self.mean, self.m2],
                  outputs=[self.detector_gain, self.detector_offset, self.gain, self.offset, self.estimated,
                           self.invalid, slot, self._invalid_sums], device=self.device)

    def _estimate_range(self, n: float) -> tuple:
        """(t_min, t_max) of each image, float64 (B,), from its own moments of
        the first block (one host read of the moments, at that block only)."""
        shape = (self.batch, self.height * self.width)
        mean = (self.shift.numpy().astype(np.float64) + self.mean.numpy()).reshape(shape)
        signal = (self.m2.numpy().astype(np.float64) / (n - 1.0) - self.noise_var).reshape(shape)
        t_min, t_max = np.empty(self.batch), np.empty(self.batch)
        for k in range(self.batch):
            live = signal[k] > 0
            if not live.any():
                what = f" of {self.image_name(k)}" if self.batch > 1 or self.image_names else ""
                raise InputError(f"cannot estimate Tmin/Tmax{what}: no pixel varies above the noise in the first "
                                 "block; give --tmin and --tmax")
            width = float(np.sqrt(12.0 * np.median(signal[k][live])))
            center = float(mean[k][live].mean())
            t_min[k], t_max[k] = center - 0.5 * width, center + 0.5 * width
        return t_min, t_max

    def state_dict(self) -> dict:
        state = super().state_dict()
        state.update({name: None if getattr(self, name) is None else getattr(self, name).copy()
                      for name in self.range_state})
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore a ``state_dict``. The range is B values, or one (the
        checkpoint of an earlier version, whose batch shared one range: a
        resumed run goes on with it), or None (not estimated yet)."""
        super().load_state_dict(state)
        for name in self.range_state:
            if name not in state:
                raise InputError(f"saved state has no '{name}'")
        if state["t_min"] is None or state["t_max"] is None:
            if not self.estimate_range:
                raise InputError("saved state has no irradiance range, this run gives --tmin/--tmax")
            self.t_min = self.t_max = None
        else:
            self.set_range(state["t_min"], state["t_max"])

    def detector_parameters(self) -> tuple:
        return self.detector_gain, self.detector_offset

    def invalid_mask(self) -> np.ndarray:
        """(B, H, W) uint8, 1 where the last block gave no valid gain."""
        return self.invalid.numpy().reshape(self.batch, self.height, self.width).astype(np.uint8)


def _shared(values):
    """One number where all of ``values`` agree (or None), else a list."""
    if values is None:
        return None
    values = [float(v) for v in np.ravel(values)]
    return values[0] if all(v == values[0] for v in values) else values


def _at(values, image):
    return None if values is None else float(np.ravel(values)[image])


def temporal_noise_variance(frames, chunk_frames: int = 64) -> float:
    """sigma_v^2 from a flat-field (static, uniform) sequence in normalised
    units: the mean over pixels of each pixel's temporal variance (unbiased).

    Args:
        frames: an array (T, H, W) already in normalised units, or a
            ``FrameReader`` (streamed in chunks, float64 sums).
    """
    from .io import ArrayReader, FrameReader

    reader = frames if isinstance(frames, FrameReader) else ArrayReader(np.asarray(frames), full_scale=1.0)
    if reader.num_frames < 2:
        raise InputError(f"need a flat-field sequence of at least 2 frames, got {reader.num_frames}")
    shift = reader.read(0, 1)[0].astype(np.float64)
    s1 = np.zeros_like(shift)
    s2 = np.zeros_like(shift)
    for _, chunk in reader.chunks(chunk_frames):
        d = chunk.astype(np.float64) - shift
        s1 += d.sum(axis=0)
        s2 += (d * d).sum(axis=0)
    n = reader.num_frames
    return float(((s2 - s1 * s1 / n) / (n - 1)).mean())
