"""PNG figures of the model report (matplotlib, Agg backend)."""

from __future__ import annotations

import os

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str) -> None:
    tmp = f"{path}.partial.png"
    fig.savefig(tmp)
    os.replace(tmp, path)


def _stretch(image: np.ndarray) -> tuple:
    lo, hi = np.percentile(image, [0.5, 99.5])
    return float(lo), float(max(hi, lo + 1e-12))


def side_by_side(path: str, frames: dict, titles: dict | None = None) -> None:
    """Grey images side by side (in dict order), like the paper's Fig. 1; each
    stretched to its own 0.5-99.5 percentile range, titled by its key (or
    ``titles[key]``)."""
    plt = _pyplot()
    n = len(frames)
    h, w = next(iter(frames.values())).shape
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.2 * h / w + 0.6), dpi=120, squeeze=False)
    for ax, (name, image) in zip(axes[0], frames.items()):
        lo, hi = _stretch(image)
        ax.imshow(image, cmap="gray", vmin=lo, vmax=hi, interpolation="nearest")
        ax.set_title((titles or {}).get(name, "raw" if name == "raw" else f"corrected: {name}"))
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def roughness_plot(path: str, series: dict) -> None:
    """Roughness (eq. 14, dimensionless) per frame for each series (raw and
    each method), with axes, labels and a legend."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=120)
    for name, values in series.items():
        ax.plot(np.arange(len(values)), values, label=name, color="black" if name == "raw" else None)
    ax.set_xlabel("frame index")
    ax.set_ylabel("roughness rho(f) (dimensionless)")
    ax.set_title("Roughness per frame")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
