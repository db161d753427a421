"""Synthetic IR sequences with known truth.

Detector model per pixel ``y = a*T + b + v`` (normalised units). The detector
parameters X = [a, b] drift from block to block by the generalized
Gauss-Markov model around their mean mu:

    X_{k+1} - mu = Phi (X_k - mu) + G W_k,   W_k ~ N(0, diag(drive_std^2)),

with Phi a full 2x2 matrix and G = [[1, g12], [0, 1]]. In the paper's form
X_{k+1} = Phi X_k + G W'_k this is E[W'] = G^-1 (I - Phi) mu.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError


@dataclass
class SimulatedSequence:
    """A simulated sequence and its truth.

    Attributes:
        frames: (T, H, W) uint16 counts (``bits`` given) or float32 normalised.
        scene: (T, H, W) float32, the true irradiance T, normalised units.
        gain, offset: (K, H, W) float32, true a and b of each of the K blocks
            (offset in normalised units).
        block_length: frames per block (the last block may be shorter).
        phi, g12, drive_std, mean: the drift model.
        bits, full_scale: quantisation (full_scale counts = 1.0).
    """

    frames: np.ndarray
    scene: np.ndarray
    gain: np.ndarray
    offset: np.ndarray
    block_length: int
    phi: np.ndarray
    g12: float
    drive_std: tuple
    mean: tuple
    bits: int | None
    full_scale: float

    def block_of(self, frame: int) -> int:
        return frame // self.block_length

    def truth_at(self, frame: int) -> tuple:
        """(a, b) (H, W) in force at ``frame``."""
        k = self.block_of(frame)
        return self.gain[k], self.offset[k]


def texture(height: int, width: int, rng: np.random.Generator, smoothness: float = 4.0) -> np.ndarray:
    """A periodic smooth random texture in [0, 1], float32 (height, width):
    white noise low-passed by a Gaussian of ``smoothness`` pixels (FFT)."""
    noise = rng.standard_normal((height, width))
    fy = np.fft.fftfreq(height)[:, None]
    fx = np.fft.fftfreq(width)[None, :]
    kernel = np.exp(-2.0 * (np.pi * smoothness) ** 2 * (fx**2 + fy**2))
    field = np.real(np.fft.ifft2(np.fft.fft2(noise) * kernel))
    field -= field.min()
    return (field / max(field.max(), 1e-12)).astype(np.float32)


def stationary_covariance(phi, g12: float = 0.0, drive_std=(0.01, 0.01)) -> np.ndarray:
    """Sigma = E[(X - mu)(X - mu)'] of the stationary model: the solution of
    Sigma = Phi Sigma Phi' + G diag(drive_std^2) G' (needs spectral radius < 1)."""
    phi = np.asarray(phi, dtype=np.float64)
    if np.abs(np.linalg.eigvals(phi)).max() >= 1.0:
        raise InputError(f"phi {phi.tolist()} has a spectral radius >= 1: the drift has no stationary distribution "
                         f"(use start='spread')")
    g = np.array([[1.0, g12], [0.0, 1.0]])
    q = g @ np.diag(np.square(drive_std)) @ g.T
    sigma = np.linalg.solve(np.eye(4) - np.kron(phi, phi), q.ravel()).reshape(2, 2)
    return 0.5 * (sigma + sigma.T)


def gauss_markov_parameters(num_blocks: int, height: int, width: int, rng: np.random.Generator, *,
                            phi=((0.9, 0.0), (0.0, 0.9)), g12: float = 0.0, drive_std=(0.01, 0.01),
                            mean=(1.0, 0.05), spread=(0.05, 0.05), start: str = "stationary") -> tuple:
    """Per-pixel (a, b) for ``num_blocks`` blocks, float64 (K, H, W) each.

    ``start="stationary"``: the first block X_0 - mu is drawn from the model's
    stationary distribution N(0, Sigma) (``stationary_covariance``), so every
    block has the same statistics; ``"spread"``: around ``mean`` with std
    ``spread`` (a transient toward Sigma follows when they differ). Later
    blocks follow the Gauss-Markov recursion of the module docstring.
    """
    phi = np.asarray(phi, dtype=np.float64)
    if phi.shape != (2, 2):
        raise InputError(f"phi must be 2x2, got shape {phi.shape}")
    if start not in ("stationary", "spread"):
        raise InputError(f"start must be 'stationary' or 'spread', got '{start}'")
    g = np.array([[1.0, g12], [0.0, 1.0]])
    if start == "stationary":
        w, v = np.linalg.eigh(stationary_covariance(phi, g12, drive_std))
        root = v * np.sqrt(np.clip(w, 0.0, None))  # root @ root' = Sigma (Sigma may be singular)
        dev = np.einsum("ij,jhw->ihw", root, rng.standard_normal((2, height, width)))
    else:
        dev = np.stack([rng.normal(0.0, spread[0], (height, width)), rng.normal(0.0, spread[1], (height, width))])
    out = np.empty((num_blocks, 2, height, width))
    for k in range(num_blocks):
        out[k] = dev
        w = np.stack([rng.normal(0.0, drive_std[0], (height, width)), rng.normal(0.0, drive_std[1], (height, width))])
        dev = np.einsum("ij,jhw->ihw", phi, dev) + np.einsum("ij,jhw->ihw", g, w)
    return out[:, 0] + mean[0], out[:, 1] + mean[1]


def simulate_sequence(num_frames: int = 200, height: int = 64, width: int = 80, *, block_length: int | None = None,
                      phi=((0.9, 0.0), (0.0, 0.9)), g12: float = 0.0, drive_std=(0.005, 0.005),
                      mean=(1.0, 0.05), gain_spread: float = 0.05, offset_spread: float = 0.05,
                      read_noise: float = 0.001, bits: int | None = 14, scene="texture",
                      scene_range=(0.2, 0.7), velocity=(0.7, 1.0), jitter: float = 0.5,
                      smoothness: float = 3.0, seed: int = 0, start: str | None = None) -> SimulatedSequence:
    """Simulate a raw sequence.

    Args:
        num_frames, height, width: sequence shape (T, H, W).
        block_length: frames per block of constant (a, b) (default: all).
        phi, g12, drive_std, mean: the drift model (module docstring).
        gain_spread, offset_spread: std of a and b over pixels in the first
            block with ``start="spread"`` (offset in normalised units, i.e. a
            fraction of full scale).
        start: the first block's (a, b) (``gauss_markov_parameters``): default
            ``"stationary"`` when there is more than one block (drift), and
            ``"spread"`` for a single block (no drift: the spreads are the
            fixed pattern).
        read_noise: std of the additive read noise v, normalised units.
        bits: quantise to ``bits``-bit counts (uint16, bits <= 16); None keeps
            float32 normalised frames.
        scene: ``texture`` (a periodic random texture panned across the array
            at ``velocity`` pixels/frame (rows, columns) with ``jitter``),
            ``uniform`` (T i.i.d. uniform in ``scene_range`` per pixel and
            frame, the statistical algorithm's assumption), or an array
            (T, H, W) of a real sequence, rescaled to ``scene_range``.
        scene_range: (Tmin, Tmax) of the irradiance, normalised units.
        smoothness: texture correlation length, pixels.
        seed: seed of the generator (results are reproducible).
    """
    if num_frames < 1 or height < 2 or width < 2:
        raise InputError(f"bad sequence shape ({num_frames}, {height}, {width})")
    if bits is not None and not 1 <= bits <= 16:
        raise InputError(f"bits must be in 1..16 (uint16 output) or None, got {bits}")
    rng = np.random.default_rng(seed)
    if block_length is not None and block_length < 1:  # 0 is not "not given"
        raise InputError(f"block length must be >= 1 frame, got {block_length}")
    block_length = num_frames if block_length is None else int(block_length)
    num_blocks = -(-num_frames // block_length)
    tmin, tmax = scene_range
    scene_frames = _scene(scene, num_frames, height, width, rng, tmin, tmax, velocity, jitter, smoothness)
    if start is None:
        start = "stationary" if num_blocks > 1 else "spread"
    gain, offset = gauss_markov_parameters(num_blocks, height, width, rng, phi=phi, g12=g12, drive_std=drive_std,
                                           mean=mean, spread=(gain_spread, offset_spread), start=start)
    blocks = np.arange(num_frames) // block_length
    y = gain[blocks] * scene_frames + offset[blocks] + rng.normal(0.0, read_noise, scene_frames.shape)
    full_scale = 1.0
    if bits is not None:
        full_scale = float(2**bits - 1)
        frames = np.clip(np.rint(y * full_scale), 0, full_scale).astype(np.uint16)
    else:
        frames = y.astype(np.float32)
    return SimulatedSequence(frames, scene_frames.astype(np.float32), gain.astype(np.float32),
                             offset.astype(np.float32), block_length, np.asarray(phi, dtype=np.float64),
                             float(g12), tuple(drive_std), tuple(mean), bits, full_scale)


def _scene(scene, num_frames, height, width, rng, tmin, tmax, velocity, jitter, smoothness):
    if isinstance(scene, str) and scene == "uniform":
        return rng.uniform(tmin, tmax, (num_frames, height, width))
    if isinstance(scene, str) and scene == "texture":
        tex = texture(2 * height, 2 * width, rng, smoothness).astype(np.float64)
        rows = np.arange(height)
        cols = np.arange(width)
        out = np.empty((num_frames, height, width))
        for t in range(num_frames):
            dy = int(round(velocity[0] * t + rng.uniform(-jitter, jitter)))
            dx = int(round(velocity[1] * t + rng.uniform(-jitter, jitter)))
            out[t] = tex[np.ix_((rows + dy) % tex.shape[0], (cols + dx) % tex.shape[1])]
        return tmin + (tmax - tmin) * out
    if isinstance(scene, str):
        raise InputError(f"scene must be 'texture', 'uniform' or an array, got '{scene}'")
    real = np.asarray(scene, dtype=np.float64)
    if real.ndim != 3 or real.shape[1:] != (height, width):
        raise InputError(f"scene array must be (T, {height}, {width}), got {real.shape}")
    real = real[np.arange(num_frames) % real.shape[0]]
    lo, hi = real.min(), real.max()
    return tmin + (tmax - tmin) * (real - lo) / max(hi - lo, 1e-12)


def add_fixed_pattern(counts: np.ndarray, bits: int, *, gain_spread: float = 0.03, offset_spread: float = 0.01,
                      column_spread: float = 0.01, seed: int = 0) -> tuple:
    """Add a known synthetic gain/offset pattern to a real sequence of counts.

    y' = a * y + b with a = 1 + pixel noise, b = pixel noise + column stripes
    (offsets as fractions of full scale). Returns (counts' uint16, a, b float32
    (H, W), b in normalised units).
    """
    rng = np.random.default_rng(seed)
    full_scale = float(2**bits - 1)
    _, height, width = counts.shape
    a = 1.0 + rng.normal(0.0, gain_spread, (height, width))
    b = rng.normal(0.0, offset_spread, (height, width)) + rng.normal(0.0, column_spread, (1, width))
    y = a * (counts.astype(np.float64) / full_scale) + b
    out = np.clip(np.rint(y * full_scale), 0, full_scale).astype(np.uint16)
    return out, a.astype(np.float32), b.astype(np.float32)


class PannedSequence:
    """A long panned-texture sequence with fixed FPN, generated chunk by chunk.

    The same scene as ``simulate_sequence(scene="texture")`` (a periodic
    texture of 2H x 2W panned at ``velocity`` pixels/frame with ``jitter``)
    and one fixed detector (a, b), for runs too long to hold in memory (long-run
    tests of LMS/RLS). Every frame depends on its index only, not on how the
    sequence is cut into chunks: the jitter is drawn once for all frames and
    the read noise per group of ``NOISE_FRAMES`` frames from its own seed.

    Attributes:
        gain, offset: true a and b, float32 (H, W), b in normalised units.
        full_scale: counts per normalised unit (2**bits - 1, or 1.0).
    """

    NOISE_FRAMES = 64

    def __init__(self, num_frames: int, height: int, width: int, *, gain_spread: float = 0.05,
                 offset_spread: float = 0.05, mean=(1.0, 0.05), read_noise: float = 0.001, bits: int | None = 14,
                 scene_range=(0.2, 0.7), velocity=(0.7, 1.0), jitter: float = 0.5, smoothness: float = 3.0,
                 seed: int = 0):
        if num_frames < 1 or height < 2 or width < 2:
            raise InputError(f"bad sequence shape ({num_frames}, {height}, {width})")
        rng = np.random.default_rng(seed)
        self.num_frames, self.height, self.width = num_frames, height, width
        self.texture = texture(2 * height, 2 * width, rng, smoothness).astype(np.float64)
        self.gain = rng.normal(mean[0], gain_spread, (height, width)).astype(np.float32)
        self.offset = rng.normal(mean[1], offset_spread, (height, width)).astype(np.float32)
        t = np.arange(num_frames)
        self._dy = np.rint(velocity[0] * t + rng.uniform(-jitter, jitter, num_frames)).astype(np.int64)
        self._dx = np.rint(velocity[1] * t + rng.uniform(-jitter, jitter, num_frames)).astype(np.int64)
        self.scene_range, self.read_noise, self.bits, self.seed = scene_range, read_noise, bits, seed
        self.full_scale = float(2**bits - 1) if bits is not None else 1.0

    def scene(self, start: int, stop: int) -> np.ndarray:
        """True irradiance of frames [start, stop), float32 (n, H, W)."""
        th, tw = self.texture.shape
        rows = (np.arange(self.height)[None, :] + self._dy[start:stop, None]) % th
        cols = (np.arange(self.width)[None, :] + self._dx[start:stop, None]) % tw
        tmin, tmax = self.scene_range
        return (tmin + (tmax - tmin) * self.texture[rows[:, :, None], cols[:, None, :]]).astype(np.float32)

    def frames(self, start: int, stop: int) -> np.ndarray:
        """Raw frames [start, stop) in normalised units (quantised to ``bits``),
        float32 (n, H, W)."""
        y = self._raw(start, stop)
        if self.bits is not None:
            y = np.clip(np.rint(y * self.full_scale), 0, self.full_scale) / self.full_scale
        return y.astype(np.float32)

    def counts(self, start: int, stop: int) -> np.ndarray:
        """Raw frames [start, stop) as ``bits``-bit counts, uint16 (n, H, W)."""
        if self.bits is None:
            raise InputError("a sequence simulated with bits=None has no counts")
        return np.clip(np.rint(self._raw(start, stop) * self.full_scale), 0, self.full_scale).astype(np.uint16)

    def _raw(self, start, stop):
        y = self.gain * self.scene(start, stop).astype(np.float64) + self.offset
        k = self.NOISE_FRAMES
        noise = np.concatenate([np.random.default_rng((self.seed, g)).normal(0.0, self.read_noise,
                                                                             (k, self.height, self.width))
                                for g in range(start // k, -(-stop // k))])
        return y + noise[start - (start // k) * k:][: stop - start]
