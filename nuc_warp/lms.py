"""Driver of the LMS (Scribner / Torres) scene-based NUC estimator."""

from __future__ import annotations

import warp as wp

from .errors import InputError
from .estimator import Estimator, strip_rows, strips_fit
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
        constraint: ``mean`` (default: keep mean(g) = 1, mean(o) = 0 per image,
            which stops the drift toward g -> 0) or ``none`` (the plain
            method); see ``Estimator.set_constraint``.

    Attributes:
        gain, offset: g, o after the last step, wp.array float32 (B*H*W,).
        kernel: the kernel variant (``KERNELS``, default ``default_kernel``);
            tests and bench/ set it to compare variants.
        rows_per_thread: strip height of the "strips" kernel (estimator.strip_rows).
    """

    method = "lms"

    def __init__(self, batch, height, width, device=None, *, step: float = 0.05, window: int = 3,
                 neighbourhood: str = "box", adaptive: bool = False, constraint: str = "mean",
                 sample_every: int = 0):
        super().__init__(batch, height, width, device, sample_every)
        self.set_constraint(constraint)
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
        self.kernel = default_kernel(self.device, self.window, width)
        self.rows_per_thread = strip_rows(self.num_pixels)  # the "strips" kernel: rows per CUDA thread
        self._scratch = wp.empty(4 * batch * width, dtype=wp.float32, device=self.device)  # "image" rows

    @property
    def parameters(self) -> dict:
        return {"step": self.step_size, "window": self.window, "neighbourhood": self.neighbourhood,
                "adaptive": self.adaptive, "constraint": self.constraint}

    def graph_safe(self, num_frames):
        # an even number of ping-pong swaps leaves the state where it started
        return (not self.observers and not self.sample_every and num_frames % 2 == 0
                and self.constraint_fits(num_frames))

    def step(self, frames, frame_offset, corrected):
        cross = int(self.neighbourhood == "cross")
        state = [self.gain, self.offset]
        outputs = [self._gain_next, self._offset_next, corrected]
        common = [self.height, self.width, cross, self.step_size, int(self.adaptive)]
        kernel = self.kernel
        if kernel == "strips" and not strips_fit(self.width, frame_offset, frames, corrected, *state, *outputs[:2]):
            kernel = "3x3_x4"  # e.g. frames in a buffer that is not 16-byte aligned
        if kernel == "image":
            wp.launch(lms_kernels.update_lms_image, self.batch,
                      inputs=[frames, frame_offset, *state, *common, self._scratch], outputs=outputs,
                      device=self.device)
        elif kernel == "strips":
            k = self.rows_per_thread
            wp.launch(lms_kernels.STRIPS_KERNELS[(bool(cross), self.adaptive)],
                      self.batch * (-(-self.height // k)) * (self.width // 4),
                      inputs=[frames, frame_offset, *state, self.height, self.width, self.step_size, k],
                      outputs=outputs, device=self.device)
        elif kernel == "3x3_x4":
            wp.launch(lms_kernels.update_lms_3x3_x4, self.batch * self.height * ((self.width + 3) // 4),
                      inputs=[frames, frame_offset, *state, *common], outputs=outputs, device=self.device)
        elif kernel == "3x3":
            wp.launch(lms_kernels.update_lms_3x3, self.num_pixels, inputs=[frames, frame_offset, *state, *common],
                      outputs=outputs, device=self.device)
        else:
            wp.launch(lms_kernels.update_lms_pixels, self.num_pixels,
                      inputs=[frames, frame_offset, *state, self.height, self.width, self.window // 2, cross,
                              self.step_size, int(self.adaptive)],
                      outputs=outputs, device=self.device)
        self.gain, self._gain_next = self._gain_next, self.gain
        self.offset, self._offset_next = self._offset_next, self.offset


KERNELS = ("image", "strips", "3x3_x4", "3x3", "pixels")


def default_kernel(device, window: int, width: int) -> str:
    """The LMS kernel variant (kernels/lms.py) for a device and window.

    CPU, 3x3: ``image`` (one thread per image, vectorised C++ rows; Warp's CPU
    backend runs a launch as one serial loop). CUDA, 3x3: ``strips`` (4 columns
    x ``rows_per_thread`` rows per thread, 16-byte loads) when W % 4 == 0, else
    ``3x3_x4``. Larger windows: ``pixels``.
    """
    if window != 3:
        return "pixels"
    if device.is_cpu:
        return "image"
    return "strips" if width % 4 == 0 else "3x3_x4"
