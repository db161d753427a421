"""Driver of the RLS scene-based NUC estimator (Torres et al.)."""

from __future__ import annotations

import numpy as np
import warp as wp

from .errors import InputError
from .estimator import Estimator
from .kernels import rls as rls_kernels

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
    sigma = float(sigma) if sigma else window / 6.0
    if not sigma > 0:
        raise InputError(f"Gaussian sigma must be > 0, got {sigma}")
    t = np.arange(window) - window // 2
    return np.exp(-0.5 * (t / sigma) ** 2).astype(np.float32)


class RLSEstimator(Estimator):
    """Per-pixel 2-tap RLS on theta = [g, o], phi = [y, 1], desired d = the
    low-pass filtered corrected frame; theta0 = [1, 0], P0 = delta*I.

    Args:
        batch, height, width, device, sample_every: see ``Estimator``.
        forgetting: lambda in (0, 1].
        delta: P0 = delta * I (> 0).
        window: odd size of the low-pass filter (k x k, separable).
        filter: ``box`` or ``gaussian``; ``sigma`` the Gaussian's std, pixels.
        p_bounds: (min, max) of P's diagonal (the guard in kernels/rls.py);
            default (1e-9, max(1e4, 10*delta)).

    Attributes:
        gain, offset: g, o, wp.array float32 (B*H*W,).
        p11, p12, p22: P per pixel, wp.array float32 (B*H*W,).
    """

    method = "rls"

    def __init__(self, batch, height, width, device=None, *, forgetting: float = 0.995, delta: float = 1.0,
                 window: int = 5, filter: str = "box", sigma: float | None = None, p_bounds=None,
                 sample_every: int = 0):
        super().__init__(batch, height, width, device, sample_every)
        if not 0 < forgetting <= 1:
            raise InputError(f"forgetting factor must be in (0, 1], got {forgetting}")
        if not delta > 0:
            raise InputError(f"delta must be > 0, got {delta}")
        if window > min(height, width):
            raise InputError(f"RLS window {window} is larger than the {height}x{width} frame")
        taps = filter_taps(window, filter, sigma)
        self.forgetting, self.delta = float(forgetting), float(delta)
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
        # CPU: one thread per image running vectorised C++ loops (kernels/rls.py)
        self.use_image_kernel = self.device.is_cpu
        self._scratch = wp.empty(batch * width if self.use_image_kernel else 1, dtype=wp.float32, device=dev)

    @property
    def parameters(self) -> dict:
        return {"forgetting": self.forgetting, "delta": self.delta, "window": self.window, "filter": self.filter,
                "sigma": self.sigma}

    def graph_safe(self, num_frames):
        return not self.observers and not self.sample_every  # the state is updated in place

    def step(self, frames, frame_offset, corrected):
        n, dev, r = self.num_pixels, self.device, self.window // 2
        if self.use_image_kernel:
            wp.launch(rls_kernels.update_rls_image, self.batch,
                      inputs=[frames, frame_offset, self.height, self.width, self.taps, r, self.forgetting,
                              self.p_min, self.p_max, self._scratch, self._rows],
                      outputs=[corrected, self.gain, self.offset, self.p11, self.p12, self.p22], device=dev)
            return
        wp.launch(rls_kernels.correct_and_filter_rows, n,
                  inputs=[frames, frame_offset, self.gain, self.offset, self.height, self.width, self.taps, r],
                  outputs=[corrected, self._rows], device=dev)
        wp.launch(rls_kernels.update_rls, n,
                  inputs=[frames, frame_offset, self._rows, self.height, self.width, self.taps, r,
                          self.forgetting, self.p_min, self.p_max],
                  outputs=[self.gain, self.offset, self.p11, self.p12, self.p22], device=dev)
