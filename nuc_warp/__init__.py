"""nuc-warp: Warp kernels for scene-based nonuniformity correction of IR FPAs.

Detector model per pixel ``y = a*T + b + v``; the estimators (LMS, RLS, the
statistical block algorithm) correct ``x = g*y + o`` and expose the detector
parameters ``a = 1/g``, ``b = -o/g`` for the generalized Gauss-Markov model.
"""

import importlib.util as _importlib_util
import os as _os
import sys as _sys

__version__ = "0.1.0"


def _mount_source_kernels():
    # Installed, kernels/ is the subpackage nuc_warp.kernels. Run from a source
    # checkout (the repo root on sys.path), it sits beside nuc_warp/: mount it
    # under the same name so both layouts import alike.
    name = __name__ + ".kernels"
    if _importlib_util.find_spec(name) is not None:
        return
    folder = _os.path.join(_os.path.dirname(_os.path.dirname(_os.path.abspath(__file__))), "kernels")
    spec = _importlib_util.spec_from_file_location(name, _os.path.join(folder, "__init__.py"),
                                                   submodule_search_locations=[folder])
    module = _importlib_util.module_from_spec(spec)
    _sys.modules[name] = module
    spec.loader.exec_module(module)


_mount_source_kernels()

from .errors import InputError  # noqa: E402
from .io import open_sequence  # noqa: E402
from .lms import LMSEstimator  # noqa: E402
from .rls import RLSEstimator  # noqa: E402
from .statistical import StatisticalEstimator  # noqa: E402

__all__ = ["__version__", "InputError", "open_sequence", "LMSEstimator", "RLSEstimator", "StatisticalEstimator"]
