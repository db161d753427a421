"""Single-pass adaptive Kalman filter (issue 11, beyond the paper).

``--model-from self`` reads the sequence twice: a statistical pass fits the
model, a second pass filters. The adaptive filter does both in one pass: at
every block end it also makes the statistical method's estimate of the block
(``block_stats.finish_block`` into arrays of its own, the same numbers the
first pass of ``fit_self_model`` makes) and adds it to the running
correlations and estimation-noise sums of ``nuc_warp.model`` on the device;
every ``adapt_every`` blocks (and at the end) it reads them to the host once
and refits each image's Phi, Q, m with ``_fit_image`` (the eiv fit of
``--model-from self``). After the last block the model in force is the one
``--model-from self`` fits to the same blocks.

It fits the statistical history, not its own filtered X^: the filter's
estimate is smoothed by the model in force (correlated across blocks, with a
variance the filter has shrunk), so its correlations would return that model
rather than the drift's.

Before the first refit the filter has no model. Its prior is the one that
assumes nothing: Phi = I (persistence) and Q = PRIOR_VARIANCE I, so large
that P- -> infinity and each update returns the block's statistical estimate
(the limit docs/kalman.md derives), and the causal correction of block k+1 is
block k's estimate: until the first refit the filter is the causal
statistical method (to ~1e-6). A refit that fails (fewer than 3 blocks, an
unstable Phi, a non-finite or indefinite model) keeps the model in force and
is counted (``refit_failures``, ``last_failure``); P carries over a refit.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .errors import InputError
from .kalman import MODELS, KalmanEstimator, _fit_image, check_model, pack_model, stationary_model_covariance
from .kernels import block_stats as block_kernels
from .kernels import correlation as correlation_kernels
from .kernels import mat22 as mat22_kernels
from .model import CorrelationAccumulator, StatisticalNoise

# Blocks between two refits. The loss against --model-from self is the N
# blocks of the statistical method before the first model; the cost a refit
# (host reads of a few hundred bytes per pixel and NumPy averages: ~0.2 s at 512x640
# on a 2-core CPU, +0.35 ms per frame at L = 64 every 8 blocks). With 8 the
# one pass costs less than --model-from self's first pass; docs/kalman.md
# has the measurements for 4, 8 and 16.
ADAPT_EVERY = 8
# The prior's Q and P0 (normalised units^2; a ~ 1, b ~ 0): effectively
# infinite, the update is the statistical estimate to ~R/PRIOR_VARIANCE.
PRIOR_VARIANCE = 1e6
FIT_ESTIMATORS = ("eiv", "centered")
# the attributes of the running correlations saved in the state
_HISTORY_ARRAYS = ("shift", "last", "sum_z", "sum_zz", "sum_zz_lag")


class _StatisticalView:
    """What ``StatisticalNoise`` reads of a statistical estimator, for the
    adaptive filter's own per-block statistical estimate (no smoothing)."""

    method = "statistical"
    smoothing = 0.0

    def __init__(self, est):
        self._est = est
        self.batch, self.height, self.width, self.device = est.batch, est.height, est.width, est.device
        self.noise_var = est.noise_var
        self.last_block_frames = 0

    @property
    def t_min(self):
        return self._est.t_min

    @property
    def t_max(self):
        return self._est.t_max


class _ImageNoise:
    """One image's E[ee'] (``StatisticalNoise.mean`` of its pixels)."""

    def __init__(self, values):
        self.values = values

    def mean(self):
        return self.values


def _image_accumulator(acc: CorrelationAccumulator, image: int, pixels: int) -> CorrelationAccumulator:
    """A view of image ``image``'s pixels of a batch-wide accumulator (its
    arrays are slices: no copy), for the per-image fit."""
    view = CorrelationAccumulator.__new__(CorrelationAccumulator)
    view.num_pixels, view.device, view.count = pixels, acc.device, acc.count
    for name in _HISTORY_ARRAYS:
        setattr(view, name, getattr(acc, name)[image * pixels:(image + 1) * pixels])
    return view


class AdaptiveKalmanEstimator(KalmanEstimator):
    """The Kalman filter with its model refitted every ``adapt_every`` blocks
    from the running correlations of its own per-block statistical estimates
    (module docstring).

    Args:
        batch, height, width, device, block, t_min, t_max, noise_var, causal,
            min_gain, correction: as ``KalmanEstimator``.
        adapt_every: N, blocks between two refits (>= 1; default
            ADAPT_EVERY); the end of the sequence (``finish``) refits once
            more, on every block.
        kind: the fitted model, ``generalized`` or ``diagonal``.
        estimator: the correlation estimator of the fit, ``eiv`` (default)
            or ``centered``.
        model_source: for the run's metadata (default "adaptive (KIND,
            ESTIMATOR, every N blocks)").

    Attributes (beyond ``KalmanEstimator``'s; ``phi``, ``q``, ``mean_x`` and
    ``model`` are the model in force):
        stat_gain, stat_offset: the statistical estimate of the last block,
            wp.array float32 (B*H*W,) (an invalid pixel keeps the previous one).
        history: ``CorrelationAccumulator`` of (stat_gain, stat_offset) over
            the blocks, all B*H*W pixels (each image is fitted on its own).
        noise: ``StatisticalNoise`` of the same blocks.
        refits, refit_failures: per image, int64 (B,): refits that changed
            the model, and those that failed and kept it.
        model_blocks: per image, int64 (B,): blocks the model in force was
            fitted to (0: the prior).
        last_failure: per image, why its last failed refit failed ("" if none).
    """

    state_arrays = KalmanEstimator.state_arrays + ("model", "stat_gain", "stat_offset")
    kernel_modules = KalmanEstimator.kernel_modules + (correlation_kernels, mat22_kernels)

    def __init__(self, batch, height, width, device=None, *, adapt_every: int = ADAPT_EVERY,
                 kind: str = "generalized", estimator: str = "eiv", block: int = 64, t_min=None, t_max=None,
                 noise_var: float = 0.0, causal: bool = True, min_gain: float = 1e-3, correction: str | None = None,
                 model_source: str | None = None):
        if kind not in MODELS:
            raise InputError(f"--kalman-model must be one of {', '.join(MODELS)}, got '{kind}'")
        if estimator not in FIT_ESTIMATORS:
            raise InputError(f"the adaptive fit's estimator must be one of {', '.join(FIT_ESTIMATORS)}, "
                             f"got '{estimator}'")
        if isinstance(adapt_every, bool) or not isinstance(adapt_every, (int, np.integer)) or adapt_every < 1:
            raise InputError(f"--adapt-every is a number of blocks >= 1, got {adapt_every!r}")
        prior = PRIOR_VARIANCE * np.eye(2)
        super().__init__(batch, height, width, device, phi=np.eye(2), q=prior, mean=(1.0, 0.0), p0=prior,
                         block=block, t_min=t_min, t_max=t_max, noise_var=noise_var, causal=causal,
                         min_gain=min_gain, correction=correction,
                         model_source=model_source or f"adaptive ({kind}, {estimator}, every {int(adapt_every)} "
                                                      f"blocks)")
        self.adapt_every, self.kind, self.fit_estimator = int(adapt_every), kind, estimator
        n, dev = self.num_pixels, self.device
        self.stat_gain = wp.ones(n, dtype=wp.float32, device=dev)
        self.stat_offset = wp.zeros(n, dtype=wp.float32, device=dev)
        # finish_block's other outputs, never read (smoothing 0: ``estimated`` does not matter)
        self._stat_correction = (wp.empty(n, dtype=wp.float32, device=dev), wp.empty(n, dtype=wp.float32, device=dev))
        self._stat_estimated = wp.zeros(n, dtype=wp.int32, device=dev)
        self._stat_invalid = wp.zeros(n, dtype=wp.int32, device=dev)
        self._stat_invalid_sums = wp.zeros(batch, dtype=wp.int32, device=dev)
        self.history = CorrelationAccumulator(n, dev)
        self._view = _StatisticalView(self)
        self.noise = StatisticalNoise(self._view)
        self.refits = np.zeros(batch, dtype=np.int64)
        self.refit_failures = np.zeros(batch, dtype=np.int64)
        self.model_blocks = np.zeros(batch, dtype=np.int64)
        self.last_failure = [""] * batch
        self._refit_at = 0  # history.count at the last refit

    @property
    def parameters(self) -> dict:
        """``KalmanEstimator.parameters`` with phi, q, mean those of the prior
        (the run's parameters, checked on resume); ``adaptive_model`` has the
        model in force."""
        return {**super().parameters, **self.prior_model(), "adapt_every": self.adapt_every,
                "kalman_model": self.kind, "fit_estimator": self.fit_estimator}

    def image_parameters(self, image: int) -> dict:
        return {**super().image_parameters(image), **self.prior_model()}

    @staticmethod
    def prior_model() -> dict:
        """The model before the first refit."""
        return {"phi": np.eye(2).tolist(), "q": (PRIOR_VARIANCE * np.eye(2)).tolist(), "mean": [1.0, 0.0]}

    def adaptive_model(self, image: int) -> dict:
        """Image ``image``'s model in force and its refits (the run's metadata)."""
        return {"phi": self.phi[image].tolist(), "q": self.q[image].tolist(), "mean": self.mean_x[image].tolist(),
                "blocks": int(self.model_blocks[image]), "refits": int(self.refits[image]),
                "refit_failures": int(self.refit_failures[image]), "last_failure": self.last_failure[image] or None,
                "adapt_every": self.adapt_every, "kind": self.kind, "estimator": self.fit_estimator}

    def graph_safe(self, num_frames: int) -> bool:
        # a block end adds to the history on the host's count, a refit reads it: no graph replay
        return False

    def launch_block_end(self, n: float, slot: int) -> None:
        """The block's statistical estimate into ``stat_gain``/``stat_offset``
        and into the history (three small launches, device only), then the
        Kalman update with the model in force."""
        wp.launch(block_kernels.finish_block, self.num_pixels,
                  inputs=[n, self.height * self.width, self.range_min, self.range_max, self.noise_var,
                          self.min_gain, 0.0, self.shift, self.mean, self.m2],
                  outputs=[self.stat_gain, self.stat_offset, *self._stat_correction, self._stat_estimated,
                           self._stat_invalid, 0, self._stat_invalid_sums], device=self.device)
        self.history.add(self.stat_gain, self.stat_offset)
        self._view.last_block_frames = int(n)
        self.noise.observer(self.history.count - 1, self.stat_gain, self.stat_offset)
        # refit before this block's update, so that the update and the next block's correction use the new
        # model; counted on the history (in the state: a resumed run refits at the same blocks)
        if self.history.count % self.adapt_every == 0:
            self.refit()
        super().launch_block_end(n, slot)

    def finish(self) -> None:
        """End of the sequence: the partial last block, then a refit on every
        block (unless the last block end refitted already)."""
        super().finish()
        if self.history.count > self._refit_at:
            self.refit()

    def refit(self) -> np.ndarray:
        """Refit each image's model to the history so far (host reads of the
        accumulators, once per refit). Returns a bool (B,): True where the
        model changed; a failed refit keeps the image's model and is counted."""
        pixels = self.height * self.width
        count = self.history.count
        self._refit_at = count
        changed = np.zeros(self.batch, dtype=bool)
        noise = self.noise.mean() if self.fit_estimator == "eiv" and count >= 3 else None
        for k in range(self.batch):
            try:
                if count < 3:
                    raise InputError(f"{count} block(s): the fit needs 3")
                acc = _image_accumulator(self.history, k, pixels)
                image_noise = None if noise is None else _ImageNoise(noise[k * pixels:(k + 1) * pixels])
                with np.errstate(all="ignore"):
                    phi, q, mean, _, _ = _fit_image(acc, image_noise, self.kind, self.fit_estimator, "")
                phi, q, mean = check_model(phi, q, mean)
                stationary_model_covariance(phi, q)  # raises unless stable (_fit_image checks it too)
            except (InputError, np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
                self.refit_failures[k] += 1
                self.last_failure[k] = f"block {count}: {exc}"
                continue
            self.phi[k], self.q[k], self.mean_x[k] = phi, q, mean
            self.refits[k] += 1
            self.model_blocks[k] = count
            changed[k] = True
        if changed.any():  # in place: the block-end launch keeps its array
            wp.copy(self.model, wp.array(pack_model(self.phi, self.q, self.mean_x), dtype=wp.float64,
                                         device=self.device))
        return changed

    def state_dict(self) -> dict:
        state = super().state_dict()
        for name in _HISTORY_ARRAYS:
            state[f"adapt_{name}"] = getattr(self.history, name).numpy().copy()
        state["adapt_noise"] = self.noise.sum.numpy().copy()
        state.update(adapt_count=self.history.count, adapt_noise_count=self.noise.count,
                     adapt_refit_at=self._refit_at, adapt_refits=self.refits.copy(),
                     adapt_failures=self.refit_failures.copy(), adapt_model_blocks=self.model_blocks.copy(),
                     adapt_last_failure=np.array(self.last_failure, dtype=str))
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore a ``state_dict``: the filter, the model in force, the
        history and the refit counters."""
        super().load_state_dict(state)
        targets = {f"adapt_{name}": getattr(self.history, name) for name in _HISTORY_ARRAYS}
        targets["adapt_noise"] = self.noise.sum
        for key, target in targets.items():
            values = np.asarray(state.get(key)) if key in state else None
            expected = (target.shape[0], *((2,) if target.dtype == wp.vec2d else (2, 2)))
            if values is None or values.shape != expected or values.dtype != np.float64:
                raise InputError(f"saved state '{key}' is missing or not float64 {expected}")
            wp.copy(target, wp.array(np.ascontiguousarray(values), dtype=target.dtype, device=self.device))
        for key in ("adapt_count", "adapt_noise_count", "adapt_refit_at", "adapt_refits", "adapt_failures",
                    "adapt_model_blocks", "adapt_last_failure"):
            if key not in state:
                raise InputError(f"saved state has no '{key}'")
        self.history.count = int(state["adapt_count"])
        self.noise.count = int(state["adapt_noise_count"])
        self._refit_at = int(state["adapt_refit_at"])
        per_image = [np.asarray(state[k]).reshape(-1) for k in ("adapt_refits", "adapt_failures", "adapt_model_blocks",
                                                                 "adapt_last_failure")]
        if any(v.shape != (self.batch,) for v in per_image):
            raise InputError(f"saved state's refit counters are not one per sequence ({self.batch})")
        self.refits, self.refit_failures, self.model_blocks = (v.astype(np.int64) for v in per_image[:3])
        self.last_failure = [str(v) for v in per_image[3]]
        packed = self.model.numpy().astype(np.float64)
        self.phi = packed[:, :4].reshape(-1, 2, 2).copy()
        self.q = packed[:, [4, 5, 5, 6]].reshape(-1, 2, 2).copy()
        self.mean_x = packed[:, 7:9].copy()
