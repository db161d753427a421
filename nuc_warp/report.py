"""The ``nuc-warp model`` report: report.json, report.md (the paper's Table 1
structure), model_<method>.exr maps and the PNG figures, from the dict that
``nuc_warp.model.run_model`` returns.
"""

from __future__ import annotations

import json
import os

import numpy as np

from . import __version__
from .errors import InputError
from .exr import write_exr
from .model import FLAGS, PREDICTORS

IRRADIANCE = {"truth": "the true scene (--truth)",
              "own block estimate": "each block's own estimate, T(n) = (Y(n) - b^_k)/a^_k, which does not "
                                    "contain the prior"}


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
    public["units"] = units_text(public)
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
             f"T(n) in the prediction from {IRRADIANCE.get(report['irradiance'], report['irradiance'])}.", "",
             "| model | Phi | eigenvalues | spectral radius | stable | \\|det Phi\\| | roughness | "
             "NMSE generalized | NMSE diagonal | NMSE identity |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for m, r in report["methods"].items():
        phi = r["phi"]
        ev = ", ".join(_complex(re, im) for re, im in r["eigenvalues"])
        nmse = " | ".join(f"{r['nmse'][k]:.4g}" for k in PREDICTORS)
        lines.append(
            f"| {m} | [[{phi[0][0]:.4f}, {phi[0][1]:.4f}], [{phi[1][0]:.4f}, {phi[1][1]:.4f}]] | {ev} | "
            f"{r['spectral_radius']:.4f} | {'yes' if r['stable'] else 'no'} | {r['abs_det']:.4g} | "
            f"{r['roughness']:.4f} | {nmse} |")
    lines += ["", "| model | estimator | samples | MSE generalized | MSE diagonal | MSE identity | g12 | sigma2_wa | "
              "sigma2_wb | E[W] | Q PSD | diagonal (alpha, beta) | noise/signal (a, b) | "
              "pixels valid / singular / Q not PSD / unstable |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m, r in report["methods"].items():
        px = r["pixels"]
        mse = " | ".join(f"{r['mse'][k]:.4g}" for k in PREDICTORS)
        ratio = "n/a" if r["noise_ratio"] is None else f"{r['noise_ratio']['a']:.3g}, {r['noise_ratio']['b']:.3g}"
        lines.append(
            f"| {m} | {r['estimator']} | {r['samples']} | {mse} | {r['g12']:.4g} | {r['noise_var']['a']:.4g} | "
            f"{r['noise_var']['b']:.4g} | ({r['drive_mean']['a']:.4g}, {r['drive_mean']['b']:.4g}) | "
            f"{'yes' if r['q_psd'] else 'no'} | ({r['diagonal']['alpha']:.4f}, {r['diagonal']['beta']:.4f}) | "
            f"{ratio} | {px['valid']} / {px['singular']} / {px['q_not_psd']} / {px['unstable']} |")
    lines.append("")
    for m, r in report["methods"].items():
        if r["warning"]:
            lines.append(f"**Warning ({m}):** {r['warning']}.")
        if r["noise_note"]:
            lines.append(f"{m}: {r['noise_note']}.")
    lines += ["", units_text(report), "",
              f"Raw roughness {report['roughness_raw']:.4f}. MSE in normalised units^2 (x full scale^2 = "
              f"{report['full_scale']:.0f}^2 for counts^2); NMSE = MSE / Var(Y); identity is persistence "
              "(Phi = I). The paper's column \"|lambda_i(Phi^j)|\" is |det Phi| (the product of the eigenvalues), "
              "not a stability test: stable means spectral radius < 1.", ""]
    return "\n".join(lines)


def units_text(report: dict) -> str:
    """Which irradiance range and full scale define a and b."""
    source = report.get("full_scale_source") or "given"
    parts = [f"Units: Y and T are normalised, counts / {report['full_scale']:g} (full scale, {source})."]
    for m, r in report["methods"].items():
        if r.get("irradiance_range"):
            lo, hi = r["irradiance_range"]
            given = r.get("irradiance_range_source", "given" if r["parameters"].get("t_min") is not None
                          else "estimated") == "given"
            parts.append(f"{m}: a and b are defined for T uniform in [{lo:.4g}, {hi:.4g}] "
                         f"({'given' if given else 'estimated from the first block, assuming the array-average detector is a = 1, b = 0'}).")
        elif m in ("lms", "rls"):
            parts.append(f"{m}: a = 1/g and b = -o/g of the correction, so T is the corrected frame's scale "
                         f"(normalised units).")
    parts.append("Phi's off-diagonal entries, g12, sigma2_wa (units^2 of a, i.e. dimensionless), sigma2_wb "
                 "(normalised units^2) and E[W] depend on this range and full scale: another choice maps X to "
                 "M X + v and Phi to M Phi M^-1 (same eigenvalues).")
    return " ".join(parts)


def _complex(re, im):
    return f"{re:.4f}" if abs(im) < 1e-12 else f"{re:.4f}{'+' if im >= 0 else '-'}{abs(im):.4f}i"


def _atomic_text(path, text):
    tmp = f"{path}.{os.getpid()}.partial"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)

