"""Image-quality metrics: roughness (eq. 14) and PSNR against a known scene;
the a priori prediction MSE of a drift model against known parameters."""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels import roughness as roughness_kernels

SUMS_PER_ROW = 4  # launch_roughness: |horizontal|, |vertical|, |value| sums and the NaN/Inf count


def roughness(frames: wp.array, height: int, width: int) -> np.ndarray:
    """Roughness of every image in a flat float32 device array of stacked
    H x W images (Warp reduction; float64 partial sums).

    Returns:
        float64 (images,): (||h*f||_1 + ||h^T*f||_1) / ||f||_1, h = [1, -1],
        valid differences only; 0 for an all-zero image.
    """
    sums = wp.empty(SUMS_PER_ROW * (frames.shape[0] // width), dtype=wp.float64, device=frames.device)
    launch_roughness(frames, height, width, sums)
    return roughness_from_sums(sums.numpy(), height)


def launch_roughness(frames: wp.array, height: int, width: int, sums: wp.array) -> None:
    """Launch the per-row partial sums of ``roughness`` and the per-row NaN/Inf
    counts into ``sums`` (float64, at least SUMS_PER_ROW * rows) without
    waiting; read them with ``roughness_from_sums`` and ``nonfinite_from_sums``."""
    kernel = roughness_kernels.sum_roughness_rows_cpu if frames.device.is_cpu else roughness_kernels.sum_roughness_rows
    wp.launch(kernel, frames.shape[0] // width, inputs=[frames, height, width], outputs=[sums], device=frames.device)


def roughness_from_sums(sums: np.ndarray, height: int) -> np.ndarray:
    """Roughness per image from the row sums (SUMS_PER_ROW * rows,) of
    ``launch_roughness`` (NaN for an image holding NaN/Inf)."""
    s = np.asarray(sums).reshape(-1, height, SUMS_PER_ROW).sum(axis=1)
    return np.divide(s[:, 0] + s[:, 1], s[:, 2], out=np.zeros(len(s)), where=s[:, 2] != 0)


def nonfinite_from_sums(sums: np.ndarray, height: int) -> np.ndarray:
    """NaN/Inf values per image (int64) from the row sums of ``launch_roughness``."""
    return np.asarray(sums).reshape(-1, height, SUMS_PER_ROW)[:, :, 3].sum(axis=1).astype(np.int64)


def roughness_numpy(images: np.ndarray) -> np.ndarray:
    """NumPy reference of ``roughness`` for images (..., H, W)."""
    f = np.asarray(images, dtype=np.float64)
    h = np.abs(np.diff(f, axis=-1)).sum(axis=(-2, -1))
    v = np.abs(np.diff(f, axis=-2)).sum(axis=(-2, -1))
    a = np.abs(f).sum(axis=(-2, -1))
    return (h + v) / a


def fit_to_scene(image: np.ndarray, scene: np.ndarray) -> np.ndarray:
    """The affine map ``alpha*image + beta`` closest (least squares) to ``scene``.

    A scene-based NUC recovers the scene only up to a global gain and offset,
    so images are compared with the truth after this fit.
    """
    x = np.asarray(image, dtype=np.float64).ravel()
    t = np.asarray(scene, dtype=np.float64).ravel()
    xc = x - x.mean()
    denom = float(xc @ xc)
    alpha = float(xc @ (t - t.mean())) / denom if denom > 0 else 0.0
    return (alpha * (np.asarray(image, dtype=np.float64) - x.mean()) + t.mean()).reshape(np.shape(scene))


def rmse(image: np.ndarray, scene: np.ndarray) -> float:
    """RMSE between the scene and the best affine fit of the image to it."""
    return float(np.sqrt(np.mean((fit_to_scene(image, scene) - scene) ** 2)))


def psnr(image: np.ndarray, scene: np.ndarray) -> float:
    """PSNR in dB: 20*log10(peak / rmse(image, scene)), peak the scene's
    range (max - min) over the frame."""
    scene = np.asarray(scene, dtype=np.float64)
    peak = float(scene.max() - scene.min())
    err = rmse(image, scene)
    return float("inf") if err == 0 else 20.0 * np.log10(peak / err)


def mean_psnr(images: np.ndarray, scenes: np.ndarray) -> float:
    """Mean of ``psnr`` over frames (T, H, W)."""
    return float(np.mean([psnr(x, t) for x, t in zip(images, scenes)]))


def one_step_prediction(est_a, est_b, phi, mean) -> tuple:
    """X-_k = m + Phi (X^_{k-1} - m) of every block k from the estimates X^ =
    [a, b] (K, ...) of blocks 0..K-1, with X^_{-1} = m (the prior before the
    first block): (pred_a, pred_b) float64 (K, ...). A Kalman filter's a
    priori state (kernels/kalman.py predicts the same way)."""
    ea, eb = (np.asarray(v, dtype=np.float64) for v in (est_a, est_b))
    phi = np.asarray(phi, dtype=np.float64).reshape(2, 2)
    ma, mb = (float(v) for v in np.asarray(mean, dtype=np.float64).reshape(2))
    da = np.concatenate([np.zeros_like(ea[:1]), ea[:-1] - ma])  # X^_{k-1} - m, zero for k = 0
    db = np.concatenate([np.zeros_like(eb[:1]), eb[:-1] - mb])
    return ma + phi[0, 0] * da + phi[0, 1] * db, mb + phi[1, 0] * da + phi[1, 1] * db


def prediction_mse(est_a, est_b, true_a, true_b, phi, mean, burn: int = 0) -> tuple:
    """A priori (one-step) prediction MSE of a Gauss-Markov model against the truth.

    The prediction X-_k = m + Phi (X^_{k-1} - m) of every block k
    (``one_step_prediction``) vs the true X_k; the mean squared error over
    pixels and blocks k >= ``burn``.

    Args:
        est_a, est_b: (K, ...) estimates X^_k = [a, b] of blocks 0..K-1.
        true_a, true_b: (K, ...) or longer, the true parameters of the blocks.
        phi: (2, 2) transition; mean: m = (m_a, m_b).
        burn: the first block counted.

    Returns:
        (mse_a, mse_b) float.
    """
    k = len(est_a)
    if not 0 <= burn < k:
        raise ValueError(f"burn-in {burn} outside 0..{k - 1} blocks")
    pa, pb = one_step_prediction(est_a, est_b, phi, mean)
    ta, tb = (np.asarray(v, dtype=np.float64)[:k] for v in (true_a, true_b))
    return float(((pa - ta)[burn:] ** 2).mean()), float(((pb - tb)[burn:] ** 2).mean())
