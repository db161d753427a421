"""The generalized Gauss-Markov model of the detector parameters (seed paper).

From an estimator's parameter history X(k) = [a, b] per pixel, accumulated on
the device without storing the history (``CorrelationAccumulator``), fit
X(k+1) = Phi X(k) + G W(k) per pixel and for the whole array (``fit_model``;
Phi = R(1)' R(0)^-1 with the paper's R_ij(1) = E[X_i(k) X_j(k+1)], see
kernels/mat22.py),
and validate it by the a priori prediction MSE of the raw frames
(``run_model``, two passes over the data: fit, then predict; report.py writes
the report).

Estimators of the correlations:

* ``raw``: eqs. 12/13 exactly, no mean removed (reproduces the paper; biased
  towards Phi = I when E[X] != 0, e.g. a gain near 1);
* ``centered``: the mean removed (Yule-Walker). ``centre="population"`` removes
  the mean over all pixels and samples (every pixel drifts around the same
  mean in the model), ``centre="pixel"`` each pixel's own temporal mean (biased
  down for short histories, about -(1 + 3 alpha)/n for an AR(1));
* ``eiv``: errors-in-variables, population-centred with the estimation-noise
  covariance of the history removed from R(0). X^ = X + e with e white across
  samples attenuates Yule-Walker toward 0: R^(0) = R(0) + E[ee'] while R(1)
  is unbiased. Available where E[ee'] is known: the statistical method
  without smoothing (``statistical_noise``, from each block's own a^). LMS and
  RLS histories are recursive filters: their error is correlated from sample
  to sample (each sample shares most of its frames with the previous one), so
  it biases R(1) too and no lag-0 term corrects it; ``run_model`` fits them
  ``centered`` and says so.
"""

from __future__ import annotations

import time

import numpy as np
import warp as wp

from . import __version__
from .errors import InputError
from .kernels import correlation as correlation_kernels
from .kernels import mat22 as mat22_kernels
from .kernels import prediction as prediction_kernels

CORRELATION_ESTIMATORS = ("centered", "raw", "eiv")
NOISE_RATIO_WARNING = 0.3  # noise/signal variance of the history beyond which Phi needs eiv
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
        if estimator in ("centered", "eiv"):
            if centre == "population" or estimator == "eiv":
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
              max_condition: float = MAX_CONDITION, noise: "StatisticalNoise | None" = None,
              pixel_fits: bool = True) -> dict:
    """Per-pixel and array-level fits from an accumulator.

    The array-level fit uses the pixel-averaged R(0), R(1) (over pixels whose
    R(0) is not flagged singular) and the population mean.

    Args:
        acc: the history's correlations.
        estimator, centre: module docstring (``eiv`` always uses the
            population mean).
        noise: the history's estimation-noise covariance (``StatisticalNoise``);
            required by ``eiv``; otherwise used for ``noise_ratio`` only.
        pixel_fits: False: no per-pixel fit of ``eiv``'s corrected R(0)
            ("pixels" is None; the array-level fit is the same): the Kalman
            filter's model fits need the array-level one only.

    Returns:
        {"pixels": fit_transition(...) per pixel, "array": the same for one
        matrix, "r0": the per-pixel centred R(0) before any noise removal
        (N, 2, 2), "centre": m, "samples": n, "estimator": ..., "centre_mode": ...,
        "noise_ratio": (Var e_a / Var a, Var e_b / Var b) of the history
        (signal variance = centred variance minus the noise), or None,
        "array_degenerate": True where the array-level R(0) (after eiv's
        noise removal) is singular or not positive definite: its Phi is 0
        and means nothing}
    """
    if estimator == "eiv" and noise is None:
        raise InputError("the eiv estimator needs the history's estimation-noise covariance (statistical method)")
    r0, r1, mean, m = acc.correlations(estimator, centre)
    noise_mean = None if noise is None else noise.mean()
    measured = r0  # centred R(0), noise included
    if estimator == "eiv":
        r0 = r0 - noise_mean
    pixels = fit_transition(r0, r1, mean, acc.device, max_condition) if pixel_fits or estimator != "eiv" else None
    # pixels whose history does not vary; for eiv from the measured R(0): one
    # pixel's R(0) - E[ee'] is often indefinite (the noise dominates its few
    # samples), and leaving those out would bias the array-level average
    flags = pixels["flags"] if estimator != "eiv" else fit_transition(measured, r1, mean, acc.device,
                                                                       max_condition)["flags"]
    good = (flags & mat22_kernels.FLAG_SINGULAR) == 0
    if not good.any():
        raise InputError("R(0) is singular at every pixel: the parameter history does not vary")
    r0_array = r0[good].mean(axis=0)
    array = fit_transition(r0_array, r1[good].mean(axis=0), mean[good].mean(axis=0), "cpu", max_condition)
    array = {k: v[0] for k, v in array.items()}
    # no array-level Phi (the fit outputs 0) where the averaged R(0) is singular or, after eiv's noise
    # removal, not positive definite: the history varies less than its estimation noise
    degenerate = bool(array["flags"] & mat22_kernels.FLAG_SINGULAR) or \
        not bool(np.linalg.eigvalsh(0.5 * (r0_array + r0_array.T)).min() > 0)
    ratio = None
    if noise_mean is not None:
        e = np.diagonal(noise_mean[good].mean(axis=0))
        r0c = measured if estimator in ("eiv", "centered") and (estimator == "eiv" or centre == "population") \
            else acc.correlations("centered", "population")[0]
        total = np.diagonal(r0c[good].mean(axis=0))
        signal = total - e
        ratio = [float(v) for v in np.where(signal > 0, e / np.where(signal > 0, signal, 1.0), np.inf)]
    return {"pixels": pixels, "array": array, "r0": measured, "centre": m, "samples": acc.count,
            "estimator": estimator,
            "centre_mode": "population" if estimator == "eiv" else (centre if estimator == "centered" else "none"),
            "valid_pixels": int(good.sum()), "noise_ratio": ratio, "array_degenerate": degenerate}


class StatisticalNoise:
    """Sum over blocks of the statistical method's estimation-noise covariance
    per pixel (kernels/correlation.py ``accumulate_statistical_noise``): an
    ``Estimator`` observer beside the ``CorrelationAccumulator``.

    Args:
        estimator: a ``StatisticalEstimator`` without smoothing (smoothing
            blends blocks, so the noise is no longer white across blocks).
        image: accumulate that image of the batch only (its H*W pixels);
            None: every pixel of the batch. Each image's noise uses its own
            irradiance range.
    """

    def __init__(self, estimator, image: int | None = None):
        if estimator.method != "statistical" or estimator.smoothing:
            raise InputError("the estimation-noise covariance is known for the statistical method without "
                             "--smoothing only")
        self.estimator = estimator
        self.images = range(estimator.batch) if image is None else [int(image)]
        self.count = 0
        pixels = estimator.height * estimator.width
        self.sum = wp.zeros(pixels * len(self.images), dtype=wp.mat22d, device=estimator.device)

    def observer(self, sample_index, gain, offset) -> None:
        est = self.estimator
        pixels = est.height * est.width
        for k, image in enumerate(self.images):  # one launch per image: its own range
            wp.launch(correlation_kernels.accumulate_statistical_noise, pixels,
                      inputs=[gain[image * pixels:(image + 1) * pixels], float(est.last_block_frames),
                              float(est.t_min[image]), float(est.t_max[image]), est.noise_var],
                      outputs=[self.sum[k * pixels:(k + 1) * pixels]], device=est.device)
        self.count += 1

    def mean(self) -> np.ndarray:
        """E[ee'] per pixel, float64 (N, 2, 2)."""
        return self.sum.numpy() / max(self.count, 1)


def statistical_noise(gain: np.ndarray, block: int, t_min: float, t_max: float, noise_var: float,
                      device=None) -> np.ndarray:
    """The kernel's noise covariance for one block's a^ (N,), float64 (N, 2, 2)."""
    device = wp.get_device(device or "cpu")
    out = wp.zeros(len(gain), dtype=wp.mat22d, device=device)
    wp.launch(correlation_kernels.accumulate_statistical_noise, len(gain),
              inputs=[wp.array(np.asarray(gain, dtype=np.float32), dtype=wp.float32, device=device), float(block),
                      float(t_min), float(t_max), float(noise_var)], outputs=[out], device=device)
    return out.numpy()


def reconstruct_q(g12: float, noise_var) -> np.ndarray:
    """G diag(s_wa, s_wb) G' with G = [[1, g12], [0, 1]]."""
    g = np.array([[1.0, g12], [0.0, 1.0]])
    return g @ np.diag(noise_var) @ g.T


METHODS = ("lms", "rls", "statistical", "kalman")
PREDICTORS = ("generalized", "diagonal", "identity")


class _Predictor:
    """Pass 2 of ``run_model`` for one method: per-block moments of the frames
    and, at each parameter sample X^_k, the a priori errors of block k from
    X^_{k-1} (kernels/prediction.py)."""

    def __init__(self, est, fit, use_truth):
        n, dev = est.num_pixels, est.device
        fa = fit["array"]
        self.phi = wp.mat22d(*np.asarray(fa["phi"], dtype=np.float64).ravel())
        self.diagonal = wp.vec2d(*np.asarray(fa["diagonal"], dtype=np.float64))
        self.centre = wp.vec2d(*np.nan_to_num(np.asarray(fit["centre"], dtype=np.float64)))
        self.moments = wp.zeros((n, prediction_kernels.NUM_MOMENTS), dtype=wp.float64, device=dev)
        self.sums = wp.zeros((est.batch * est.height, prediction_kernels.NUM_SUMS), dtype=wp.float64, device=dev)
        self.prev = (wp.empty(n, dtype=wp.float32, device=dev), wp.empty(n, dtype=wp.float32, device=dev))
        self.width, self.use_truth, self.device = est.width, int(use_truth), dev
        self.in_block = 0  # frames in the moments
        self.started = False  # X^_{k-1} known
        self.evaluated = 0  # frames predicted

    def add(self, frame, truth) -> None:
        wp.launch(prediction_kernels.accumulate_block_moments, frame.shape[0],
                  inputs=[frame, frame if truth is None else truth, self.use_truth], outputs=[self.moments],
                  device=self.device)
        self.in_block += 1

    def observer(self, sample_index, gain, offset) -> None:
        if self.started and self.in_block:
            wp.launch(prediction_kernels.sum_block_prediction_error, self.sums.shape[0],
                      inputs=[self.moments, float(self.in_block), self.use_truth, self.width, gain, offset,
                              *self.prev, self.phi, self.diagonal, self.centre], outputs=[self.sums],
                      device=self.device)
            self.evaluated += self.in_block
        else:
            self.moments.zero_()
        self.in_block = 0
        wp.copy(self.prev[0], gain)
        wp.copy(self.prev[1], offset)
        self.started = True

    def results(self, n_pix) -> tuple:
        """(mse, nmse) dicts over ``PREDICTORS``."""
        s = self.sums.numpy().sum(axis=0)
        count = self.evaluated * n_pix
        if not count:
            nan = {k: float("nan") for k in PREDICTORS}
            return nan, dict(nan)
        var_y = s[4] / count - (s[3] / count) ** 2
        mse = {k: float(s[i] / count) for i, k in enumerate(PREDICTORS)}
        return mse, {k: v / var_y for k, v in mse.items()}


def run_model(reader, *, methods=METHODS, estimator: str = "centered", centre: str = "population", device=None,
              sample_every: int = 1, method_params: dict | None = None, scene=None, chunk_frames: int = 32,
              progress: bool = False) -> dict:
    """Fit and validate the model for each method on one sequence.

    Pass 1 runs every method on the same chunks, accumulating the correlations
    of X(k) = [a, b] on the device (and, for the statistical method, its
    estimation-noise covariance), the roughness of every corrected frame and
    the frames for the figure; the model is fitted. Pass 2 re-runs the
    (deterministic) estimators and accumulates the a priori prediction error
    of eq. 15 for the generalized, diagonal and identity (persistence) models:

        MSE = mean over blocks k >= 1, frames n of block k and pixels of
              (Y(n) - a^-_k T(n) - b^-_k)^2,  [a^-_k, b^-_k] from X^_{k-1}

    with T(n) the true scene when given, else block k's own estimate,
    T(n) = (Y(n) - b^_k)/a^_k, which does not contain the prior (corrected
    frames would: with them, persistence scores 0). A block is
    ``sample_every`` frames for LMS/RLS and the statistical method's block.

    Args:
        reader: a ``FrameReader``.
        methods: estimator names.
        estimator, centre: correlation estimator (module docstring); ``eiv``
            applies to the statistical method, LMS and RLS get ``centered``.
        device: Warp device (default CUDA when present).
        sample_every: frames between parameter samples for LMS/RLS.
        method_params: {method: keyword parameters}.
        scene: optional true irradiance (T, H, W) in normalised units, used as
            T(n) in the prediction.

    Returns:
        the report as a dict (see ``report.write_report``).
    """
    from .correct import make_estimator, progress_bar, resolve_device
    from .estimator import to_device_frames
    from .metrics import roughness

    methods = list(methods)
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise InputError(f"methods must be among {', '.join(METHODS)}, got {','.join(methods) or 'none'}")
    if estimator not in CORRELATION_ESTIMATORS:
        raise InputError(f"estimator must be one of {CORRELATION_ESTIMATORS}, got '{estimator}'")
    if sample_every < 1:
        raise InputError(f"sample interval must be >= 1 frame, got {sample_every}")
    if scene is not None and np.shape(scene) != reader.shape:
        raise InputError(f"true scene shape {np.shape(scene)} differs from the sequence's {reader.shape}")
    device = resolve_device(device)
    method_params = {m: dict((method_params or {}).get(m, {})) for m in methods}
    range_given = {m: method_params[m].get("t_min") is not None for m in methods}
    num_frames, height, width = reader.shape
    reader.validate()

    if "kalman" in methods:  # its model: given, or fitted by a first statistical pass (nuc_warp/kalman.py)
        from .kalman import resolve_parameters

        method_params["kalman"] = resolve_parameters(method_params["kalman"], [reader], device, chunk_frames)

    def build(method):
        params = dict(method_params[method])
        if method not in ("statistical", "kalman"):
            params.setdefault("sample_every", sample_every)
        return make_estimator(method, 1, height, width, device, **params)

    estimators = {m: build(m) for m in methods}
    accumulators, noises, notes = {}, {}, {}
    for m, est in estimators.items():
        accumulators[m] = CorrelationAccumulator(est.num_pixels, device)
        est.observers.append(accumulators[m].observer)
        if m == "statistical" and not est.smoothing:
            noises[m] = StatisticalNoise(est)
            est.observers.append(noises[m].observer)
        elif m == "statistical":
            notes[m] = "estimation-noise covariance unknown: --smoothing correlates the noise across blocks"
        else:
            notes[m] = ("estimation-noise covariance unavailable: the recursive estimate's error is correlated "
                        "from sample to sample, so it biases R(1) as well and no lag-0 correction applies")

    t0 = time.perf_counter()
    rough = {"raw": [], **{m: [] for m in methods}}
    figure = {}
    bar = progress_bar(2 * num_frames, progress, "model (fit + validate)")
    for start, host in reader.chunks(chunk_frames):
        frames = to_device_frames(host, device)
        rough["raw"].extend(roughness(frames, height, width))
        figure["raw"] = host[-1]
        for m, est in estimators.items():
            corrected = est.process(frames)
            rough[m].extend(roughness(corrected, height, width))
            figure[m] = corrected[corrected.shape[0] - height * width:].numpy().reshape(height, width)
        _tick(bar, host.shape[0])
    for est in estimators.values():
        est.finish()

    fits, used = {}, {}
    for m in methods:
        if accumulators[m].count < 3:
            raise InputError(f"{m}: only {accumulators[m].count} parameter sample(s); the model needs 3 "
                             f"(use more frames, a smaller --sample-every or --block)")
        used[m] = estimator if estimator != "eiv" or m in noises else "centered"
        try:
            fits[m] = fit_model(accumulators[m], used[m], centre, noise=noises.get(m))
        except InputError as exc:  # say whose history
            raise InputError(f"{reader.name}, {m} method: {exc}") from None
    ranges = {m: (float(est.t_min[0]), float(est.t_max[0])) for m, est in estimators.items()
              if m in ("statistical", "kalman")}

    # pass 2: a priori prediction error with the fitted array-level Phi
    estimators = {m: build(m) for m in methods}
    predictors = {}
    for m, est in estimators.items():
        predictors[m] = _Predictor(est, fits[m], scene is not None)
        est.observers.append(predictors[m].observer)
    n_pix = height * width
    for start, host in reader.chunks(chunk_frames):
        frames = to_device_frames(host, device)
        truth = None if scene is None else to_device_frames(scene[start:start + host.shape[0]], device)
        for t in range(host.shape[0]):
            view = frames[t * n_pix:(t + 1) * n_pix]
            true_view = None if truth is None else truth[t * n_pix:(t + 1) * n_pix]
            for m, est in estimators.items():
                predictors[m].add(view, true_view)
                est.process(view)  # the observer closes block k when X^_k is sampled
        _tick(bar, host.shape[0])
    for est in estimators.values():
        est.finish()
    if bar is not None:
        bar.close()

    report = {"version": __version__, "source": reader.path, "frames": num_frames, "height": height,
              "width": width, "device": str(device), "estimator": estimator,
              "centre": "population" if estimator == "eiv" else (centre if estimator == "centered" else "none"),
              "sample_every": sample_every,
              "irradiance": "truth" if scene is not None else "own block estimate",
              "full_scale": reader.full_scale,
              "full_scale_source": getattr(reader, "full_scale_source", None),
              "seconds": time.perf_counter() - t0, "methods": {}}
    for m in methods:
        mse, nmse = predictors[m].results(n_pix)
        report["methods"][m] = _method_report(estimators[m], fits[m], used[m], mse, nmse, predictors[m].evaluated,
                                              reader.full_scale, rough[m], notes.get(m), ranges.get(m))
        report["methods"][m]["irradiance_range_source"] = "given" if range_given[m] else "estimated"
    report["roughness_raw"] = float(np.mean(rough["raw"]))
    report["_series"] = {k: np.asarray(v) for k, v in rough.items()}
    report["_figure"] = figure
    report["_fits"] = fits
    return report


def _method_report(est, fit, estimator, mse, nmse, evaluated, full_scale, rough, note, irradiance_range):
    fa, fp = fit["array"], fit["pixels"]
    flags = fp["flags"]
    ev = fa["eigenvalues"]
    ratio = fit["noise_ratio"]
    warning = None
    degenerate = bool(fit.get("array_degenerate"))
    q_eig = np.linalg.eigvalsh(0.5 * (np.asarray(fa["q"]) + np.asarray(fa["q"]).T))
    if degenerate:
        warning = ("no array-level fit: the pixel-averaged R(0)" + (" less the estimation noise" if estimator == "eiv"
                   else "") + " is not positive definite (the history varies less than its estimation noise); "
                   "Phi is 0 and the model unusable: use longer blocks or a longer sequence")
    elif ratio is not None and max(ratio) > NOISE_RATIO_WARNING and estimator != "eiv":
        warning = (f"estimation noise / signal variance of the history ({ratio[0]:.2g} for a, {ratio[1]:.2g} for b) "
                   f"exceeds {NOISE_RATIO_WARNING}: Phi is attenuated toward 0; use --estimator eiv")
    return {
        "parameters": est.parameters,
        "estimator": estimator,
        "samples": fit["samples"],
        "phi": fa["phi"].tolist(),
        "eigenvalues": [[float(v.real), float(v.imag)] for v in ev],
        "spectral_radius": float(fa["spectral_radius"]),
        "stable": bool(fa["spectral_radius"] < 1.0) and not degenerate,
        "degenerate": degenerate,
        "det": float(fa["determinant"]),
        "abs_det": float(abs(fa["determinant"])),
        "g12": float(fa["g12"]),
        "noise_var": {"a": float(fa["noise_var"][0]), "b": float(fa["noise_var"][1])},
        "drive_mean": {"a": float(fa["drive_mean"][0]), "b": float(fa["drive_mean"][1])},
        "q": fa["q"].tolist(),
        "q_psd": not bool(fa["flags"] & FLAGS["q_not_psd"]) and bool(q_eig.min() >= -1e-12 * max(abs(q_eig).max(), 1e-300)),
        "centre": [None if np.isnan(v) else float(v) for v in fit["centre"]],
        "diagonal": {"alpha": float(fa["diagonal"][0]), "beta": float(fa["diagonal"][1])},
        "noise_ratio": None if ratio is None else {"a": ratio[0], "b": ratio[1]},
        "noise_note": note,
        "warning": warning,
        "irradiance_range": None if irradiance_range is None else list(irradiance_range),
        "roughness": float(np.mean(rough)),
        "mse": mse,
        "mse_counts2": {k: v * full_scale**2 for k, v in mse.items()},
        "nmse": nmse,
        "predicted_frames": evaluated,
        "pixels": {"valid": fit["valid_pixels"], **{k: int(((flags & bit) != 0).sum()) for k, bit in FLAGS.items()},
                   "median_spectral_radius": float(np.median(fp["spectral_radius"]))},
    }


def _tick(bar, n):
    if bar is not None:
        bar.update(n)
