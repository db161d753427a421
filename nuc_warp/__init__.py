"""nuc-warp: Warp kernels for scene-based nonuniformity correction of IR FPAs.

Detector model per pixel ``y = a*T + b + v``; the estimators (LMS, RLS, the
statistical block algorithm) correct ``x = g*y + o`` and expose the detector
parameters ``a = 1/g``, ``b = -o/g`` for the generalized Gauss-Markov model.
"""

__version__ = "0.1.0"

from .errors import InputError
from .io import open_sequence
from .lms import LMSEstimator
from .rls import RLSEstimator
from .statistical import StatisticalEstimator

__all__ = ["__version__", "InputError", "open_sequence", "LMSEstimator", "RLSEstimator", "StatisticalEstimator"]
