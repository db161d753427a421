"""Warp kernels of nuc-warp, one algorithm per module.

Installed as ``nuc_warp.kernels``. Every kernel indexes flat 1D arrays: on
CPU, Warp runs a launch as a serial loop and specialises flat 1D kernels with
contiguous arrays (several times faster than 2D ``tid()`` there), while on
CUDA flat indexing gives coalesced accesses. Images of a batch are stored
back to back: pixel ``p`` of image ``n`` of an (B, H, W) batch is element
``n * H * W + p``; a chunk of frames is stored frame after frame.
"""
