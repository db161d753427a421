"""Separable spatial low-pass filters (box or Gaussian) over stacked images.

A (2r+1)-tap filter along rows (``filter_rows``) then along columns
(``filter_along`` with the row stride, fused into the consumer kernel, e.g.
``update_rls``): 2(2r+1) reads per pixel
instead of (2r+1)^2. At the borders the weights are renormalised over the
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


@wp.kernel
def filter_rows(
    src: wp.array(dtype=wp.float32),
    src_offset: int,
    height: int,
    width: int,
    weights: wp.array(dtype=wp.float32),
    radius: int,
    dst: wp.array(dtype=wp.float32),
):
    """dst = src filtered along each row; src float32 flat, its images*H*W
    values from ``src_offset``; dst float32 (images*H*W,); weights float32
    (2*radius+1,)."""
    p = wp.tid()
    j = p % width
    dst[p] = filter_along(src, src_offset + p, j, width, 1, weights, radius)
