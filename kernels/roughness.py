"""Roughness (eq. 14) partial sums, one thread per image row.

rho(f) = (||h * f||_1 + ||h^T * f||_1) / ||f||_1 with h = [1, -1]: the sums of
absolute horizontal and vertical first differences (valid part only, no
padding) over the sum of absolute values. Sums are float64 per row; the host
adds the H rows of each image, so the result is deterministic on every device.

Each row also gets the count of its NaN/Inf values, at no cost per pixel: a
row's sum of |f| is finite unless one of its values is not (or, on the CPU's
float32 lanes, unless huge finite values overflow it), and only such a row is
scanned again to count them. The driver stops a run on any (pipeline.py).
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
    sums[4r] = sum |f[i, j+1] - f[i, j]|, sums[4r+1] = sum |f[i+1, j] - f[i, j]|
    (0 on an image's last row), sums[4r+2] = sum |f[i, j]|, sums[4r+3] = the
    number of NaN/Inf f[i, j]."""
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
    nonfinite = wp.float64(0.0)
    if not wp.isfinite(absolute):  # rare: count the row's NaN/Inf values
        for j in range(width):
            if not wp.isfinite(frames[row + j]):
                nonfinite += wp.float64(1.0)
    sums[4 * r] = horizontal
    sums[4 * r + 1] = vertical
    sums[4 * r + 2] = absolute
    sums[4 * r + 3] = nonfinite


# The CPU path: the same sums as C++ loops that clang vectorises (Warp 1.19
# does not vectorise its own CPU loops; see kernels/lms.py).
ROUGHNESS_ROW_CPP = r"""
    // 16 independent float32 lanes within the row (a vectorisable reduction
    // without reassociating additions, so no fast-math), float64 across lanes
    // and rows: a row of W values sums W/16 terms per lane in float32
    const int W = width;
    const float* __restrict f = frames.data + (long)r * W;
    const bool has_below = r % height + 1 < height;
    const float* __restrict below = has_below ? f + W : f;
    float h[16], v[16], a[16];
    for (int k = 0; k < 16; ++k) { h[k] = 0.0f; v[k] = 0.0f; a[k] = 0.0f; }
    int j = 0;
    for (; j + 16 < W; j += 16) {
        for (int k = 0; k < 16; ++k) {
            const float x = f[j + k], dh = f[j + k + 1] - x, dv = below[j + k] - x;
            h[k] += dh < 0.0f ? -dh : dh;
            v[k] += dv < 0.0f ? -dv : dv;
            a[k] += x < 0.0f ? -x : x;
        }
    }
    double hs = 0.0, vs = 0.0, as = 0.0;
    for (int k = 0; k < 16; ++k) { hs += h[k]; vs += v[k]; as += a[k]; }
    for (; j < W; ++j) {
        const float x = f[j], dv = below[j] - x;
        if (j + 1 < W) { const float dh = f[j + 1] - x; hs += dh < 0.0f ? -dh : dh; }
        vs += dv < 0.0f ? -dv : dv;
        as += x < 0.0f ? -x : x;
    }
    // x - x is 0 for finite x, NaN for NaN/Inf (no fast-math on the CPU)
    double nonfinite = 0.0;
    if (as - as != 0.0) {  // rare: count the row's NaN/Inf values
        for (int k = 0; k < W; ++k) nonfinite += f[k] - f[k] != 0.0f ? 1.0 : 0.0;
    }
    sums.data[4 * (long)r] = hs;
    sums.data[4 * (long)r + 1] = vs;
    sums.data[4 * (long)r + 2] = as;
    sums.data[4 * (long)r + 3] = nonfinite;
"""


@wp.func_native(ROUGHNESS_ROW_CPP)
def roughness_row_cpp(
    frames: wp.array(dtype=wp.float32), height: int, width: int, r: int, sums: wp.array(dtype=wp.float64)
): ...


@wp.kernel
def sum_roughness_rows_cpu(
    frames: wp.array(dtype=wp.float32),
    height: int,
    width: int,
    sums: wp.array(dtype=wp.float64),
):
    """``sum_roughness_rows`` for the CPU; launch over the rows."""
    r = wp.tid()
    roughness_row_cpp(frames, height, width, r, sums)
