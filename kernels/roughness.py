"""Roughness (eq. 14) partial sums, one thread per image row.

rho(f) = (||h * f||_1 + ||h^T * f||_1) / ||f||_1 with h = [1, -1]: the sums of
absolute horizontal and vertical first differences (valid part only, no
padding) over the sum of absolute values. Sums are float64 per row; the host
adds the H rows of each image, so the result is deterministic on every device.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def sum_roughness_rows(
    frames: wp.array(dtype=wp.float32),
    height: int,
    width: int,
    sums: wp.array(dtype=wp.float64),
):
    """Per row r of the stacked images (frames (R*W,), R = images * H): writes
    sums[3r] = sum |f[i, j+1] - f[i, j]|, sums[3r+1] = sum |f[i+1, j] - f[i, j]|
    (0 on an image's last row), sums[3r+2] = sum |f[i, j]|."""
    r = wp.tid()
    i = r % height
    row = r * width
    horizontal = wp.float64(0.0)
    vertical = wp.float64(0.0)
    absolute = wp.float64(0.0)
    has_below = i + 1 < height
    for j in range(width):
        v = frames[row + j]
        absolute += wp.float64(wp.abs(v))
        if j + 1 < width:
            horizontal += wp.float64(wp.abs(frames[row + j + 1] - v))
        if has_below:
            vertical += wp.float64(wp.abs(frames[row + width + j] - v))
    sums[3 * r] = horizontal
    sums[3 * r + 1] = vertical
    sums[3 * r + 2] = absolute
