"""The generalized Gauss-Markov model of the detector parameters (seed paper).

From an estimator's parameter history X(k) = [a, b] per pixel, accumulated on
the device without storing the history (``CorrelationAccumulator``), fit
X(k+1) = Phi X(k) + G W(k) per pixel and for the whole array (``fit_model``;
Phi = R(1)' R(0)^-1 with the paper's R_ij(1) = E[X_i(k) X_j(k+1)], see
kernels/mat22.py),
and validate it by the a priori prediction MSE of the raw frames
(``run_model``, two passes over the data: fit, then predict).

Estimators of the correlations:

* ``raw``: eqs. 12/13 exactly, no mean removed (reproduces the paper; biased
  towards Phi = I when E[X] != 0, e.g. a gain near 1);
* ``centered``: the mean removed (Yule-Walker). ``centre="population"`` removes
  the mean over all pixels and samples (every pixel drifts around the same
  mean in the model), ``centre="pixel"`` each pixel's own temporal mean (biased
  down for short histories, about -(1 + 3 alpha)/n for an AR(1)).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .errors import InputError
from .kernels import correlation as correlation_kernels
from .kernels import mat22 as mat22_kernels

CORRELATION_ESTIMATORS = ("centered", "raw")
CENTRES = ("population", "pixel")
MAX_CONDITION = 1e10  # R(0) beyond this condition number is flagged singular
FLAGS = {"singular": mat22_kernels.FLAG_SINGULAR, "q_not_psd": mat22_kernels.FLAG_Q_NOT_PSD,
         "unstable": mat22_kernels.FLAG_UNSTABLE}


class CorrelationAccumulator:
    """Float64 moments of X = [a, b] for N pixels on one device (13 doubles
    per pixel, whatever the number of samples).

    Args:
        num_pixels: N.
        device: Warp device.
    """

    def __init__(self, num_pixels: int, device=None):
        self.num_pixels = int(num_pixels)
        self.device = wp.get_device(device)
        self.count = 0
        n, dev = self.num_pixels, self.device
        self.shift = wp.zeros(n, dtype=wp.vec2d, device=dev)
        self.last = wp.zeros(n, dtype=wp.vec2d, device=dev)
        self.sum_z = wp.zeros(n, dtype=wp.vec2d, device=dev)
        self.sum_zz = wp.zeros(n, dtype=wp.mat22d, device=dev)
        self.sum_zz_lag = wp.zeros(n, dtype=wp.mat22d, device=dev)

    def add(self, gain: wp.array, offset: wp.array) -> None:
        """Add samples: gain and offset float32 (m * N,), m samples in order."""
        m = gain.shape[0] // self.num_pixels
        if gain.shape != offset.shape or m * self.num_pixels != gain.shape[0] or m < 1:
            raise InputError(f"expected gain/offset of a multiple of {self.num_pixels} values, "
                             f"got {gain.shape} and {offset.shape}")
        wp.launch(correlation_kernels.accumulate_correlation, self.num_pixels,
                  inputs=[gain, offset, m, self.count],
                  outputs=[self.shift, self.last, self.sum_z, self.sum_zz, self.sum_zz_lag], device=self.device)
        self.count += m

    def observer(self, sample_index, gain, offset) -> None:
        """An ``Estimator`` observer: accumulate each parameter sample."""
        self.add(gain, offset)

    def temporal_mean(self) -> np.ndarray:
        """E[X] per pixel, float64 (N, 2)."""
        return self.shift.numpy() + self.sum_z.numpy() / self.count

    def correlations(self, estimator: str = "centered", centre: str = "population") -> tuple:
        """(R(0), R(1), E[X], m): float64 NumPy (N, 2, 2), (N, 2, 2), (N, 2),
        and the centring vector m (2,) (zeros for raw; NaN for pixel means)."""
        if estimator not in CORRELATION_ESTIMATORS:
            raise InputError(f"estimator must be one of {CORRELATION_ESTIMATORS}, got '{estimator}'")
        if centre not in CENTRES:
            raise InputError(f"centre must be one of {CENTRES}, got '{centre}'")
        if self.count < 3:
            raise InputError(f"the model needs at least 3 parameter samples, got {self.count}")
        m = np.zeros(2)
        mode = correlation_kernels.CENTRE_NONE
        if estimator == "centered":
            if centre == "population":
                mode, m = correlation_kernels.CENTRE_GIVEN, self.temporal_mean().mean(axis=0)
            else:
                mode, m = correlation_kernels.CENTRE_PIXEL, np.full(2, np.nan)
        n, dev = self.num_pixels, self.device
        r0 = wp.empty(n, dtype=wp.mat22d, device=dev)
        r1 = wp.empty(n, dtype=wp.mat22d, device=dev)
        mean = wp.empty(n, dtype=wp.vec2d, device=dev)
        centre_vec = wp.vec2d(*(0.0 if np.isnan(v) else float(v) for v in m))
        wp.launch(correlation_kernels.correlations_from_moments, n,
                  inputs=[self.count, mode, centre_vec, self.shift, self.last, self.sum_z, self.sum_zz,
                          self.sum_zz_lag], outputs=[r0, r1, mean], device=dev)
        return r0.numpy(), r1.numpy(), mean.numpy(), m


def fit_transition(r0: np.ndarray, r1: np.ndarray, mean: np.ndarray, device=None,
                   max_condition: float = MAX_CONDITION) -> dict:
    """Fit the model for each of N correlation pairs with the Warp kernel.

    Args:
        r0, r1: float64 (N, 2, 2); mean: float64 (N, 2).

    Returns:
        dict of float64 NumPy arrays: phi (N, 2, 2), eigenvalues (N, 2)
        complex, spectral_radius (N,), determinant (N,), q (N, 2, 2), g12 (N,),
        noise_var (N, 2) = (s_wa, s_wb), drive_mean (N, 2) = E[W],
        diagonal (N, 2) = (alpha, beta), flags (N,) int32 (``FLAGS`` bits).
    """
    device = wp.get_device(device or "cpu")
    r0 = np.ascontiguousarray(r0, dtype=np.float64).reshape(-1, 2, 2)
    n = r0.shape[0]
    inputs = [wp.array(r0, dtype=wp.mat22d, device=device),
              wp.array(np.ascontiguousarray(r1, dtype=np.float64).reshape(n, 2, 2), dtype=wp.mat22d, device=device),
              wp.array(np.ascontiguousarray(mean, dtype=np.float64).reshape(n, 2), dtype=wp.vec2d, device=device)]
    outs = {"phi": wp.empty(n, dtype=wp.mat22d, device=device),
            "eigenvalues": wp.empty(n, dtype=wp.vec4d, device=device),
            "spectral_radius": wp.empty(n, dtype=wp.float64, device=device),
            "determinant": wp.empty(n, dtype=wp.float64, device=device),
            "q": wp.empty(n, dtype=wp.mat22d, device=device),
            "g12": wp.empty(n, dtype=wp.float64, device=device),
            "noise_var": wp.empty(n, dtype=wp.vec2d, device=device),
            "drive_mean": wp.empty(n, dtype=wp.vec2d, device=device),
            "diagonal": wp.empty(n, dtype=wp.vec2d, device=device),
            "flags": wp.empty(n, dtype=wp.int32, device=device)}
    wp.launch(mat22_kernels.fit_transition, n, inputs=[*inputs, float(max_condition)], outputs=list(outs.values()),
              device=device)
    result = {k: v.numpy() for k, v in outs.items()}
    ev = result["eigenvalues"]
    result["eigenvalues"] = np.stack([ev[:, 0] + 1j * ev[:, 1], ev[:, 2] + 1j * ev[:, 3]], axis=1)
    return result


def fit_model(acc: CorrelationAccumulator, estimator: str = "centered", centre: str = "population",
              max_condition: float = MAX_CONDITION) -> dict:
    """Per-pixel and array-level fits from an accumulator.

    The array-level fit uses the pixel-averaged R(0), R(1) (over pixels whose
    R(0) is not flagged singular) and the population mean.

    Returns:
        {"pixels": fit_transition(...) per pixel, "array": the same for one
        matrix, "centre": m, "samples": n, "estimator": ..., "centre_mode": ...}
    """
    r0, r1, mean, m = acc.correlations(estimator, centre)
    pixels = fit_transition(r0, r1, mean, acc.device, max_condition)
    good = (pixels["flags"] & mat22_kernels.FLAG_SINGULAR) == 0
    if not good.any():
        raise InputError("R(0) is singular at every pixel: the parameter history does not vary")
    array = fit_transition(r0[good].mean(axis=0), r1[good].mean(axis=0), mean[good].mean(axis=0), "cpu",
                           max_condition)
    array = {k: v[0] for k, v in array.items()}
    return {"pixels": pixels, "array": array, "centre": m, "samples": acc.count, "estimator": estimator,
            "centre_mode": centre if estimator == "centered" else "none", "valid_pixels": int(good.sum())}


def reconstruct_q(g12: float, noise_var) -> np.ndarray:
    """G diag(s_wa, s_wb) G' with G = [[1, g12], [0, 1]]."""
    g = np.array([[1.0, g12], [0.0, 1.0]])
    return g @ np.diag(noise_var) @ g.T
