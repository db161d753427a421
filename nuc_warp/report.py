"""``nuc-warp model``: run the estimators, fit the generalized Gauss-Markov
model to each one's parameter history, validate it, and write the Table 1
style report.

Pass 1 runs every method on the same chunks (one read of the data for all
methods), accumulating the correlations of X(k) = [a, b] on the device, the
roughness of every corrected frame, and the frames for the figure. The model
is fitted. Pass 2 re-runs the (deterministic) estimators and accumulates the a
priori prediction error of eq. 15 with the fitted array-level Phi:

    MSE = mean over blocks k >= 1, frames n of block k and pixels of
          (Y(n) - a^-_k T(n) - b^-_k)^2,   [a^-_k, b^-_k] = m + Phi (X^_{k-1} - m)

with X^_{k-1} the estimator's parameters at the end of block k-1, m the
centring mean (0 for the raw estimator), T(n) the corrected frame (or the true
scene when given). A block is ``sample_every`` frames for LMS/RLS and the
statistical method's block. Reported in normalised units^2 and divided by the
variance of Y over the same frames (``nmse``), for the generalized and the
diagonal Phi.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
import warp as wp

from . import __version__
from .correct import make_estimator, progress_bar, resolve_device
from .errors import InputError
from .estimator import to_device_frames
from .exr import write_exr
from .kernels import prediction as prediction_kernels
from .metrics import roughness
from .model import FLAGS, CorrelationAccumulator, fit_model

METHODS = ("lms", "rls", "statistical")


class _Prior:
    """Ping-pong prior parameters (generalized and diagonal) of one method."""

    def __init__(self, n, device, phi, diagonal, centre):
        self.buffers = [[wp.empty(n, dtype=wp.float32, device=device) for _ in range(4)] for _ in range(2)]
        self.phi = wp.mat22d(*np.asarray(phi, dtype=np.float64).ravel())
        self.diagonal = wp.vec2d(*np.asarray(diagonal, dtype=np.float64))
        self.centre = wp.vec2d(*np.nan_to_num(np.asarray(centre, dtype=np.float64)))
        self.current = None
        self.turn = 0

    def observer(self, sample_index, gain, offset):
        out = self.buffers[self.turn]
        wp.launch(prediction_kernels.predict_parameters, gain.shape[0],
                  inputs=[gain, offset, self.phi, self.diagonal, self.centre], outputs=out, device=gain.device)
        self.current, self.turn = out, 1 - self.turn


def run_model(reader, *, methods=METHODS, estimator: str = "centered", centre: str = "population", device=None,
              sample_every: int = 1, method_params: dict | None = None, scene=None, chunk_frames: int = 32,
              progress: bool = False) -> dict:
    """Fit and validate the model for each method on one sequence.

    Args:
        reader: a ``FrameReader``.
        methods: estimator names.
        estimator, centre: correlation estimator (``model`` module docstring).
        device: Warp device (default CUDA when present).
        sample_every: frames between parameter samples for LMS/RLS.
        method_params: {method: keyword parameters}.
        scene: optional true irradiance (T, H, W) in normalised units, used as
            T(n) in the prediction instead of the corrected frames.

    Returns:
        the report as a dict (see ``write_report``).
    """
    methods = list(methods)
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise InputError(f"methods must be among {', '.join(METHODS)}, got {','.join(methods) or 'none'}")
    if sample_every < 1:
        raise InputError(f"sample interval must be >= 1 frame, got {sample_every}")
    if scene is not None and np.shape(scene) != reader.shape:
        raise InputError(f"true scene shape {np.shape(scene)} differs from the sequence's {reader.shape}")
    device = resolve_device(device)
    method_params = {m: dict((method_params or {}).get(m, {})) for m in methods}
    num_frames, height, width = reader.shape
    reader.validate()

    def build(method):
        params = dict(method_params[method])
        if method != "statistical":
            params.setdefault("sample_every", sample_every)
        return make_estimator(method, 1, height, width, device, **params)

    estimators = {m: build(m) for m in methods}
    accumulators = {}
    for m, est in estimators.items():
        accumulators[m] = CorrelationAccumulator(est.num_pixels, device)
        est.observers.append(accumulators[m].observer)

    t0 = time.perf_counter()
    rough = {"raw": [], **{m: [] for m in methods}}
    figure = {}
    bar = progress_bar(2 * num_frames, progress, "model (fit + validate)")
    for start, host in reader.chunks(chunk_frames):
        frames = to_device_frames(host, device)
        rough["raw"].extend(roughness(frames, height, width))
        figure["raw"] = host[-1]
        for m, est in estimators.items():
            corrected = est.process(frames)
            rough[m].extend(roughness(corrected, height, width))
            figure[m] = corrected[corrected.shape[0] - height * width:].numpy().reshape(height, width)
        _tick(bar, host.shape[0])
    for est in estimators.values():
        est.finish()

    fits = {}
    for m in methods:
        if accumulators[m].count < 3:
            raise InputError(f"{m}: only {accumulators[m].count} parameter sample(s); the model needs 3 "
                             f"(use more frames, a smaller --sample-every or --block)")
        fits[m] = fit_model(accumulators[m], estimator, centre)

    # pass 2: a priori prediction error with the fitted array-level Phi
    priors, sums = {}, {}
    estimators = {m: build(m) for m in methods}
    for m, est in estimators.items():
        fa = fits[m]["array"]
        priors[m] = _Prior(est.num_pixels, device, fa["phi"], fa["diagonal"], fits[m]["centre"])
        est.observers.append(priors[m].observer)
        sums[m] = wp.zeros(4 * height, dtype=wp.float64, device=device)
    evaluated = {m: 0 for m in methods}
    n_pix = height * width
    for start, host in reader.chunks(chunk_frames):
        frames = to_device_frames(host, device)
        truth = None if scene is None else to_device_frames(scene[start:start + host.shape[0]], device)
        for t in range(host.shape[0]):
            view = frames[t * n_pix:(t + 1) * n_pix]
            for m, est in estimators.items():
                prior = priors[m].current  # the prior in force before this frame
                corrected = est.process(view)
                if prior is None:
                    continue
                irradiance = corrected if truth is None else truth[t * n_pix:(t + 1) * n_pix]
                wp.launch(prediction_kernels.sum_prediction_error_rows, height,
                          inputs=[view, irradiance, width, *prior], outputs=[sums[m]], device=device)
                evaluated[m] += 1
        _tick(bar, host.shape[0])
    if bar is not None:
        bar.close()

    report = {"version": __version__, "source": reader.path, "frames": num_frames, "height": height,
              "width": width, "device": str(device), "estimator": estimator,
              "centre": centre if estimator == "centered" else "none", "sample_every": sample_every,
              "irradiance": "truth" if scene is not None else "corrected frames", "full_scale": reader.full_scale,
              "seconds": time.perf_counter() - t0, "methods": {}}
    for m in methods:
        report["methods"][m] = _method_report(m, estimators[m], fits[m], sums[m], evaluated[m], n_pix,
                                              reader.full_scale, rough[m])
    report["roughness_raw"] = float(np.mean(rough["raw"]))
    report["_series"] = {k: np.asarray(v) for k, v in rough.items()}
    report["_figure"] = figure
    report["_fits"] = fits
    return report


def _method_report(method, est, fit, sums, evaluated, n_pix, full_scale, rough):
    fa, fp = fit["array"], fit["pixels"]
    s = sums.numpy().reshape(-1, 4).sum(axis=0)
    count = evaluated * n_pix
    mse = s[:2] / count if count else np.full(2, np.nan)
    var_y = s[3] / count - (s[2] / count) ** 2 if count else np.nan
    flags = fp["flags"]
    ev = fa["eigenvalues"]
    return {
        "parameters": est.parameters,
        "samples": fit["samples"],
        "phi": fa["phi"].tolist(),
        "eigenvalues": [[float(v.real), float(v.imag)] for v in ev],
        "spectral_radius": float(fa["spectral_radius"]),
        "stable": bool(fa["spectral_radius"] < 1.0),
        "det": float(fa["determinant"]),
        "abs_det": float(abs(fa["determinant"])),
        "g12": float(fa["g12"]),
        "noise_var": {"a": float(fa["noise_var"][0]), "b": float(fa["noise_var"][1])},
        "drive_mean": {"a": float(fa["drive_mean"][0]), "b": float(fa["drive_mean"][1])},
        "q": fa["q"].tolist(),
        "q_psd": not bool(fa["flags"] & FLAGS["q_not_psd"]),
        "centre": [None if np.isnan(v) else float(v) for v in fit["centre"]],
        "diagonal": {"alpha": float(fa["diagonal"][0]), "beta": float(fa["diagonal"][1])},
        "roughness": float(np.mean(rough)),
        "mse": {"generalized": float(mse[0]), "diagonal": float(mse[1])},
        "mse_counts2": {"generalized": float(mse[0] * full_scale**2), "diagonal": float(mse[1] * full_scale**2)},
        "nmse": {"generalized": float(mse[0] / var_y), "diagonal": float(mse[1] / var_y)},
        "predicted_frames": evaluated,
        "pixels": {"valid": fit["valid_pixels"], **{k: int(((flags & bit) != 0).sum()) for k, bit in FLAGS.items()},
                   "median_spectral_radius": float(np.median(fp["spectral_radius"]))},
    }


def report_targets(outdir: str, methods, overwrite: bool = False) -> list:
    """The paths ``write_report`` writes; existing ones are an error unless
    ``overwrite`` (check before running the model)."""
    names = ["report.json", "report.md", "figure_corrected.png", "roughness.png"] + [f"model_{m}.exr" for m in methods]
    targets = [os.path.join(outdir, n) for n in names]
    existing = [t for t in targets if os.path.exists(t)]
    if existing and not overwrite:
        raise InputError(f"{existing[0]} exists already: pass --overwrite to replace it")
    return targets


def write_report(report: dict, outdir: str, overwrite: bool = False) -> list:
    """Write report.json, report.md, model_<method>.exr maps and PNG figures.

    Returns the paths written.
    """
    targets = report_targets(outdir, report["methods"], overwrite)
    os.makedirs(outdir, exist_ok=True)
    public = {k: v for k, v in report.items() if not k.startswith("_")}
    _atomic_text(targets[0], json.dumps(public, indent=2) + "\n")
    _atomic_text(targets[1], markdown(public))
    h, w = report["height"], report["width"]
    for m, fit in report["_fits"].items():
        fp = fit["pixels"]
        phi = fp["phi"].reshape(h, w, 4)
        planes = np.concatenate([phi, fp["spectral_radius"].reshape(h, w, 1), fp["flags"].reshape(h, w, 1)], axis=-1)
        write_exr(os.path.join(outdir, f"model_{m}.exr"), planes.astype(np.float32), pixel_type="float",
                  channels=("phi11", "phi12", "phi21", "phi22", "spectral_radius", "flags"),
                  attributes={"nucwarp:method": m, "nucwarp:estimator": report["estimator"],
                              "nucwarp:version": __version__,
                              "nucwarp:flags": "1 R(0) singular, 2 Q not PSD, 4 unstable"})
    from .figures import roughness_plot, side_by_side

    side_by_side(targets[2], report["_figure"])
    roughness_plot(targets[3], report["_series"])
    return targets


def markdown(report: dict) -> str:
    """The report as Markdown, in the structure of the paper's Table 1."""
    est = report["estimator"] + ("" if report["estimator"] == "raw" else f" ({report['centre']} mean)")
    lines = ["# nuc-warp model report", "",
             f"Source `{os.path.basename(report['source'])}`: {report['frames']} frames of "
             f"{report['height']}x{report['width']}; correlations: {est}; device {report['device']}; "
             f"T(n) from the {report['irradiance']}.", "",
             "| model | Phi | eigenvalues | spectral radius | stable | \\|det Phi\\| | roughness | MSE | NMSE | "
             "MSE diagonal | NMSE diagonal |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for m, r in report["methods"].items():
        phi = r["phi"]
        ev = ", ".join(_complex(re, im) for re, im in r["eigenvalues"])
        lines.append(
            f"| {m} | [[{phi[0][0]:.4f}, {phi[0][1]:.4f}], [{phi[1][0]:.4f}, {phi[1][1]:.4f}]] | {ev} | "
            f"{r['spectral_radius']:.4f} | {'yes' if r['stable'] else 'no'} | {r['abs_det']:.4g} | "
            f"{r['roughness']:.4f} | {r['mse']['generalized']:.4g} | {r['nmse']['generalized']:.4f} | "
            f"{r['mse']['diagonal']:.4g} | {r['nmse']['diagonal']:.4f} |")
    lines += ["", "| model | samples | g12 | sigma2_wa | sigma2_wb | E[W] | Q PSD | diagonal (alpha, beta) | "
              "pixels valid / singular / Q not PSD / unstable |", "|---|---|---|---|---|---|---|---|---|"]
    for m, r in report["methods"].items():
        px = r["pixels"]
        lines.append(
            f"| {m} | {r['samples']} | {r['g12']:.4g} | {r['noise_var']['a']:.4g} | {r['noise_var']['b']:.4g} | "
            f"({r['drive_mean']['a']:.4g}, {r['drive_mean']['b']:.4g}) | {'yes' if r['q_psd'] else 'no'} | "
            f"({r['diagonal']['alpha']:.4f}, {r['diagonal']['beta']:.4f}) | "
            f"{px['valid']} / {px['singular']} / {px['q_not_psd']} / {px['unstable']} |")
    lines += ["", f"Raw roughness {report['roughness_raw']:.4f}. MSE in normalised units^2 (x full scale^2 = "
              f"{report['full_scale']:.0f}^2 for counts^2); NMSE = MSE / Var(Y). The paper's column "
              "\"|lambda_i(Phi^j)|\" is |det Phi| (the product of the eigenvalues), not a stability test: "
              "stable means spectral radius < 1.", ""]
    return "\n".join(lines)


def _complex(re, im):
    return f"{re:.4f}" if abs(im) < 1e-12 else f"{re:.4f}{'+' if im >= 0 else '-'}{abs(im):.4f}i"


def _atomic_text(path, text):
    tmp = f"{path}.{os.getpid()}.partial"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _tick(bar, n):
    if bar is not None:
        bar.update(n)
