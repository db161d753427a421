"""Kalman-filter NUC with the generalized Gauss-Markov model (issue 11).

The detector parameters X = [a, b] of each pixel follow
X_k - m = Phi (X_{k-1} - m) + w_k, Cov w_k = Q (one step per block of L
frames). Each block's moments (the statistical method's kernels) give the
observation z = [sqrt(s^2 - s_v^2)/s_T, ybar] = H X + r; kernels/kalman.py
predicts and updates per pixel at the block's end. docs/kalman.md derives it.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .errors import InputError
from .kernels import kalman as kalman_kernels
from .statistical import StatisticalEstimator

MODELS = ("generalized", "diagonal")
CORRECTIONS = ("predicted", "filtered")


def stationary_model_covariance(phi, q) -> np.ndarray:
    """Sigma with Sigma = Phi Sigma Phi' + Q; InputError unless spectral radius(Phi) < 1."""
    phi, q = np.asarray(phi, dtype=np.float64), np.asarray(q, dtype=np.float64)
    if np.abs(np.linalg.eigvals(phi)).max() >= 1.0:
        raise InputError(f"the Kalman model's phi {phi.tolist()} has a spectral radius >= 1 (not stationary)")
    sigma = np.linalg.solve(np.eye(4) - np.kron(phi, phi), q.ravel()).reshape(2, 2)
    return 0.5 * (sigma + sigma.T)


def check_model(phi, q, mean) -> tuple:
    """(phi (2, 2), q (2, 2), mean (2,)) float64, checked: finite, Q symmetric
    positive semi-definite, m_a > 0."""
    try:
        phi = np.asarray(phi, dtype=np.float64).reshape(2, 2)
        q = np.asarray(q, dtype=np.float64)
        q = np.array([[q[0], q[1]], [q[1], q[2]]]) if q.shape == (3,) else q.reshape(2, 2)
        mean = np.asarray(mean, dtype=np.float64).reshape(2)
    except (ValueError, TypeError) as exc:
        raise InputError(f"Kalman model: phi is 4 numbers, q 3 (qaa qab qbb), mean 2 ({exc})") from None
    if not (np.isfinite(phi).all() and np.isfinite(q).all() and np.isfinite(mean).all()):
        raise InputError("Kalman model: phi, q and mean must be finite")
    q = 0.5 * (q + q.T)
    if q[0, 0] < 0 or q[1, 1] < 0 or q[0, 0] * q[1, 1] - q[0, 1] ** 2 < -1e-12 * max(q[0, 0] * q[1, 1], 1e-300):
        raise InputError(f"Kalman model: q must be positive semi-definite, got {q.tolist()}")
    if not mean[0] > 0:
        raise InputError(f"Kalman model: the mean gain must be > 0, got {mean[0]}")
    return phi, q, mean


def check_models(phi, q, mean, batch: int) -> tuple:
    """The model of each image of a batch: phi (B, 2, 2), q (B, 2, 2), mean
    (B, 2) float64, each ``check_model``-ed. Each argument is one model's
    (phi 4 numbers, q 3 or 4, mean 2: the same for every image) or B of them
    (leading axis B)."""
    def per_image(value, sizes, name):
        try:
            array = np.asarray(value, dtype=np.float64)
        except (ValueError, TypeError):  # ragged: one entry per image, each in its own form
            array = None
            if isinstance(value, (list, tuple)) and len(value) == batch:
                return list(value)
        if array is not None and array.size in sizes:
            return [array] * batch
        if array is not None and batch > 1 and array.size in tuple(batch * k for k in sizes):
            return list(array.reshape(batch, -1))
        got = f"{array.size} numbers" if array is not None else f"{len(value)} entries"
        raise InputError(f"Kalman model: {name} is one model's ({' or '.join(map(str, sizes))} numbers) or one per "
                         f"sequence ({batch}), got {got}")

    models = [check_model(*m) for m in zip(per_image(phi, (4,), "phi"), per_image(q, (3, 4), "q"),
                                           per_image(mean, (2,), "mean"))]
    return tuple(np.stack(v) for v in zip(*models))


def pack_model(phi, q, mean) -> np.ndarray:
    """The block-end kernel's model array of B models, float64 (B, MODEL_SIZE):
    phi (B, 2, 2), q (B, 2, 2), mean (B, 2) -> phi_aa, phi_ab, phi_ba, phi_bb,
    q_aa, q_ab, q_bb, m_a, m_b per row."""
    phi, q, mean = (np.asarray(v, dtype=np.float64) for v in (phi, q, mean))
    batch = phi.shape[0]
    return np.ascontiguousarray(np.concatenate([phi.reshape(batch, 4), q[:, [0, 0, 1], [0, 1, 1]],
                                                mean.reshape(batch, 2)], axis=1))


def diagonal_model(sigma, alpha: float, beta: float) -> tuple:
    """The uncorrelated model of Torres & Hayat: Phi = diag(alpha, beta),
    Q = diag((1 - alpha^2) s_a^2, (1 - beta^2) s_b^2) from the variances in sigma."""
    sigma = np.asarray(sigma, dtype=np.float64)
    return (np.diag([alpha, beta]),
            np.diag([(1 - alpha**2) * sigma[0, 0], (1 - beta**2) * sigma[1, 1]]))


def model_from_fit(array_fit: dict, kind: str = "generalized") -> tuple:
    """(phi, q) from an array-level fit of nuc_warp.model.fit_model (its "array"
    entry, with "phi", "q", "diagonal"): generalized uses Phi and
    Q = Sigma - Phi Sigma Phi'; diagonal uses (alpha, beta) and the stationary
    variances of the generalized fit."""
    if kind not in MODELS:
        raise InputError(f"--kalman-model must be one of {MODELS}, got '{kind}'")
    phi = np.asarray(array_fit["phi"], dtype=np.float64)
    q = np.asarray(array_fit["q"], dtype=np.float64)
    if kind == "generalized":
        return phi, q
    sigma = stationary_model_covariance(phi, q)
    alpha, beta = (float(v) for v in np.asarray(array_fit["diagonal"]))
    return diagonal_model(sigma, alpha, beta)


class KalmanEstimator(StatisticalEstimator):
    """The statistical method's block moments filtered by a per-pixel Kalman
    filter over blocks.

    Args:
        batch, height, width, device, block, t_min, t_max, noise_var, causal,
            min_gain: as ``StatisticalEstimator`` (no smoothing: the filter
            does that).
        phi: (2, 2) transition of X - m per block; q: (2, 2) or (qaa, qab,
            qbb) the driving covariance; mean: m = (m_a, m_b), array-wide:
            one model for every image of the batch, or one per image (a
            leading axis B: the self-fitted models of ``fit_self_model``).
        p0: (2, 2) covariance of the initial state X = m, or (B, 2, 2)
            (default: each model's stationary covariance
            Sigma = Phi Sigma Phi' + Q).
        model_source: where the model came from (for the run's metadata).
        correction: what corrects the frames of block k+1 when causal:
            "predicted" (the default), its a priori estimate
            m + Phi (X^_k - m), the filter's best estimate before the block's
            own data; or "filtered", X^_k itself (the estimate of the block
            before). Non-causal: "filtered", each block's own X^.

    Before the first block the correction uses the prior m. Invalid pixels
    of a block (variance not above s_v^2) keep the prediction and are
    counted in ``invalid_counts``.

    Attributes (beyond ``StatisticalEstimator``'s):
        phi, q, mean_x: the model of each image, NumPy float64 (B, 2, 2),
            (B, 2, 2), (B, 2); ``model`` the same on the device, float64
            (B, MODEL_SIZE) (kernels/kalman.py).
        p_aa, p_ab, p_bb: the filtered covariance P, wp.array float32 (B*H*W,).
    """

    method = "kalman"
    kernel_modules = StatisticalEstimator.kernel_modules + (kalman_kernels,)
    state_arrays = StatisticalEstimator.state_arrays + ("p_aa", "p_ab", "p_bb")

    def __init__(self, batch, height, width, device=None, *, phi=((0.9, 0.0), (0.0, 0.9)),
                 q=((1e-4, 0.0), (0.0, 1e-4)), mean=(1.0, 0.0), p0=None, block: int = 64,
                 t_min: float | None = None, t_max: float | None = None, noise_var: float = 0.0,
                 causal: bool = True, min_gain: float = 1e-3, model_source: str = "given",
                 correction: str | None = None):
        if correction is None:
            correction = "predicted" if causal else "filtered"
        if correction not in CORRECTIONS:
            raise InputError(f"--kalman-correction must be one of {', '.join(CORRECTIONS)}, got '{correction}'")
        if correction == "predicted" and not causal:
            raise InputError("--kalman-correction predicted is for the causal filter: --noncausal corrects each "
                             "block with its own filtered estimate (drop one of the two)")
        self.correction = correction
        super().__init__(batch, height, width, device, block=block, t_min=t_min, t_max=t_max, noise_var=noise_var,
                         smoothing=0.0, causal=causal, min_gain=min_gain)
        self.phi, self.q, self.mean_x = check_models(phi, q, mean, batch)
        self.model_source = str(model_source)
        if p0 is None:
            p0 = np.stack([stationary_model_covariance(f, w) for f, w in zip(self.phi, self.q)])
        p0 = np.asarray(p0, dtype=np.float64)
        if p0.size not in (4, 4 * batch):
            raise InputError(f"Kalman p0 is one (2, 2) covariance or one per sequence ({batch}), got {p0.size} numbers")
        p0 = np.broadcast_to(p0.reshape(-1, 2, 2), (batch, 2, 2))
        dev, pixels = self.device, height * width

        def per_pixel(values):  # one value per image -> float32 (B*H*W,)
            return wp.array(np.repeat(np.asarray(values, dtype=np.float64), pixels).astype(np.float32),
                            dtype=wp.float32, device=dev)

        self.p_aa = per_pixel(p0[:, 0, 0])
        self.p_ab = per_pixel(0.5 * (p0[:, 0, 1] + p0[:, 1, 0]))
        self.p_bb = per_pixel(p0[:, 1, 1])
        ma, mb = self.mean_x[:, 0], self.mean_x[:, 1]
        for target, values in ((self.detector_gain, ma), (self.detector_offset, mb), (self.gain, 1.0 / ma),
                               (self.offset, -mb / ma)):
            wp.copy(target, per_pixel(values))
        self.model = wp.array(pack_model(self.phi, self.q, self.mean_x), dtype=wp.float64, device=dev)

    @property
    def parameters(self) -> dict:
        """The batch's parameters: the range and the model are one value
        where all images share it, else a list of B."""
        stat = super().parameters
        return {"block": self.block, "t_min": stat["t_min"], "t_max": stat["t_max"], "noise_var": self.noise_var,
                "causal": self.causal, "phi": _shared_model(self.phi), "q": _shared_model(self.q),
                "mean": _shared_model(self.mean_x), "model": self.model_source, "correction": self.correction}

    def image_parameters(self, image: int) -> dict:
        # the statistical method's (this class's parameters with the image's range) and the image's model
        return {**super().image_parameters(image), "phi": self.phi[image].tolist(), "q": self.q[image].tolist(),
                "mean": self.mean_x[image].tolist()}

    def launch_block_end(self, n: float, slot: int) -> None:
        """Predict and update at the end of a block of ``n`` frames, counting
        the invalid pixels in ``slot`` (the kernel alone; ``_finish_block``
        adds the observers)."""
        wp.launch(kalman_kernels.update_kalman_block, kalman_kernels.launch_size(self.num_pixels),
                  inputs=[1.0 / n, 1.0 / (n - 1.0), self.height * self.width, self.range_min, self.range_max, self.noise_var,
                          self.min_gain, int(self.correction == "predicted"), self.model, self.shift, self.mean, self.m2],
                  outputs=[self.detector_gain, self.detector_offset, self.p_aa, self.p_ab, self.p_bb, self.gain,
                           self.offset, self.invalid, slot, self._invalid_sums], device=self.device)

    def covariance(self) -> np.ndarray:
        """P per pixel, float64 (B*H*W, 2, 2)."""
        a, c, b = (v.numpy().astype(np.float64) for v in (self.p_aa, self.p_ab, self.p_bb))
        return np.stack([np.stack([a, c], -1), np.stack([c, b], -1)], -2)


def _shared_model(values):
    """One model's entry where all images share it, else a list of B."""
    return values[0].tolist() if all(np.array_equal(v, values[0]) for v in values) else values.tolist()


def fit_self_model(chunks, batch, height, width, device=None, *, block=64, t_min=None, t_max=None, noise_var=0.0,
                   kind="generalized", estimator="eiv", names=None) -> dict:
    """The first pass of ``--model-from self``: the statistical estimator over
    the sequences, the model of each image of the batch fitted to its own
    history (nuc_warp/model.py, the array-wide fit over that image's pixels;
    default the errors-in-variables estimator) and turned into the filter's
    model. An image's model does not depend on the other images.

    Args:
        chunks: iterable of frame chunks, float32 normalised (n, B, H, W) or
            flat (n*B*H*W,) on the host or the device.
        kind: ``generalized`` (Phi and Q = Sigma - Phi Sigma Phi') or
            ``diagonal`` (Torres & Hayat: Phi = diag(alpha, beta),
            Q = diag((1 - alpha^2) s_a^2, (1 - beta^2) s_b^2)).
        estimator: the correlation estimator (``eiv``, ``centered``).
        names: the images' names, for error messages.

    Returns:
        {"phi" (B, 2, 2), "q" (B, 2, 2), "mean" (B, 2), "t_min", "t_max" (B,)
        (the range each image's pass used, estimated per image when not
        given), NumPy float64; "blocks", "kind", "estimator", "q_clipped"
        (B,) bool: True where Q's negative eigenvalue was set to 0,
        "noise_ratio" (B, 2): the history's estimation noise / signal
        variance of a and b (NaN where not known)}.

    Sigma is the image-average of the pixels' centred R(0) (the estimation
    noise removed for eiv); a generalized Q that is not positive
    semi-definite has its negative eigenvalue set to 0.
    """
    from .estimator import to_device_frames
    from .model import CorrelationAccumulator, StatisticalNoise

    if kind not in MODELS:
        raise InputError(f"--kalman-model must be one of {', '.join(MODELS)}, got '{kind}'")
    est = StatisticalEstimator(batch, height, width, device, block=block, t_min=t_min, t_max=t_max,
                               noise_var=noise_var)
    est.image_names = names
    pixels = height * width
    accs = [CorrelationAccumulator(pixels, est.device) for _ in range(batch)]
    noises = [StatisticalNoise(est, image=k) for k in range(batch)]

    def history(sample_index, gain, offset):  # each image's samples to its own accumulator
        for k, acc in enumerate(accs):
            acc.add(gain[k * pixels:(k + 1) * pixels], offset[k * pixels:(k + 1) * pixels])

    est.observers += [history] + [noise.observer for noise in noises]
    for chunk in chunks:
        frames = chunk if isinstance(chunk, wp.array) else to_device_frames(np.asarray(chunk, np.float32), est.device)
        est.process(frames)
    est.finish()
    if accs[0].count < 3:
        raise InputError(f"--model-from self needs at least 3 blocks of the statistical estimator to fit the model, "
                         f"got {accs[0].count} (use a smaller --block or give --phi/--q/--mean)")
    where = (lambda k: f" of {est.image_name(k)}") if batch > 1 or names else (lambda k: "")
    fits = [_fit_image(acc, noise, kind, estimator, where(k)) for k, (acc, noise) in enumerate(zip(accs, noises))]
    phi, q, mean, clipped = (np.stack(v) for v in list(zip(*fits))[:4])
    ratio = np.array([[np.nan, np.nan] if f[4] is None else f[4] for f in fits], dtype=np.float64)
    return {"phi": phi, "q": q, "mean": mean, "t_min": est.t_min.copy(), "t_max": est.t_max.copy(),
            "blocks": accs[0].count, "kind": kind, "estimator": estimator, "q_clipped": clipped,
            "noise_ratio": ratio}


def _fit_image(acc, noise, kind, estimator, where) -> tuple:
    """(phi, q, mean, q_clipped, noise_ratio) of one image from its history's
    accumulators (noise_ratio: the fit's estimation noise / signal variance of
    a and b, or None)."""
    from .model import fit_model

    try:
        fit = fit_model(acc, estimator, noise=noise if estimator == "eiv" else None, pixel_fits=False)
    except InputError as exc:
        raise InputError(f"the model of the statistical history{where} cannot be fitted: {exc} (give "
                         f"--phi/--q/--mean)") from None
    # the centred R(0) per pixel (population mean), the fit's own but for the raw estimator
    r0 = fit["r0"] if estimator in ("eiv", "centered") else acc.correlations("centered", "population")[0]
    if estimator == "eiv":
        r0 = r0 - noise.mean()
    finite = np.isfinite(r0).all(axis=(1, 2))
    sigma = r0[finite].mean(axis=0)
    sigma = 0.5 * (sigma + sigma.T)
    if fit.get("array_degenerate") or not np.linalg.eigvalsh(sigma).min() > 0:
        ratio = fit.get("noise_ratio")
        detail = f"; estimation noise / signal variance: a {ratio[0]:.2g}, b {ratio[1]:.2g}" if ratio else ""
        raise InputError(f"the model fitted to the statistical history{where} is degenerate: the pixel-averaged R(0)"
                         f"{' less the estimation noise' if estimator == 'eiv' else ''} is not positive definite, so "
                         f"there is no Phi (the drift between blocks is below the blocks' estimation noise{detail}): "
                         f"use longer blocks (--block) or give --phi/--q/--mean")
    phi = np.asarray(fit["array"]["phi"], dtype=np.float64)
    clipped = False
    if kind == "generalized":
        q = sigma - phi @ sigma @ phi.T
        w, v = np.linalg.eigh(0.5 * (q + q.T))
        clipped = bool(w.min() < 0)
        q = (v * np.clip(w, 0.0, None)) @ v.T
    else:
        alpha, beta = (float(x) for x in np.asarray(fit["array"]["diagonal"]))
        phi, q = diagonal_model(sigma, alpha, beta)
        if not (abs(alpha) < 1 and abs(beta) < 1):
            raise InputError(f"the diagonal model fitted to the statistical history{where} is not stable "
                             f"(alpha {alpha:.4g}, beta {beta:.4g}): give --phi/--q/--mean")
    eigenvalues = np.linalg.eigvals(phi)
    if np.abs(eigenvalues).max() >= 1.0:
        raise InputError(f"the model fitted to the statistical history{where} is not stable (phi {phi.tolist()}): "
                         f"give --phi/--q/--mean")
    if (eigenvalues.real <= 0).any():
        # detector drift persists from block to block; a Phi that flips the sign of a deviation is the fit of
        # the blocks' estimation noise (measured: filters with it correct worse than the raw frames)
        raise InputError(f"the model fitted to the statistical history{where} is implausible: Phi's eigenvalues "
                         f"{np.round(eigenvalues, 3).tolist()} have a real part <= 0 (parameters that alternate "
                         f"from block to block): the history is dominated by the blocks' estimation noise (short "
                         f"blocks, or a scene whose irradiance all pixels share, such as a blackbody); use longer "
                         f"blocks (--block) or give --phi/--q/--mean")
    return phi, q, np.asarray(fit["centre"], dtype=np.float64), clipped, fit.get("noise_ratio")


# --model-from self warns when the statistical history it fits has fewer blocks than this
FEW_FIT_BLOCKS = 10
# ... and when the history's estimation noise exceeds the drift's variance by more than this (the
# fit of 30 blocks of slow drift at L = 25 has 3.5 and is still close to the truth)
NOISY_FIT_RATIO = 10.0


def resolve_parameters(params: dict, readers, device=None, chunk_frames: int = 32) -> dict:
    """The KalmanEstimator keywords from the CLI's parameters: ``phi``, ``q``,
    ``mean`` given (all three), ``model_from`` a ``nuc-warp model`` report.json
    (``model_from_report``), ``model_from="adaptive"``: the keywords of
    ``AdaptiveKalmanEstimator`` (``adapt_every``, ``kind``; no first pass; the
    driver's ``make_estimator`` builds that class when ``adapt_every`` is
    there), or ``model_from="self"``: the first pass
    (``fit_self_model``) over the readers (one batch of the same shape) with
    ``kalman_model`` generalized or diagonal: one model and irradiance range
    per reader, each from that sequence alone; its range is kept for the
    filter."""
    import logging

    params = dict(params)
    model_from = params.pop("model_from", "self") or "self"
    kind = params.pop("kalman_model", "generalized") or "generalized"
    phi, q, mean = params.pop("phi", None), params.pop("q", None), params.pop("mean", None)
    adapt_every = params.pop("adapt_every", None)
    if adapt_every is not None and model_from != "adaptive":
        raise InputError("--adapt-every is the refit interval of --model-from adaptive: drop it or give "
                         "--model-from adaptive")
    given = [v is not None for v in (phi, q, mean)]
    if any(given):
        if not all(given):
            raise InputError("--phi, --q and --mean give the Kalman model together: give all three, or none "
                             "(--model-from self fits it)")
        # a given model is used as it is: the options that choose a fitted one would be ignored without a word
        ignored = [flag for flag, set_ in (("--model-from", model_from != "self"),
                                           ("--kalman-model", kind != "generalized"),
                                           ("--model-method", params.get("model_method") is not None)) if set_]
        if ignored:
            raise InputError(f"--phi, --q and --mean give the Kalman model, which {' and '.join(ignored)} would "
                             "choose otherwise: drop one or the other")
        params.pop("model_method", None)
        return {**params, "phi": phi, "q": q, "mean": mean, "model_source": "given"}
    if model_from == "adaptive":  # one pass: the filter refits its own model (nuc_warp/kalman_adaptive.py)
        from .kalman_adaptive import ADAPT_EVERY

        if params.pop("model_method", None) is not None:
            raise InputError("--model-method chooses the fit of a --model-from REPORT.json, not of --model-from "
                             "adaptive: drop it or give the report")
        if kind not in MODELS:
            raise InputError(f"--kalman-model must be one of {', '.join(MODELS)}, got '{kind}'")
        return {**params, "adapt_every": ADAPT_EVERY if adapt_every is None else adapt_every, "kind": kind}
    if model_from != "self":
        method = params.pop("model_method", None)
        return {**params, **model_from_report(model_from, kind, method, params,
                                              full_scales=[r.full_scale for r in readers])}
    if params.pop("model_method", None) is not None:
        raise InputError("--model-method chooses the fit of a --model-from REPORT.json, not of --model-from self: "
                         "drop it or give the report")
    if kind not in MODELS:
        raise InputError(f"--kalman-model must be one of {', '.join(MODELS)}, got '{kind}'")
    _, height, width = readers[0].shape

    def chunks():
        for parts in zip(*(r.chunks(chunk_frames) for r in readers)):
            yield np.stack([h for _, h in parts], axis=1)

    names = [r.name for r in readers]
    fit = fit_self_model(chunks(), len(readers), height, width, device, block=params.get("block", 64),
                         t_min=params.get("t_min"), t_max=params.get("t_max"),
                         noise_var=params.get("noise_var", 0.0), kind=kind, names=names)
    noisy = np.nanmax(fit["noise_ratio"], axis=1) > NOISY_FIT_RATIO
    for k in np.flatnonzero(noisy):
        logging.getLogger(__name__).warning(
            "%s: the statistical blocks' estimation noise is %.3gx the variance of the drift between them: the "
            "fitted Kalman model (Phi %s) is unreliable; use longer blocks (--block) or give --phi/--q/--mean",
            names[k], float(np.nanmax(fit["noise_ratio"][k])), np.round(fit["phi"][k], 3).tolist())
    if fit["blocks"] < FEW_FIT_BLOCKS:
        logging.getLogger(__name__).warning(
            "%s: the Kalman model is fitted to %d blocks of the statistical method only (Phi %s): a fit of fewer "
            "than %d is noisy and can correct worse than --method statistical; use a shorter --block or a longer "
            "sequence, or give --phi/--q/--mean", ", ".join(names), fit["blocks"],
            np.round(fit["phi"][0], 3).tolist(), FEW_FIT_BLOCKS)
    for k, name in enumerate(names):
        logging.getLogger(__name__).info("%s: kalman model (%s, eiv fit of %d statistical blocks): phi %s, q %s, "
                                         "mean %s", name, kind, fit["blocks"], fit["phi"][k].tolist(),
                                         fit["q"][k].tolist(), fit["mean"][k].tolist())
    return {**params, "phi": fit["phi"], "q": fit["q"], "mean": fit["mean"], "t_min": fit["t_min"],
            "t_max": fit["t_max"], "model_source": f"self ({kind}, eiv)"}


def model_from_report(path: str, kind: str = "generalized", method: str | None = None, params: dict | None = None,
                      full_scales=()):
    """Phi, Q, m from a ``nuc-warp model`` report.json: the array-level fit of
    ``method`` (default: statistical when the report has it, else its only
    method). ``generalized`` takes its Phi and Q; ``diagonal`` its (alpha,
    beta) and the stationary variances of the generalized fit. The report's a
    and b are defined by its irradiance range: a run without --tmin/--tmax
    takes it; one with a different range is an error. So is a block length
    (``params["block"]``) or a full scale (``full_scales``, the run's
    readers') other than the report's: Phi, Q and m are per block of its L
    frames, in its normalised units."""
    import json

    try:
        with open(path, encoding="utf-8") as f:
            report = json.load(f)
        methods = report["methods"]
        if not isinstance(methods, dict) or not methods:
            raise TypeError("its 'methods' holds no fit")
    except KeyError as exc:
        raise InputError(f"--model-from takes 'self', 'adaptive' or a nuc-warp model report.json; {path} is not one (it has no "
                         f"{exc})") from None
    except (OSError, ValueError, TypeError) as exc:
        raise InputError(f"--model-from takes 'self', 'adaptive' or a nuc-warp model report.json; {path}: {exc}") from None
    if method is None:
        method = "statistical" if "statistical" in methods else (next(iter(methods)) if len(methods) == 1 else None)
        if method is None:
            raise InputError(f"{path} has the fits of {', '.join(methods)}: name one with --model-method")
    if method not in methods:
        raise InputError(f"{path} has no fit of '{method}' (it has {', '.join(methods)})")
    fit = methods[method]
    if fit.get("degenerate"):
        raise InputError(f"{path}: the {method} fit is degenerate ({fit.get('warning')}): give --phi/--q/--mean")
    centre = fit.get("centre")
    if centre is None or any(v is None for v in centre) or fit.get("estimator") == "raw":
        raise InputError(f"{path}: the {method} fit has no population mean (estimator {fit.get('estimator')}, "
                         f"centre per pixel or none): refit with --estimator eiv or centered --centre population")
    phi = np.asarray(fit["phi"], dtype=np.float64)
    q = np.asarray(fit["q"], dtype=np.float64)
    diagonal = fit["diagonal"]
    phi, q = model_from_fit({"phi": phi, "q": q, "diagonal": (diagonal["alpha"], diagonal["beta"])}, kind)
    w, v = np.linalg.eigh(0.5 * (q + q.T))
    q = (v * np.clip(w, 0.0, None)) @ v.T
    out = {"phi": phi, "q": q, "mean": np.asarray(centre, dtype=np.float64),
           "model_source": f"{path} ({method}, {kind})"}
    rng = fit.get("irradiance_range")
    params = params or {}
    block = (fit.get("parameters") or {}).get("block")
    if block is not None and params.get("block") is not None and int(params["block"]) != int(block):
        raise InputError(f"{path}: its model is per block of {block} frames, the run's --block is {params['block']}: "
                         f"give --block {block}")
    scale = report.get("full_scale")
    for fs in full_scales:
        if scale is not None and not np.isclose(float(fs), float(scale), rtol=1e-6):
            raise InputError(f"{path}: its model is in units of the full scale {float(scale):g} counts, this run "
                             f"normalises by {float(fs):g}: give the same --bits or --full-scale {float(scale):g}")
    if rng is not None:
        if params.get("t_min") is None:
            out["t_min"], out["t_max"] = float(rng[0]), float(rng[1])
        elif not np.allclose([params["t_min"], params["t_max"]], rng, rtol=1e-6):
            raise InputError(f"{path}: its model is in units of the irradiance range {rng[0]:g}..{rng[1]:g}, the run "
                             f"gives {params['t_min']:g}..{params['t_max']:g}: drop --tmin/--tmax or give the same")
    return out
