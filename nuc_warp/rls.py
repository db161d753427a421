"""Driver of the RLS scene-based NUC estimator (Torres et al.)."""

from __future__ import annotations

import numpy as np
import warp as wp

from .errors import InputError
from .estimator import Estimator, strip_rows
from .kernels import constraint as constraint_kernels
from .kernels import rls as rls_kernels
from .variants import Variant, VariantTable

FILTERS = ("box", "gaussian")


def filter_taps(window: int, kind: str = "box", sigma: float | None = None) -> np.ndarray:
    """1D taps, float32 (window,), of the separable low-pass filter: a box, or
    a Gaussian of ``sigma`` pixels (default window/6) truncated to the window."""
    if window < 1 or window % 2 == 0:
        raise InputError(f"filter window must be an odd size >= 1, got {window}")
    if kind not in FILTERS:
        raise InputError(f"filter must be one of {FILTERS}, got '{kind}'")
    if kind == "box":
        return np.ones(window, dtype=np.float32)
    sigma = window / 6.0 if sigma is None else float(sigma)  # 0 is an error, not the default
    if not sigma > 0:
        raise InputError(f"Gaussian sigma must be > 0, got {sigma}")
    t = np.arange(window) - window // 2
    return np.exp(-0.5 * (t / sigma) ** 2).astype(np.float32)


# The step's kernel variants (kernels/rls.py): each corrects the frame,
# filters it and updates g, o, P.

def _launch_image(est, frames, frame_offset, corrected):
    wp.launch(rls_kernels.update_rls_image, est.batch,
              inputs=[frames, frame_offset, est.height, est.width, est.taps, est.radius, est.forgetting,
                      est.prior_step, est.p_min, est.p_max, est._scratch, est._rows],
              outputs=[corrected, *est._state()], device=est.device)


def _launch_strips(est, frames, frame_offset, corrected):
    k = est.rows_per_thread
    wp.launch(rls_kernels.update_rls_strips, est.batch * (-(-est.height // k)) * (est.width // 4),
              inputs=[frames, frame_offset, est.gain, est.offset, est.height, est.width, est.taps, est.radius,
                      est.forgetting, est.prior_step, est.p_min, est.p_max, k],
              outputs=[est._gain_next, est._offset_next, est.p11, est.p12, est.p22, corrected], device=est.device)
    est.gain, est._gain_next = est._gain_next, est.gain  # g and o ping-pong, P is updated in place
    est.offset, est._offset_next = est._offset_next, est.offset


def _launch_rows(est, frames, frame_offset, corrected):
    wp.launch(rls_kernels.correct_and_filter_rows, est.num_pixels,
              inputs=[frames, frame_offset, est.gain, est.offset, est.height, est.width, est.taps, est.radius],
              outputs=[corrected, est._rows], device=est.device)
    wp.launch(rls_kernels.update_rls, est.num_pixels,
              inputs=[frames, frame_offset, est._rows, est.height, est.width, est.taps, est.radius, est.forgetting,
                      est.prior_step, est.p_min, est.p_max],
              outputs=est._state(), device=est.device)


# The RLS variants in order of preference (nuc_warp/variants.py has the rule):
# ``image`` on the CPU (one thread per image, vectorised C++ rows); on CUDA
# ``strips`` (one launch, 4 columns x ``rows_per_thread`` rows per thread,
# 16-byte loads) when W % 4 == 0 and the window is at most 9 (the filtered
# rows it keeps in registers), else (and for a buffer that is not 16-byte
# aligned) ``rows``: two launches, the corrected frame filtered along rows,
# then the column pass and update.
KERNELS = VariantTable("RLS", [
    Variant("image", _launch_image, devices=("cpu",), default_on=("cpu",)),
    Variant("strips", _launch_strips, default_on=("cuda",), max_radius=rls_kernels.MAX_STRIPS_RADIUS, quads=True,
            fallback="rows"),
    Variant("rows", _launch_rows, default_on=("cuda",)),
])


class RLSEstimator(Estimator):
    """Per-pixel 2-tap RLS on theta = [g, o], phi = [y, 1], desired d = the
    low-pass filtered corrected frame; theta0 = [1, 0], P0 = delta*I; the
    forgetting is stabilised toward the prior theta0 (kernels/rls.py).

    Args:
        batch, height, width, device, sample_every: see ``Estimator``.
        forgetting: lambda in (0, 1].
        delta: P0 = delta * I (> 0).
        prior: mu >= 0, the information R0 = mu*I of the prior theta0 = [1, 0]
            that the stabilised forgetting relaxes to (kernels/rls.py); 0 runs
            the plain exponential forgetting of Torres et al. The default 4 is
            about the information a panned scene gives g in one memory length
            1/(1 - lambda): it holds mean(g) near 1 (0.97 on bench/longrun.py)
            and the PSNR over long runs by itself, per pixel.
        window: odd size >= 3 of the low-pass filter (k x k, separable).
        filter: ``box`` or ``gaussian``; ``sigma`` the Gaussian's std, pixels.
        p_bounds: (min, max) of P's diagonal (the guard in kernels/rls.py);
            default (1e-9, max(1e4, 10*delta)).
        constraint: ``none`` (default) or ``mean`` (also keep mean(g) = 1,
            mean(o) = 0 per image, ``Estimator.set_constraint``). The prior
            already stops RLS's collapse toward g -> 0; the mean shift on top
            of it costs ~4 dB of PSNR (bench/longrun.py: its uniform gain
            shift, balanced by the update, leaves scene-dependent offsets).
            ``prior=0, constraint="none"`` is the plain method.

    Attributes:
        gain, offset: g, o, wp.array float32 (B*H*W,).
        p11, p12, p22: P per pixel, wp.array float32 (B*H*W,).
        kernel: the kernel variant, a name of ``KERNELS`` (default: its
            choice for the device and window); tests and bench/ set it to
            compare variants.
        rows_per_thread: strip height of the "strips" kernel (estimator.strip_rows).
    """

    method = "rls"
    variants = KERNELS
    kernel_modules = Estimator.kernel_modules + (constraint_kernels, rls_kernels)
    state_arrays = ("gain", "offset", "p11", "p12", "p22")

    def __init__(self, batch, height, width, device=None, *, forgetting: float = 0.995, delta: float = 1.0,
                 window: int = 5, filter: str = "box", sigma: float | None = None, prior: float = 4.0,
                 p_bounds=None, constraint: str = "none", sample_every: int = 0):
        super().__init__(batch, height, width, device, sample_every)
        self.set_constraint(constraint)
        if not 0 < forgetting <= 1:
            raise InputError(f"forgetting factor must be in (0, 1], got {forgetting}")
        if not delta > 0:
            raise InputError(f"delta must be > 0, got {delta}")
        if not prior >= 0:
            raise InputError(f"prior weight must be >= 0, got {prior}")
        if window < 3:  # d = the frame itself: the error is 0 and g, o never move
            raise InputError(f"RLS window must be an odd size >= 3 (a window of 1 filters nothing, so the "
                             f"correction stays the identity), got {window}")
        if window > min(height, width):
            raise InputError(f"RLS window {window} is larger than the {height}x{width} frame")
        taps = filter_taps(window, filter, sigma)
        self.forgetting, self.delta, self.prior = float(forgetting), float(delta), float(prior)
        self.prior_step = (1.0 - self.forgetting) * self.prior  # c of the kernels
        self.window, self.filter, self.sigma = int(window), filter, sigma
        self.p_min, self.p_max = p_bounds or (1e-9, max(1e4, 10 * self.delta))
        n, dev = self.num_pixels, self.device
        self.taps = wp.array(taps, dtype=wp.float32, device=dev)
        self.gain = wp.ones(n, dtype=wp.float32, device=dev)
        self.offset = wp.zeros(n, dtype=wp.float32, device=dev)
        self.p11 = wp.full(n, self.delta, dtype=wp.float32, device=dev)
        self.p12 = wp.zeros(n, dtype=wp.float32, device=dev)
        self.p22 = wp.full(n, self.delta, dtype=wp.float32, device=dev)
        self._rows = wp.empty(n, dtype=wp.float32, device=dev)
        self._gain_next = wp.empty(n, dtype=wp.float32, device=dev)
        self._offset_next = wp.empty(n, dtype=wp.float32, device=dev)
        self._scratch = wp.empty(batch * width, dtype=wp.float32, device=dev)  # the "image" kernel's row
        self.kernel = KERNELS.default(self.device, self.radius, width)
        self.rows_per_thread = strip_rows(self.num_pixels)  # the "strips" kernel: rows per CUDA thread

    @property
    def radius(self) -> int:
        return self.window // 2

    @property
    def parameters(self) -> dict:
        return {"forgetting": self.forgetting, "delta": self.delta, "prior": self.prior, "window": self.window,
                "filter": self.filter, "sigma": self.sigma, "constraint": self.constraint}

    def graph_safe(self, num_frames):
        if self.observers or self.sample_every or not self.constraint_fits(num_frames):
            return False
        # "strips" ping-pongs g and o: an even number of swaps ends where it started
        return self.kernel != "strips" or num_frames % 2 == 0

    def _state(self):
        return [self.gain, self.offset, self.p11, self.p12, self.p22]

    def step(self, frames, frame_offset, corrected):
        arrays = (frames, corrected, *self._state(), self._gain_next, self._offset_next)
        self.variants.for_step(self.kernel, self.width, frame_offset, arrays).launch(self, frames, frame_offset,
                                                                                   corrected)
