"""The command line through a subprocess."""

import os
import subprocess
import sys

import numpy as np
import pytest


def run_cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "nuc_warp", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_quick_start_corrects_the_bundled_sample(tmp_path):
    result = run_cli("correct", "-o", "out", "--device", "cpu", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    files = os.listdir(tmp_path / "out")
    assert len([f for f in files if f.startswith("frame_")]) == 102 and "parameters.exr" in files
    assert "102 frames in, 102 written" in result.stdout
    raw, corrected = (float(v) for v in result.stdout.split("raw ")[1].splitlines()[0].split(" corrected "))
    assert corrected < 0.5 * raw  # measured: 0.0186 -> 0.0047


@pytest.mark.parametrize("args,message", [
    (["correct", "missing.npy", "-o", "o"], "no such file"),
    (["correct", "bad.raw", "--shape", "7", "7", "-o", "o"], "whole frames"),
    (["correct", "in.npy", "--lr", "-1", "-o", "o"], "step must be"),
    (["correct", "in.npy", "--lr", "1.9", "-o", "o"], "LMS step must be in (0, 0.75) for the 3x3 box window"),
    (["correct", "in.npy", "--lr", "0.6", "--neighbourhood", "cross", "-o", "o"], "LMS step must be in (0, 0.5)"),
    (["correct", "in.npy", "--gate", "-1", "-o", "o"], "gate must be >= 0"),
    (["correct", "in.npy", "--adaptive", "--adaptive-scale", "0", "-o", "o"], "--adaptive-scale must be a positive"),
    (["correct", "in.npy", "--method", "ekf", "-o", "o"], "invalid choice"),
    (["correct", "in.npy", "--window", "x", "-o", "o"], "invalid int"),
    (["correct", "in.avi", "-o", "o"], "unknown format"),
    (["correct", "in.npy", "--method", "statistical", "--tmin", "0.5", "-o", "o"], "both --tmin and --tmax"),
    (["correct", "in.npy", "--method", "rls", "--forgetting", "2", "-o", "o"], "forgetting factor"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, args, message):
    np.save(tmp_path / "in.npy", np.zeros((2, 8, 8), np.uint16))
    (tmp_path / "bad.raw").write_bytes(b"\0" * 101)
    (tmp_path / "in.avi").write_bytes(b"RIFF")
    result = run_cli(*args, cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("nuc-warp: error:") and message in lines[0], result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "o").exists()


def test_simulate_then_correct(tmp_path):
    result = run_cli("simulate", "sim.npy", "--frames", "20", "--shape", "24", "32", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    truth = np.load(tmp_path / "sim_truth.npz")
    assert np.load(tmp_path / "sim.npy").shape == truth["scene"].shape == (20, 24, 32)
    for method, extra in (("lms", []), ("rls", ["--forgetting", "0.99", "--filter", "gaussian"]),
                          ("statistical", ["--block", "8", "--noncausal", "--noise-var-from", "sim.npy"])):
        result = run_cli("correct", "sim.npy", "--bits", "14", "-o", method, "--quiet", "--device", "cpu",
                         "--method", method, *extra, cwd=tmp_path)
        assert result.returncode == 0, result.stderr
        assert len(os.listdir(tmp_path / method)) == 22 and f"{method} on cpu" in result.stdout  # + run.json


def test_cold_start_says_once_that_it_compiles(tmp_path):
    """A kernel cache without one of the run's modules (a fresh cache, but for
    the compile time of the others): the first run says it compiles before
    the progress bar starts; the second finds everything cached."""
    import shutil

    import warp as wp

    from nuc_warp.correct import COMPILE_NOTICE

    cache = tmp_path / "cache"
    target = cache / os.path.basename(wp.config.kernel_cache_dir)  # WARP_CACHE_PATH/<warp version>
    shutil.copytree(wp.config.kernel_cache_dir, target, ignore=shutil.ignore_patterns("*kernels.roughness*"))
    np.save(tmp_path / "in.npy", np.random.default_rng(0).integers(0, 4000, (4, 8, 12)).astype(np.uint16))
    env = {**os.environ, "WARP_CACHE_PATH": str(cache)}
    for run, expected in ((1, 1), (2, 0)):
        result = subprocess.run([sys.executable, "-m", "nuc_warp", "correct", "in.npy", "--bits", "12", "-o",
                                 f"o{run}", "--device", "cpu"], cwd=tmp_path, env=env, capture_output=True,
                                text=True, timeout=300)
        assert result.returncode == 0, result.stderr
        assert result.stderr.count(COMPILE_NOTICE) == expected, result.stderr
        if expected:  # before the bar's first line
            assert result.stderr.index(COMPILE_NOTICE) < result.stderr.index("frame/s")
    assert any("roughness" in name for name in os.listdir(target))  # compiled into the new cache


def test_negative_numbers_in_scientific_notation_are_values():
    # argparse alone takes -5e-5 for an option: "--q: expected 3 arguments"
    from nuc_warp.cli import build_parser

    args = build_parser().parse_args(["correct", "x.npy", "--method", "kalman", "--q", "1e-4", "-5e-5", "1e-4",
                                      "--mean", "1", "-1E-3", "--phi", "0.9", "-.1", "0", "-0.8e0",
                                      "--noise-var", "-1e-4"])
    assert args.q == [1e-4, -5e-5, 1e-4] and args.mean == [1.0, -1e-3] and args.phi == [0.9, -0.1, 0.0, -0.8]
    assert args.noise_var == -1e-4


def test_an_option_at_its_default_value_that_the_method_does_not_read_is_refused(tmp_path, capsys):
    # given on the command line counts, whatever the value: --kalman-model generalized is the default
    from nuc_warp.cli import main

    np.save(tmp_path / "s.npy", np.random.default_rng(0).integers(0, 2**14, (8, 6, 8)).astype(np.uint16))
    seq = str(tmp_path / "s.npy")
    for argv, message in ((["correct", seq, "--method", "statistical", "--kalman-model", "generalized"],
                           "--kalman-model applies to --method kalman only"),
                          (["correct", seq, "--method", "statistical", "--model-from", "self"],
                           "--model-from applies to --method kalman only"),
                          (["model", seq, "--methods", "kalman", "--smoothing", "0.3"],
                           "--smoothing applies to the statistical method only, which --methods kalman"),
                          (["model", seq, "--methods", "statistical", "--kalman-model", "diagonal"],
                           "--kalman-model applies to the kalman method only"),
                          (["model", seq, "--methods", "kalman,kalman"], "--methods lists kalman more than once")):
        assert main([*argv, "-o", str(tmp_path / "out"), "--quiet", "--device", "cpu"]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
