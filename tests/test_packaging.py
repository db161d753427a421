"""The wheel ships the kernels as nuc_warp.kernels (not a top-level kernels)."""

import os
import subprocess
import sys
import zipfile

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.skipif(not os.path.exists(os.path.join(ROOT, "pyproject.toml")), reason="not a source checkout")
def test_wheel_contains_the_kernel_modules(tmp_path):
    result = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), ROOT],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    wheel, = [f for f in os.listdir(tmp_path) if f.endswith(".whl")]
    names = zipfile.ZipFile(tmp_path / wheel).namelist()
    for module in ("block_stats", "constraint", "correlation", "filters", "kalman", "lms", "mat22", "parameters",
                   "prediction", "rls", "roughness", "strips"):
        assert f"nuc_warp/kernels/{module}.py" in names
    assert "nuc_warp/data/lepton_grass_fpn.npz" in names
    assert not [n for n in names if n.startswith("kernels/")]


def test_installed_package_imports_the_kernels():
    import nuc_warp.kernels.lms as lms

    assert hasattr(lms, "update_lms_pixels") and lms.__name__ == "nuc_warp.kernels.lms"


def test_a_subprocess_runs_this_checkout(tmp_path):
    """The CLI tests run `python -m nuc_warp` in a subprocess: it must import
    the code beside these tests (an editable install), not another copy."""
    code = "import nuc_warp, nuc_warp.kernels.lms as k; print(nuc_warp.__file__); print(k.__file__)"
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    package, kernel = (os.path.realpath(p) for p in result.stdout.split())
    assert package == os.path.realpath(os.path.join(ROOT, "nuc_warp", "__init__.py"))
    assert kernel == os.path.realpath(os.path.join(ROOT, "kernels", "lms.py"))
