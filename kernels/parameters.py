"""Conversions between the correction (g, o) and the detector model (a, b).

Correction ``x = g*y + o``; detector model ``y = a*T + b``: ``a = 1/g`` and
``b = -o/g``. All arrays float32, flat (B*H*W,).
"""

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def correction_to_detector(
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    detector_gain: wp.array(dtype=wp.float32),
    detector_offset: wp.array(dtype=wp.float32),
):
    """a = 1/g, b = -o/g (0 where g is 0, which no estimator produces)."""
    p = wp.tid()
    g = gain[p]
    inv = float(0.0)
    if g != 0.0:
        inv = 1.0 / g
    detector_gain[p] = inv
    detector_offset[p] = -offset[p] * inv


@wp.kernel
def apply_correction(
    frames: wp.array(dtype=wp.float32),
    frame_offset: int,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    corrected: wp.array(dtype=wp.float32),
):
    """corrected = g*y + o for one frame of a batch starting at frame_offset."""
    p = wp.tid()
    corrected[frame_offset + p] = gain[p] * frames[frame_offset + p] + offset[p]


@wp.kernel
def scale_images(
    images: wp.array(dtype=wp.float32),
    image_pixels: int,
    batch: int,
    scales: wp.array(dtype=wp.float32),
):
    """images *= scales[image % batch] in place: stacked frames of a batch of
    ``batch`` images of ``image_pixels`` values each (output units)."""
    p = wp.tid()
    images[p] = images[p] * scales[(p / image_pixels) % batch]


@wp.kernel
def normalise_counts(
    counts: wp.array(dtype=Any),
    image_pixels: int,
    batch: int,
    inv_scales: wp.array(dtype=wp.float32),
    frames: wp.array(dtype=wp.float32),
):
    """frames = counts / full_scale[image % batch]: raw integer counts (uint8
    or uint16, see the overloads) copied to the device as they are, fewer
    bytes than float32, and normalised there."""
    p = wp.tid()
    frames[p] = wp.float32(counts[p]) * inv_scales[(p / image_pixels) % batch]


for _count_type in (wp.uint8, wp.uint16):
    wp.overload(normalise_counts, {"counts": wp.array(dtype=_count_type)})
