"""Separable spatial low-pass filters (box or Gaussian) over stacked images.

A (2r+1)-tap filter along rows then along columns (``filter_along`` with
stride 1, then with the row stride), each pass fused into a kernel of the
consumer (kernels/rls.py): 2(2r+1) reads per pixel instead of (2r+1)^2. At the borders the weights are renormalised over the
taps inside the image; since the inside region is a rectangle, this equals the
2D filter renormalised over the inside pixels.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def filter_along(
    src: wp.array(dtype=wp.float32),
    center: int,
    position: int,
    length: int,
    stride: int,
    weights: wp.array(dtype=wp.float32),
    radius: int,
) -> float:
    """Normalised 1D filter of ``src`` at flat index ``center``, which is at
    ``position`` along a line of ``length`` samples spaced ``stride`` apart."""
    lo = wp.max(-radius, -position)
    hi = wp.min(radius, length - 1 - position)
    total = float(0.0)
    norm = float(0.0)
    for t in range(lo, hi + 1):
        w = weights[t + radius]
        total += w * src[center + t * stride]
        norm += w
    return total / norm


@wp.func
def filter_corrected_along_row(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    center: int,
    position: int,
    length: int,
    weights: wp.array(dtype=wp.float32),
    radius: int,
) -> float:
    """``filter_along`` a row of the corrected frame x = g*y + o, computed on
    the fly from the raw frame and the state (no x written and read back)."""
    lo = wp.max(-radius, -position)
    hi = wp.min(radius, length - 1 - position)
    total = float(0.0)
    norm = float(0.0)
    for t in range(lo, hi + 1):
        w = weights[t + radius]
        n = center + t
        total += w * (gain[n] * frames[frame_offset + n] + offset[n])
        norm += w
    return total / norm
