"""The thread layout shared by the vector-load ("strips") CUDA kernels.

Warp's own vector types are 4-byte aligned, so its array loads compile to
32-bit accesses. The CUDA paths of kernels/lms.py, rls.py and block_stats.py
are C++ snippets (``wp.func_native``) that move 4 pixels per 16-byte load or
store. This module holds the C++ they share; it is plain C++, so the kernels
run (and are tested) on the CPU backend as well.
"""

# F4: 4 floats, 16-byte aligned; ld(p): the 4 floats at p (p 16-byte aligned).
VECTOR_CPP = r"""
    struct alignas(16) F4 { float v[4]; };
    auto ld = [](const float* p) { return *reinterpret_cast<const F4*>(p); };
"""

# One thread per strip of 4 columns x K rows of a B x H x W batch, threads
# ordered column quad fastest (a warp covers consecutive quads of a row),
# then strip, then image. Needs the arguments width, height, rows_per_thread
# and thread; defines W, H, K, quads, c (the quad), i0 .. i1 (the strip's rows),
# img (the image's first value) and j0 (the strip's first column).
STRIP_LAYOUT_CPP = VECTOR_CPP + r"""
    const int W = width, H = height, K = rows_per_thread;
    const int quads = W >> 2;
    const int strips = (H + K - 1) / K;
    const int c = (int)(thread % quads);
    const long rest = thread / quads;
    const int i0 = (int)(rest % strips) * K;
    const int i1 = i0 + K < H ? i0 + K : H;
    const long img = (rest / strips) * (long)H * W;
    const int j0 = 4 * c;
"""
