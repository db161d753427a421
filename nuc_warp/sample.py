"""The sample shipped with the package: a real FLIR Lepton sequence (grass,
102 frames of 160x120, 14-bit counts; from TheCacophonyProject/python-cptv,
Apache-2.0) with a known synthetic gain/offset pattern added."""

from __future__ import annotations

import os

import numpy as np

from .io import ArrayReader
from .simulate import add_fixed_pattern

SAMPLE_PATH = os.path.join(os.path.dirname(__file__), "data", "lepton_grass_fpn.npz")
SAMPLE_BITS = 14
# the pattern added to the real counts (fractions of full scale for offsets)
SAMPLE_PATTERN = dict(gain_spread=0.005, offset_spread=0.001, column_spread=0.001, seed=2026)


def build_sample(lepton_counts: np.ndarray) -> dict:
    """The sample's arrays from the real Lepton counts (T, 120, 160) uint16."""
    counts, a, b = add_fixed_pattern(lepton_counts, SAMPLE_BITS, **SAMPLE_PATTERN)
    return {"frames": counts, "pattern_gain": a, "pattern_offset": b, "bits": np.int64(SAMPLE_BITS)}


def load_sample() -> dict:
    """The bundled sample: frames (T, H, W) uint16, pattern_gain and
    pattern_offset (H, W) float32 (offset in normalised units), bits."""
    with np.load(SAMPLE_PATH) as z:
        return {k: z[k] for k in z.files}


def sample_reader() -> ArrayReader:
    """A ``FrameReader`` over the bundled sample."""
    s = load_sample()
    return ArrayReader(s["frames"], name="lepton_grass_fpn", bits=int(s["bits"]), path=SAMPLE_PATH)
