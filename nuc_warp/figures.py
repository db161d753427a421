"""PNG figures of the model report, through OpenImageIO (matplotlib is used
for the roughness plot when installed: ``pip install "nuc-warp[plot]"``)."""

from __future__ import annotations

import os

import numpy as np

# distinct colours (RGB 0-255) for the curves of the fallback plot
COLOURS = [(0, 0, 0), (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189)]


def _write_png(path: str, rgb: np.ndarray) -> None:
    import OpenImageIO as oiio

    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim == 2:
        rgb = rgb[:, :, None]
    tmp = f"{path}.partial.png"
    out = oiio.ImageOutput.create(tmp)
    spec = oiio.ImageSpec(rgb.shape[1], rgb.shape[0], rgb.shape[2], oiio.UINT8)
    if out is None or not out.open(tmp, spec) or not out.write_image(rgb):
        raise OSError(f"{path}: cannot write PNG ({oiio.geterror()})")
    out.close()
    os.replace(tmp, path)


def _to_uint8(image: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(image, [0.5, 99.5])
    return (np.clip((image - lo) / max(hi - lo, 1e-12), 0, 1) * 255).astype(np.uint8)


def side_by_side(path: str, frames: dict, scale: int = 2) -> None:
    """Grey images side by side (in dict order), each stretched to its own
    0.5-99.5 percentile range, separated by white bars; like the paper's Fig. 1."""
    tiles = [np.kron(_to_uint8(f), np.ones((scale, scale), dtype=np.uint8)) for f in frames.values()]
    bar = np.full((tiles[0].shape[0], 4), 255, dtype=np.uint8)
    row = np.concatenate([t for tile in tiles for t in (tile, bar)][:-1], axis=1)
    _write_png(path, row)


def roughness_plot(path: str, series: dict) -> None:
    """Roughness per frame for each series (e.g. raw and each method)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        _raster_plot(path, series)
        return
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=120)
    for name, values in series.items():
        ax.plot(np.arange(len(values)), values, label=name)
    ax.set_xlabel("frame")
    ax.set_ylabel("roughness (eq. 14)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _raster_plot(path: str, series: dict, height: int = 240, width: int = 640) -> None:
    """A plain plot without text: curves in ``COLOURS`` order (raw first),
    y from 0 to the largest value, on a light grid."""
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    img[:: height // 4, :] = 225
    img[:, :: width // 8] = 225
    top = max(float(np.max(v)) for v in series.values() if len(v)) or 1.0
    for k, values in enumerate(series.values()):
        values = np.asarray(values, dtype=np.float64)
        if len(values) < 2:
            continue
        xs = np.linspace(0, width - 1, 4 * width)
        ys = np.interp(xs, np.linspace(0, width - 1, len(values)), values)
        rows = np.clip((height - 1) - ys / top * (height - 1) * 0.95, 0, height - 1).astype(int)
        img[rows, xs.astype(int)] = COLOURS[k % len(COLOURS)]
    _write_png(path, img)
