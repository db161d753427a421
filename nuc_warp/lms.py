"""Driver of the LMS (Scribner / Torres) scene-based NUC estimator."""

from __future__ import annotations

import numpy as np
import warp as wp

from . import reference
from .errors import InputError
from .estimator import Estimator, strip_rows
from .kernels import constraint as constraint_kernels
from .kernels import lms as lms_kernels
from .variants import Variant, VariantTable

NEIGHBOURHOODS = ("box", "cross")


# Step bound. Linearised for one frame, the update moves the corrected frame
# by dx = -eta*D*(I - A)*x, A the window mean (a row-stochastic operator) and
# D = diag(1 + y^2) (dx_i = dg_i*y_i + do_i = -eta*E_i*(y_i^2 + 1)). The step
# is stable while eta*lambda_max(D(I - A)) < 2, and lambda_max(D(I - A)) <=
# max(1 + y^2) * lambda_max(I - A) (A = C^-1 K with K symmetric, C the window
# counts: a Rayleigh quotient). On normalised frames y <= 1, so max(1 + y^2)
# = 2. lambda_max(I - A): 4/3 for the 3x3 box (the mode alternating along one
# axis, constant along the other; the borders only lower it), and at most 2
# for any window (the eigenvalues of a mean are >= -1), which the 3x3 cross
# reaches (the checkerboard). Hence eta < 2/(2 * 4/3) = 0.75 for the 3x3 box
# and eta < 2/(2 * 2) = 0.5 for every other window (tight for the 3x3 cross,
# conservative for larger windows). The adaptive step and the gate only lower
# eta, so the bound holds for them too. The analysis is per frame; that
# moving scenes stay stable below it is tested (tests/test_lms.py).
MAX_Y = 1.0  # normalised frames: counts / full scale


def step_bound(window: int, neighbourhood: str) -> float:
    """The largest stable LMS step (exclusive) for frames with 0 <= y <= 1."""
    lambda_max = 4.0 / 3.0 if (window == 3 and neighbourhood == "box") else 2.0  # of I - A
    return 2.0 / ((1.0 + MAX_Y * MAX_Y) * lambda_max)


MIN_ADAPTIVE_SCALE = 1e-4  # normalised units: the reference deviation of a flat first frame


def reference_deviation(frame: np.ndarray, radius: int, cross: bool) -> float:
    """The adaptive step's default reference deviation: the square root of the
    median, over the pixels of a frame (B, H, W) in normalised units, of the
    local variance the step uses (window plus centre), at least
    ``MIN_ADAPTIVE_SCALE``. Normalised units."""
    median = float(np.median(reference.local_variance(frame.astype(np.float64), radius, cross)))
    return max(float(np.sqrt(median)), MIN_ADAPTIVE_SCALE)


# The step's kernel variants (kernels/lms.py): one launch per step, each
# reading the state (gain, offset), writing the next state (_gain_next,
# _offset_next) and the corrected frame. ``inv_var``: the adaptive step's
# 1/scale^2 (0 without it).

def _launch_image(est, frames, frame_offset, corrected, inv_var):
    wp.launch(lms_kernels.update_lms_image, est.batch,
              inputs=[frames, frame_offset, est.gain, est.offset, *est._common(inv_var), est.gate, est.last_update,
                      est._scratch],
              outputs=[est._gain_next, est._offset_next, corrected], device=est.device)


def _launch_strips(est, frames, frame_offset, corrected, inv_var):
    k = est.rows_per_thread
    wp.launch(lms_kernels.STRIPS_KERNELS[(est.neighbourhood == "cross", est.adaptive)],
              est.batch * (-(-est.height // k)) * (est.width // 4),
              inputs=[frames, frame_offset, est.gain, est.offset, est.height, est.width, est.step_size, inv_var, k],
              outputs=[est._gain_next, est._offset_next, corrected], device=est.device)


def _launch_3x3_x4(est, frames, frame_offset, corrected, inv_var):
    wp.launch(lms_kernels.update_lms_3x3_x4, est.batch * est.height * ((est.width + 3) // 4),
              inputs=[frames, frame_offset, est.gain, est.offset, *est._common(inv_var)],
              outputs=[est._gain_next, est._offset_next, corrected], device=est.device)


def _launch_3x3(est, frames, frame_offset, corrected, inv_var):
    wp.launch(lms_kernels.update_lms_3x3, est.num_pixels,
              inputs=[frames, frame_offset, est.gain, est.offset, *est._common(inv_var), est.gate, est.last_update],
              outputs=[est._gain_next, est._offset_next, corrected], device=est.device)


def _launch_pixels(est, frames, frame_offset, corrected, inv_var):
    wp.launch(lms_kernels.update_lms_pixels, est.num_pixels,
              inputs=[frames, frame_offset, est.gain, est.offset, est.height, est.width, est.window // 2,
                      int(est.neighbourhood == "cross"), est.step_size, int(est.adaptive), inv_var, est.gate,
                      est.last_update],
              outputs=[est._gain_next, est._offset_next, corrected], device=est.device)


# The LMS variants in order of preference (nuc_warp/variants.py has the rule):
# CPU, 3x3: ``image`` (one thread per image, vectorised C++ rows; Warp's CPU
# backend runs a launch as one serial loop). CUDA, 3x3: ``strips`` (4 columns
# x ``rows_per_thread`` rows per thread, 16-byte loads) when W % 4 == 0, else
# (and for a buffer that is not 16-byte aligned) ``3x3_x4``, 4 pixels of a
# row per thread; with a gate ``3x3``, one pixel per thread. Larger windows:
# ``pixels``.
KERNELS = VariantTable("LMS", [
    Variant("image", _launch_image, devices=("cpu",), default_on=("cpu",), max_radius=1, gate=True),
    Variant("strips", _launch_strips, default_on=("cuda",), max_radius=1, quads=True, fallback="3x3_x4"),
    Variant("3x3_x4", _launch_3x3_x4, default_on=("cuda",), max_radius=1, fallback="3x3"),
    Variant("3x3", _launch_3x3, default_on=("cuda",), max_radius=1, gate=True),
    Variant("pixels", _launch_pixels, default_on=("cpu", "cuda"), gate=True),
])


class LMSEstimator(Estimator):
    """Per-frame LMS: ``x = g*y + o``, ``E = x - mean_window(x)``,
    ``g -= eta*E*y``, ``o -= eta*E``; g = 1, o = 0 at start.

    Args:
        batch, height, width, device, sample_every: see ``Estimator``.
        step: eta, for frames in normalised units (counts / full scale), so it
            does not depend on the bit depth; in (0, ``step_bound``): 0.75 for
            the 3x3 box, 0.5 for other windows (stable for 0 <= y <= 1).
        window: odd window size k (k x k box, or the cross of arm (k-1)/2).
        neighbourhood: ``box`` (k x k including the centre) or ``cross``
            (row and column through the centre, centre excluded; k = 3 is the
            4-neighbour mean).
        adaptive: use ``eta / (1 + var / adaptive_scale^2)``, var the raw
            frame's local variance (window plus centre, normalised units^2):
            the step shrinks where the scene has edges, which a fixed step
            burns in as ghosts behind moving objects.
        adaptive_scale: the local standard deviation, normalised units, at
            which the adaptive step is halved; None (default): that of the
            batch's first frame (``reference_deviation``: the median local
            variance over its pixels), so a typical pixel gets eta/2 and an
            edge much less, whatever the data's contrast.
        gate: gated LMS (Hardie et al. 2009), normalised units: a pixel's g and
            o change only on frames where its raw value differs by more than
            ``gate`` from its value at its last update (the first frame is the
            first reference); 0 (default) updates every frame.
        constraint: ``mean`` (default: keep mean(g) = 1, mean(o) = 0 per image,
            which stops the drift toward g -> 0) or ``none`` (the plain
            method); see ``Estimator.set_constraint``.

    Attributes:
        gain, offset: g, o after the last step, wp.array float32 (B*H*W,).
        last_update: with a gate, each pixel's raw value at its last update,
            wp.array float32 (B*H*W,), normalised units.
        kernel: the kernel variant, a name of ``KERNELS`` (default: its
            choice for the device, window and gate); tests and bench/ set it
            to compare variants. A gated step runs on a variant with a gate
            (``3x3`` for those without).
        rows_per_thread: strip height of the "strips" kernel (estimator.strip_rows).
    """

    method = "lms"
    variants = KERNELS
    kernel_modules = Estimator.kernel_modules + (constraint_kernels, lms_kernels)

    def __init__(self, batch, height, width, device=None, *, step: float = 0.05, window: int = 3,
                 neighbourhood: str = "box", adaptive: bool = False, adaptive_scale: float | None = None,
                 gate: float = 0.0, constraint: str = "mean", sample_every: int = 0):
        super().__init__(batch, height, width, device, sample_every)
        self.set_constraint(constraint)
        if window < 3 or window % 2 == 0:
            raise InputError(f"LMS window must be an odd size >= 3, got {window}")
        if neighbourhood not in NEIGHBOURHOODS:
            raise InputError(f"neighbourhood must be one of {NEIGHBOURHOODS}, got '{neighbourhood}'")
        bound = step_bound(window, neighbourhood)
        if not (step > 0 and step < bound):
            raise InputError(f"LMS step must be in (0, {bound:g}) for the {window}x{window} {neighbourhood} window "
                             f"(stable for frames in normalised units), got {step}")
        if window > min(height, width):
            raise InputError(f"LMS window {window} is larger than the {height}x{width} frame")
        if adaptive_scale is not None and not 0 < adaptive_scale < float("inf"):
            raise InputError(f"LMS adaptive scale must be a positive number, got {adaptive_scale}")
        if not gate >= 0 or gate == float("inf"):
            raise InputError(f"LMS gate must be >= 0 (0: off), got {gate}")
        self.step_size = float(step)
        self.window = int(window)
        self.neighbourhood = neighbourhood
        self.adaptive = bool(adaptive)
        self.adaptive_scale = None if adaptive_scale is None else float(adaptive_scale)
        self.gate = float(gate)
        n = self.num_pixels
        self.gain = wp.ones(n, dtype=wp.float32, device=self.device)
        self.offset = wp.zeros(n, dtype=wp.float32, device=self.device)
        self._gain_next = wp.empty(n, dtype=wp.float32, device=self.device)
        self._offset_next = wp.empty(n, dtype=wp.float32, device=self.device)
        # the gate's reference frame, updated in place; a placeholder when ungated
        self.last_update = wp.zeros(n if self.gate else 1, dtype=wp.float32, device=self.device)
        if self.gate:
            self.state_arrays = Estimator.state_arrays + ("last_update",)
        if self.adaptive:  # set from the first frame when not given
            self.state_scalars = Estimator.state_scalars + ("adaptive_scale",)
        self.kernel = KERNELS.default(self.device, self.radius, width, gate=self.gate > 0)
        self.rows_per_thread = strip_rows(self.num_pixels)  # the "strips" kernel: rows per CUDA thread
        self._scratch = wp.empty(4 * batch * width, dtype=wp.float32, device=self.device)  # "image" rows

    @property
    def radius(self) -> int:
        return self.window // 2

    @property
    def parameters(self) -> dict:
        params = {"step": self.step_size, "window": self.window, "neighbourhood": self.neighbourhood,
                  "adaptive": self.adaptive, "constraint": self.constraint}
        if self.adaptive:
            params["adaptive_scale"] = self.adaptive_scale  # None until the first frame
        if self.gate:
            params["gate"] = self.gate
        return params

    def graph_safe(self, num_frames):
        # an even number of ping-pong swaps leaves the state where it started
        # (last_update is written in place); the first frame seeds the gate's
        # last_update and the adaptive step's reference from the host, so
        # that chunk runs eagerly
        first = (self.gate and self.frames_seen == 0) or (self.adaptive and self.adaptive_scale is None)
        return (not self.observers and not self.sample_every and num_frames % 2 == 0 and not first
                and self.constraint_fits(num_frames))

    def step_kernel(self, frame_offset, frames, corrected) -> str:
        """The variant that runs this step: ``kernel``, or down its fallbacks
        the first that can (a buffer not 16-byte aligned, a gate)."""
        arrays = (frames, corrected, self.gain, self.offset, self._gain_next, self._offset_next)
        return self.variants.for_step(self.kernel, self.width, frame_offset, arrays, gate=self.gate > 0).name

    def _common(self, inv_var):
        """The launch arguments the 3x3 kernels share after the state."""
        return [self.height, self.width, int(self.neighbourhood == "cross"), self.step_size, int(self.adaptive),
                inv_var]

    def step(self, frames, frame_offset, corrected):
        if self.gate and self.frames_seen == 0:  # the first frame is the gate's first reference
            wp.copy(self.last_update, frames, 0, frame_offset, self.num_pixels)
        if self.adaptive and self.adaptive_scale is None:  # once: a host copy of the first frame
            first = frames[frame_offset:frame_offset + self.num_pixels].numpy()
            self.adaptive_scale = reference_deviation(first.reshape(self.batch, self.height, self.width),
                                                      self.window // 2, self.neighbourhood == "cross")
        inv_var = 1.0 / (self.adaptive_scale * self.adaptive_scale) if self.adaptive else 0.0
        self.variants[self.step_kernel(frame_offset, frames, corrected)].launch(self, frames, frame_offset,
                                                                                 corrected, inv_var)
        self.gain, self._gain_next = self._gain_next, self.gain
        self.offset, self._offset_next = self._offset_next, self.offset

