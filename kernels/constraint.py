"""The mean constraint of LMS/RLS: per image, mean(g) = 1 and mean(o) = 0.

The LMS and RLS updates drive x = g*y + o toward a low-pass version of itself,
and a flat image (g -> 0, o -> the local mean) satisfies that exactly: left
alone, both drift toward it and the corrected frames lose their contrast.
The constraint removes that direction: per image of the batch

    m = mean(g), c = mean(o):   g <- g + (1 - m),   o <- o - c.

Why a shift and not the rescaling g/m, (o - c)/m: both updates are linear in
(g, o) (RLS's P does not depend on them), so a rescaling commutes with them:
it only rescales the plain method's trajectory, holds mean(g) but not the
shape, and on RLS the contrast still ran away (x2454 after 20 000 frames,
bench/longrun.py). The shift is not homogeneous: applied every few frames
(estimator.CONSTRAINT_EVERY) it hands back the uniform gain lost since, a
small term (1 - m)*y, which the method then balances, so gain and contrast
stay put.

Arrays: gain, offset float32 (B*N,), image n at [n*N, (n+1)*N). Means are
float64 sums. Two variants, the same result to float32 rounding of the sums:

- CPU: ``constrain_mean_image``, one thread per image (Warp runs a CPU
  launch as a serial loop), two passes over the image.
- CUDA: ``sum_gain_offset_tiles`` then ``constrain_mean_tiles`` (also
  correct on the CPU, where a block is one thread: ``wp.block_dim()``), both
  on a (B, TILES) grid of BLOCK_DIM-thread blocks (``launch_tiled``): block j
  of image n owns pixels [j*span, (j+1)*span), span = ceil(N / TILES), its
  threads stride through them; pass 1 writes its float64 partial sums (a block
  reduction in a fixed order, so the result is deterministic), pass 2 sums the
  TILES partials of its image the same way and shifts its span. No atomics,
  no host round trip; both launches are captured in a chunk's CUDA graph.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

BLOCK_DIM = 256  # threads per block of the tile kernels (launch_tiled)
TILES = wp.constant(64)  # blocks per image of the CUDA kernels


# One image per call, plain C++ (Warp 1.19 does not vectorise the loops of its
# own CPU code; a Warp loop took 5 ms at 512x640, this one a fraction of it,
# bench/run.py --case constraint): four float64 lanes per sum, combined in a
# fixed order, then the shift, which clang auto-vectorises.
CONSTRAIN_MEAN_CPP = r"""
    float* __restrict g = gain.data + image * image_pixels;
    float* __restrict o = offset.data + image * image_pixels;
    double sg[4] = {0.0, 0.0, 0.0, 0.0}, so[4] = {0.0, 0.0, 0.0, 0.0};
    int p = 0;
    for (; p + 4 <= image_pixels; p += 4) {
        for (int k = 0; k < 4; ++k) {
            sg[k] += static_cast<double>(g[p + k]);
            so[k] += static_cast<double>(o[p + k]);
        }
    }
    for (; p < image_pixels; ++p) {
        sg[0] += static_cast<double>(g[p]);
        so[0] += static_cast<double>(o[p]);
    }
    const double count = static_cast<double>(image_pixels);
    const float dg = static_cast<float>(1.0 - ((sg[0] + sg[1]) + (sg[2] + sg[3])) / count);
    const float c = static_cast<float>(((so[0] + so[1]) + (so[2] + so[3])) / count);
    for (p = 0; p < image_pixels; ++p) {
        g[p] += dg;
        o[p] -= c;
    }
"""


@wp.func_native(CONSTRAIN_MEAN_CPP)
def constrain_mean_cpp(image_pixels: int, image: int, gain: wp.array(dtype=wp.float32),
                       offset: wp.array(dtype=wp.float32)): ...


@wp.kernel
def constrain_mean_image(
    image_pixels: int,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
):
    """One thread per image (launch B), for the CPU: g <- g + 1 - mean(g),
    o <- o - mean(o) in place."""
    constrain_mean_cpp(image_pixels, wp.tid(), gain, offset)


@wp.func
def tile_span(n: int, j: int, image_pixels: int):
    """Block j's share of image n in both passes: pixels [start, stop) of the
    image, span = ceil(N / TILES) each, stored from flat index ``base``."""
    span = (image_pixels + TILES - 1) // TILES
    return j * span, wp.min((j + 1) * span, image_pixels), n * image_pixels


@wp.kernel
def sum_gain_offset_tiles(
    image_pixels: int,
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
    partial_gain: wp.array(dtype=wp.float64),
    partial_offset: wp.array(dtype=wp.float64),
):
    """Pass 1, launch_tiled dim (B, TILES), block_dim BLOCK_DIM: partial
    sums (B*TILES,) of g and o over block j's span of image n."""
    n, j, lane = wp.tid()
    start, stop, base = tile_span(n, j, image_pixels)
    sum_g = wp.float64(0.0)
    sum_o = wp.float64(0.0)
    for p in range(start + lane, stop, wp.block_dim()):
        sum_g += wp.float64(gain[base + p])
        sum_o += wp.float64(offset[base + p])
    wp.tile_store(partial_gain, wp.tile_sum(wp.tile(sum_g)), offset=n * TILES + j)
    wp.tile_store(partial_offset, wp.tile_sum(wp.tile(sum_o)), offset=n * TILES + j)


@wp.kernel
def constrain_mean_tiles(
    image_pixels: int,
    partial_gain: wp.array(dtype=wp.float64),
    partial_offset: wp.array(dtype=wp.float64),
    gain: wp.array(dtype=wp.float32),
    offset: wp.array(dtype=wp.float32),
):
    """Pass 2, the grid of pass 1: the image's means from its TILES partial
    sums, then g <- g + 1 - mean(g), o <- o - mean(o) over block j's span, in place."""
    n, j, lane = wp.tid()
    sum_g = wp.tile_sum(wp.tile_load(partial_gain, shape=TILES, offset=n * TILES))[0]
    sum_o = wp.tile_sum(wp.tile_load(partial_offset, shape=TILES, offset=n * TILES))[0]
    count = wp.float64(image_pixels)
    dg = wp.float32(wp.float64(1.0) - sum_g / count)
    c = wp.float32(sum_o / count)
    start, stop, base = tile_span(n, j, image_pixels)
    for p in range(start + lane, stop, wp.block_dim()):
        gain[base + p] = gain[base + p] + dg
        offset[base + p] = offset[base + p] - c
