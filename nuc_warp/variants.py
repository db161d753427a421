"""Kernel variants: one validated table per estimator.

Each estimator computes its step with one of several kernels (kernels/lms.py,
kernels/rls.py, kernels/block_stats.py), every one held to the same NumPy
reference on every device (tests/). The estimator's table names them, says
what each one computes (devices, window radius, 16-byte vector loads, gate)
and picks, by one rule, both the default variant and the one that runs a step
the chosen variant cannot serve, so that no name or combination silently runs
a kernel that computes something else.

The rule (``VariantTable``):

- choosing a variant (``check``: the ``kernel`` attribute of an estimator)
  accepts only a name of the table, on a device it runs on, for a window it
  computes; anything else raises InputError;
- the default (``default``) is the first variant of the table marked as a
  default on the device that serves the estimator (radius, rows of a
  multiple of 4 for vector loads, gate);
- a step (``for_step``) runs the chosen variant, or when it cannot serve that
  step (rows not a multiple of 4, a buffer not 16-byte aligned, a gate) its
  ``fallback``, and so on down the chain.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from .errors import InputError


@dataclass(frozen=True)
class Variant:
    """One kernel variant of an estimator's step.

    Attributes:
        name: the estimator's ``kernel`` value that selects it.
        launch: ``launch(estimator, frames, frame_offset, corrected, ...)``
            launches its kernel(s) for one step (the arguments after
            ``corrected`` are the estimator's own).
        devices: device kinds it runs on (``cpu``, ``cuda``).
        default_on: device kinds where it is a candidate for the default.
        max_radius: the largest window radius it computes (None: any).
        quads: 16-byte loads of 4 values (kernels/strips.py): it serves a step
            only when the rows it walks are a multiple of 4 values, the frame
            offset a multiple of 4 and every buffer 16-byte aligned.
        gate: it computes the gated step (LMS, ``gate`` > 0).
        fallback: the variant that runs a step this one cannot serve.
    """

    name: str
    launch: Callable
    devices: tuple = ("cpu", "cuda")
    default_on: tuple = ()
    max_radius: int | None = None
    quads: bool = False
    gate: bool = False
    fallback: str | None = None

    def computes(self, radius: int) -> bool:
        return self.max_radius is None or radius <= self.max_radius


def strips_fit(width: int, frame_offset: int, *arrays) -> bool:
    """Whether the 16-byte vector-load kernels (kernels/strips.py) may run:
    rows of ``width`` values (W, or B*H*W for per-pixel kernels) a multiple of
    4, ``frame_offset`` a multiple of 4 and every array's data 16-byte aligned."""
    return width % 4 == 0 and frame_offset % 4 == 0 and all(a.ptr % 16 == 0 for a in arrays)


class VariantTable:
    """The kernel variants of one estimator, in order of preference.

    Args:
        method: the method's name, for error messages (``LMS``).
        variants: ``Variant`` entries; each fallback names an entry that
            computes at least the same windows on the same devices and
            serves more steps (no vector loads, or a gate).
    """

    def __init__(self, method: str, variants: list):
        self.method = method
        self.variants = {v.name: v for v in variants}
        for v in variants:  # a fallback computes every window of its variant on the same devices
            f = self.variants[v.fallback] if v.fallback else None
            assert f is not None or not v.quads, f"{v.name}: a variant with vector loads needs a fallback"
            assert f is None or (set(v.devices) <= set(f.devices) and
                                 (f.max_radius is None or v.max_radius is not None and v.max_radius <= f.max_radius))

    @property
    def names(self) -> tuple:
        return tuple(self.variants)

    def __getitem__(self, name: str) -> Variant:
        return self.variants[name]

    def check(self, name: str, device, radius: int = 0) -> str:
        """``name`` when it is a variant of the table that runs on ``device``
        for windows of ``radius``; else InputError saying what it accepts."""
        v = self.variants.get(name)
        if v is None:
            raise InputError(f"unknown {self.method} kernel '{name}': expected one of {', '.join(self.names)}")
        if device.is_cpu and "cpu" not in v.devices or device.is_cuda and "cuda" not in v.devices:
            raise InputError(f"{self.method} kernel '{name}' runs on {', '.join(v.devices)} only, not on {device}")
        if not v.computes(radius):
            raise InputError(f"{self.method} kernel '{name}' serves windows up to {2 * v.max_radius + 1}x"
                             f"{2 * v.max_radius + 1}, got {2 * radius + 1}x{2 * radius + 1}")
        return name

    def default(self, device, radius: int, row: int, gate: bool = False) -> str:
        """The first default candidate on ``device`` that computes windows of
        ``radius`` on rows of ``row`` values (vector loads: a multiple of 4)
        and, with ``gate``, the gated step."""
        kind = "cpu" if device.is_cpu else "cuda"
        for v in self.variants.values():
            if kind in v.default_on and v.computes(radius) and (row % 4 == 0 or not v.quads) and (v.gate or not gate):
                return v.name
        raise AssertionError(f"no {self.method} kernel for {device}, radius {radius}, rows of {row}")

    def for_step(self, name: str, row: int, frame_offset: int, arrays, gate: bool = False) -> Variant:
        """The variant that runs one step: ``name``, or down its fallbacks the
        first that serves rows of ``row`` values at ``frame_offset`` in
        ``arrays`` (wp.array; vector loads need them 16-byte aligned) and,
        with ``gate``, the gated step."""
        v = self.variants[name]
        while (v.quads and not strips_fit(row, frame_offset, *arrays)) or (gate and not v.gate):
            v = self.variants[v.fallback]
        return v
