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
        t_min, t_max: the irradiance range in normalised units. If either is
            None, both are estimated from the first block assuming the array's
            average detector is the identity (mean a = 1, mean b = 0):
            (Tmin + Tmax)/2 = mean over pixels of the block means, and
            Tmax - Tmin = sqrt(12 * (median over pixels of s^2 - sigma_v^2)).
            The correction then equalises every pixel to the array's average
            response.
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
    state_scalars = ("frames_seen", "samples", "in_block", "t_min", "t_max")

    def __init__(self, batch, height, width, device=None, *, block: int = 64, t_min: float | None = None,
                 t_max: float | None = None, noise_var: float = 0.0, smoothing: float = 0.0, causal: bool = True,
                 min_gain: float = 1e-3):
        # one parameter sample per block, taken when the block ends
        super().__init__(batch, height, width, device, sample_every=0)
        if block < 2:
            raise InputError(f"block length must be >= 2 frames, got {block}")
        if (t_min is None) != (t_max is None):
            raise InputError("give both --tmin and --tmax, or neither (estimated from the data)")
        if t_min is not None and not t_max > t_min:
            raise InputError(f"tmax must be > tmin, got tmin={t_min} tmax={t_max}")
        if not noise_var >= 0:
            raise InputError(f"noise variance must be >= 0, got {noise_var}")
        if not 0 <= smoothing < 1:
            raise InputError(f"smoothing must be in [0, 1), got {smoothing}")
        self.block = int(block)
        self.t_min = None if t_min is None else float(t_min)
        self.t_max = None if t_max is None else float(t_max)
        self.estimate_range = t_min is None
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
        # (``_count_invalid``) in slot k * B + image; the first ``blocks_finished`` blocks are used
        self._invalid_sums = wp.zeros(INVALID_SLOTS * batch, dtype=wp.int32, device=dev)
        self.blocks_finished = 0
        self.in_block = 0
        self.last_block_frames = 0
        self.kernel = KERNELS.default(self.device, 0, n)  # the accumulation's variant (``KERNELS``)

    @property
    def parameters(self) -> dict:
        return {"block": self.block, "t_min": self.t_min, "t_max": self.t_max, "noise_var": self.noise_var,
                "smoothing": self.smoothing, "causal": self.causal}

    @property
    def invalid_counts(self) -> list:
        """Invalid pixels of each finished block, per sequence: an int64 (B,)
        array per block (read from the device now, a synchronising copy)."""
        k = self.blocks_finished
        sums = self._invalid_sums.numpy()[:k * self.batch].reshape(k, self.batch).astype(np.int64)
        return list(sums)

    def _count_invalid(self) -> None:
        """Add the finished block's invalid pixels (``invalid``) per image to
        its slot of the device counts; grows the slots on the device (no host
        round trip, a CUDA graph may capture it)."""
        slot = self.blocks_finished * self.batch
        if slot + self.batch > self._invalid_sums.shape[0]:
            grown = wp.zeros(2 * self._invalid_sums.shape[0], dtype=wp.int32, device=self.device)
            wp.copy(grown, self._invalid_sums, count=self._invalid_sums.shape[0])
            self._invalid_sums = grown
        image_pixels = self.height * self.width
        if self.device.is_cpu:
            wp.launch(block_kernels.count_invalid_image, self.batch, inputs=[self.invalid, image_pixels, slot],
                      outputs=[self._invalid_sums], device=self.device)
        else:
            wp.launch(block_kernels.count_invalid, self.num_pixels, inputs=[self.invalid, image_pixels, slot],
                      outputs=[self._invalid_sums], device=self.device)
        self.blocks_finished += 1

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
            self.t_min, self.t_max = self._estimate_range(n)
        wp.launch(block_kernels.finish_block, self.num_pixels,
                  inputs=[n, self.t_min, self.t_max, self.noise_var, self.min_gain, self.smoothing, self.shift,
                          self.mean, self.m2],
                  outputs=[self.detector_gain, self.detector_offset, self.gain, self.offset, self.estimated,
                           self.invalid], device=self.device)
        self._count_invalid()
        self.last_block_frames = int(n)  # L of the sample being notified (the last block may be shorter)
        self.in_block = 0
        self._notify()

    def _estimate_range(self, n: float) -> tuple:
        mean = self.shift.numpy().astype(np.float64) + self.mean.numpy()
        signal = self.m2.numpy().astype(np.float64) / (n - 1.0) - self.noise_var
        live = signal > 0
        if not live.any():
            raise InputError("cannot estimate Tmin/Tmax: no pixel varies above the noise in the first block; "
                             "give --tmin and --tmax")
        width = float(np.sqrt(12.0 * np.median(signal[live])))
        center = float(mean[live].mean())
        return center - 0.5 * width, center + 0.5 * width

    def detector_parameters(self) -> tuple:
        return self.detector_gain, self.detector_offset

    def invalid_mask(self) -> np.ndarray:
        """(B, H, W) uint8, 1 where the last block gave no valid gain."""
        return self.invalid.numpy().reshape(self.batch, self.height, self.width).astype(np.uint8)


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
