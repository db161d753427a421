"""Shared fixtures: every kernel test runs on every available Warp device."""

import os
import subprocess
import sys

import numpy as np
import pytest
import warp as wp

wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING
wp.init()

from nuc_warp.kernels import (block_stats, constraint, correlation, filters, kalman, lms, mat22, parameters,  # noqa: E402,E501
                              prediction, rls, roughness)

DEVICES = ["cpu"] + [f"cuda:{i}" for i in range(wp.get_cuda_device_count())]
KERNEL_MODULES = [block_stats, constraint, correlation, filters, kalman, lms, mat22, parameters, prediction, rls,
                  roughness]
SHARED_DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")


@pytest.fixture(scope="session", autouse=True)
def warm_kernel_cache():
    """Compile (or load from the cache) every kernel module once per device."""
    for device in DEVICES:
        for module in KERNEL_MODULES:
            wp.load_module(module, device=device)


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def dead_pid():
    """The pid of a process that has ended (it ran and was waited for), for
    files named after a writer that is no longer running."""
    proc = subprocess.Popen([sys.executable, "-c", ""])
    proc.wait()
    with pytest.raises(ProcessLookupError):  # not taken again yet
        os.kill(proc.pid, 0)
    return proc.pid


def shared_data(name):
    """Path of a file in shared/data, or skip when the checkout has none."""
    path = os.path.join(SHARED_DATA, name)
    if not os.path.exists(path):
        pytest.skip(f"shared data {name} not present")
    return path
