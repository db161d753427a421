"""Driver of the LMS (Scribner / Torres) scene-based NUC estimator."""

from __future__ import annotations

import warp as wp

from .errors import InputError
from .estimator import Estimator
from .kernels import lms as lms_kernels

NEIGHBOURHOODS = ("box", "cross")


class LMSEstimator(Estimator):
    """Per-frame LMS: ``x = g*y + o``, ``E = x - mean_window(x)``,
    ``g -= eta*E*y``, ``o -= eta*E``; g = 1, o = 0 at start.

    Args:
        batch, height, width, device, sample_every: see ``Estimator``.
        step: eta, for frames in normalised units (counts / full scale), so it
            does not depend on the bit depth.
        window: odd window size k (k x k box, or the cross of arm (k-1)/2).
        neighbourhood: ``box`` (k x k including the centre) or ``cross``
            (row and column through the centre, centre excluded; k = 3 is the
            4-neighbour mean).
        adaptive: use ``eta / (1 + var)``, var the raw frame's local variance.

    Attributes:
        gain, offset: g, o after the last step, wp.array float32 (B*H*W,).
    """

    method = "lms"

    def __init__(self, batch, height, width, device=None, *, step: float = 0.05, window: int = 3,
                 neighbourhood: str = "box", adaptive: bool = False, sample_every: int = 0):
        super().__init__(batch, height, width, device, sample_every)
        if not (step > 0 and step < 2):
            raise InputError(f"LMS step must be in (0, 2), got {step}")
        if window < 3 or window % 2 == 0:
            raise InputError(f"LMS window must be an odd size >= 3, got {window}")
        if neighbourhood not in NEIGHBOURHOODS:
            raise InputError(f"neighbourhood must be one of {NEIGHBOURHOODS}, got '{neighbourhood}'")
        if window > min(height, width):
            raise InputError(f"LMS window {window} is larger than the {height}x{width} frame")
        self.step_size = float(step)
        self.window = int(window)
        self.neighbourhood = neighbourhood
        self.adaptive = bool(adaptive)
        n = self.num_pixels
        self.gain = wp.ones(n, dtype=wp.float32, device=self.device)
        self.offset = wp.zeros(n, dtype=wp.float32, device=self.device)
        self._gain_next = wp.empty(n, dtype=wp.float32, device=self.device)
        self._offset_next = wp.empty(n, dtype=wp.float32, device=self.device)
        # The per-image kernel runs vectorised C++ row loops: right for Warp's
        # serial CPU backend, wrong for a GPU (B threads, uncoalesced).
        self.use_image_kernel = self.device.is_cpu and self.window == 3
        self._scratch = wp.empty(4 * batch * width if self.use_image_kernel else 1, dtype=wp.float32,
                                 device=self.device)
        self.use_3x3_kernel = True  # elsewhere, a 3x3 window runs the unrolled per-pixel kernel
        # CUDA kernel variant: 1 or 4 pixels per thread (update_lms_3x3 or
        # update_lms_3x3_x4); on an H100 at (16, 512, 640) 4 ran at 42 % of the
        # copy bandwidth and 1 at 37 % (bench/ case lms_px1). A 4x8 strip per
        # thread sliding down the rows was tried and ran at 8 % (removed).
        self.pixels_per_thread = 4

    @property
    def parameters(self) -> dict:
        return {"step": self.step_size, "window": self.window, "neighbourhood": self.neighbourhood,
                "adaptive": self.adaptive}

    def graph_safe(self, num_frames):
        # an even number of ping-pong swaps leaves the state where it started
        return not self.observers and not self.sample_every and num_frames % 2 == 0

    def step(self, frames, frame_offset, corrected):
        cross = int(self.neighbourhood == "cross")
        outputs = [self._gain_next, self._offset_next, corrected]
        if self.use_image_kernel:
            wp.launch(lms_kernels.update_lms_image, self.batch,
                      inputs=[frames, frame_offset, self.gain, self.offset, self.height, self.width, cross,
                              self.step_size, int(self.adaptive), self._scratch],
                      outputs=outputs, device=self.device)
        elif self.window == 3 and self.use_3x3_kernel:
            inputs = [frames, frame_offset, self.gain, self.offset, self.height, self.width, cross, self.step_size,
                      int(self.adaptive)]
            if self.pixels_per_thread == 4:
                wp.launch(lms_kernels.update_lms_3x3_x4, self.batch * self.height * ((self.width + 3) // 4),
                          inputs=inputs, outputs=outputs, device=self.device)
            else:
                wp.launch(lms_kernels.update_lms_3x3, self.num_pixels, inputs=inputs, outputs=outputs,
                          device=self.device)
        else:
            wp.launch(lms_kernels.update_lms_pixels, self.num_pixels,
                      inputs=[frames, frame_offset, self.gain, self.offset, self.height, self.width,
                              self.window // 2, cross, self.step_size, int(self.adaptive)],
                      outputs=outputs, device=self.device)
        self.gain, self._gain_next = self._gain_next, self.gain
        self.offset, self._offset_next = self._offset_next, self.offset
