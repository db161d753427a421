"""Command line: ``nuc-warp correct``, ``model`` and ``simulate``.

Every failure prints one line to stderr, ``nuc-warp: error: ...``:

* exit 2: user and environment errors (missing or bad input, bad option,
  outputs in the way, an output folder that cannot be written, a full disk,
  a device that is not present, out of memory);
* exit 1: an internal error (a bug): one line, and the traceback with
  ``--debug``;
* exit 130 on SIGINT (Ctrl-C), 143 on SIGTERM: queued writes are cancelled,
  running ones finish, and every file on disk is complete.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import signal
import sys

import numpy as np

from . import __version__
from .errors import InputError


class _Parser(argparse.ArgumentParser):
    # a negative number is a value, not an option, in scientific notation too (--q 1e-4 -5e-5 1e-4):
    # argparse's own pattern knows -5 and -0.5 only
    NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = self.NEGATIVE_NUMBER

    def error(self, message):
        raise InputError(message)


class Terminated(BaseException):
    """SIGTERM, raised in the main thread like KeyboardInterrupt for SIGINT."""


def _on_sigterm(signum, frame):
    raise Terminated()


def _add_common_options(p):
    p.add_argument("--debug", action="store_true", help="show the traceback of an internal error")


def _add_input_options(p):
    p.add_argument("--shape", nargs=2, type=int, metavar=("H", "W"), help="raw input: frame height and width")
    p.add_argument("--dtype", help="raw input: u1, u2, u4 or f4; prefix '>' for big-endian (default u2)")
    p.add_argument("--header-bytes", type=int, default=0, help="raw input: bytes of file header to skip")
    p.add_argument("--frame-header-bytes", type=int, default=0, help="raw input: bytes of header before each frame")
    p.add_argument("--bits", type=int, help="significant bits of integer counts (default: the dtype's width)")
    p.add_argument("--full-scale", type=float, help="counts per normalised unit (overrides --bits)")


def _open_input(args, path, full_scale=None):
    """open_sequence with the input options of ``_add_input_options``
    (``full_scale`` overrides ``--full-scale``)."""
    from .io import open_sequence

    return open_sequence(path, shape=args.shape, dtype=args.dtype, header_bytes=args.header_bytes,
                         frame_header_bytes=args.frame_header_bytes, bits=args.bits,
                         full_scale=full_scale or args.full_scale)


def _add_estimator_options(p, block_default: int):
    """The estimators' options, one group for ``correct`` and ``model``."""
    p.add_argument("--window", type=int, help="LMS window (default 3) or RLS low-pass filter size (default 5), odd")
    p.add_argument("--constraint", choices=["mean", "none"],
                   help="LMS/RLS: keep the mean gain at 1 and the mean offset at 0 per image (default: mean for "
                        "LMS, none for RLS, whose --prior holds it; none with LMS, or with RLS --prior 0: the plain "
                        "method, which drifts toward a flat image on long runs)")
    lms = p.add_argument_group("LMS")
    lms.add_argument("--lr", type=float, default=0.05,
                     help="step eta for normalised frames: in (0, 0.75) for the 3x3 box, (0, 0.5) for other "
                          "windows, the stable range (default 0.05)")
    lms.add_argument("--neighbourhood", choices=["box", "cross"], default="box",
                     help="window: k x k box, or cross (k=3: 4 neighbours)")
    lms.add_argument("--adaptive", action="store_true",
                     help="adaptive step eta/(1 + s2/S^2), s2 the raw frame's local variance: less ghosting "
                          "behind moving edges")
    lms.add_argument("--adaptive-scale", type=float, metavar="S",
                     help="--adaptive: the local standard deviation, in input counts, that halves the step "
                          "(default: the first frame's median local deviation)")
    lms.add_argument("--gate", type=float, default=0.0, metavar="T",
                     help="gated LMS: update a pixel only when its value changed by more than T input counts "
                          "since its last update, so a static scene is not burned in (default 0: off)")
    rls = p.add_argument_group("RLS")
    rls.add_argument("--forgetting", type=float, default=0.995, help="forgetting factor lambda (default 0.995)")
    rls.add_argument("--delta", type=float, default=1.0, help="P0 = delta*I (default 1)")
    rls.add_argument("--prior", type=float, default=4.0, metavar="MU",
                     help="weight mu of the prior g = 1, o = 0 that the stabilised forgetting relaxes to, which "
                          "holds the quality over long runs (default 4; 0: the plain RLS)")
    rls.add_argument("--filter", choices=["box", "gaussian"], default="box", help="low-pass filter (default box)")
    rls.add_argument("--sigma", type=float, help="Gaussian filter std, pixels (default window/6)")
    st = p.add_argument_group("statistical")
    st.add_argument("--block", type=int, default=block_default, help=f"frames per block L (default {block_default})")
    st.add_argument("--tmin", type=float, help="irradiance minimum, normalised units (default: estimated)")
    st.add_argument("--tmax", type=float, help="irradiance maximum, normalised units (default: estimated)")
    st.add_argument("--noise-var", type=float, default=0.0, help="read-noise variance, normalised units^2 (0)")
    st.add_argument("--noise-var-from", metavar="FLATFIELD",
                    help="estimate the read-noise variance from a flat-field sequence (same input options)")
    st.add_argument("--smoothing", type=float, default=0.0, help="blend with the previous block, in [0, 1) (0)")
    st.add_argument("--noncausal", action="store_true",
                    help="correct each block with its own estimate (reads the input twice)")


def _add_kalman_options(p):
    """The Kalman filter's model options, for ``correct`` and ``model``."""
    kf = p.add_argument_group("kalman (also reads the statistical options but --smoothing)")
    kf.add_argument("--model-from", default="self", metavar="self|adaptive|REPORT.json",
                    help="self (default): a first pass of the statistical estimator fits the model (eiv); adaptive: "
                         "one pass, the filter refits it every --adapt-every blocks; or the report.json of "
                         "nuc-warp model")
    kf.add_argument("--adapt-every", type=int, metavar="N",
                    help="with --model-from adaptive: blocks between two refits of the model (default 8)")
    kf.add_argument("--model-method", help="with --model-from REPORT.json: whose fit [statistical]")
    kf.add_argument("--kalman-model", choices=["generalized", "diagonal"], default="generalized",
                    help="the fitted model: full Phi, or Phi = diag(alpha, beta) (default generalized)")
    kf.add_argument("--kalman-correction", choices=["predicted", "filtered"],
                    help="causal: correct block k+1 with the prediction m + Phi (X^_k - m) [predicted, the default], "
                         "or with block k's filtered X^_k; --noncausal: filtered (each block's own)")
    kf.add_argument("--phi", nargs=4, type=float, metavar=("A", "R", "D", "B"),
                    help="the model directly: Phi = [[A, R], [D, B]] per block (with --q and --mean)")
    kf.add_argument("--q", nargs=3, type=float, metavar=("QAA", "QAB", "QBB"), help="driving covariance Q")
    kf.add_argument("--mean", nargs=2, type=float, metavar=("MA", "MB"), help="mean of (a, b), normalised units")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="nuc-warp", description="Scene-based nonuniformity correction of IR sequences with Warp.")
    parser.add_argument("--version", action="version", version=f"nuc-warp {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    c = sub.add_parser("correct", help="correct raw sequences and write EXR frames",
                       description="Correct raw IR sequences; with no INPUT, the bundled Lepton sample.")
    c.add_argument("inputs", nargs="*", metavar="INPUT",
                   help=".npy, raw, multi-page TIFF, image glob/printf pattern or directory; sequences of the "
                        "same shape run as one batch")
    c.add_argument("-o", "--output", default="nuc_warp_out", help="output folder (default: nuc_warp_out)")
    c.add_argument("--method", default="lms", choices=["lms", "rls", "statistical", "kalman"],
                   help="estimator (default: lms)")
    c.add_argument("--device", help="cpu or cuda:N (default: cuda:0 when present, else cpu)")
    _add_estimator_options(c, block_default=64)
    _add_kalman_options(c)
    c.add_argument("--chunk", type=int, default=32, help="frames per chunk (default 32)")
    pixels = c.add_mutually_exclusive_group()
    pixels.add_argument("--float", dest="pixel_type", action="store_const", const="float", default=None,
                        help="write 32-bit float EXR (default: half, or float for float input and for counts "
                             "whose full scale > 32752, which half cannot hold)")
    pixels.add_argument("--half", dest="pixel_type", action="store_const", const="half",
                        help="write half EXR even then; values beyond +-65504 are clamped (counted in the summary)")
    c.add_argument("--compression", default="zip", help="EXR compression (default zip; lossless only unless "
                                                        "--allow-lossy)")
    c.add_argument("--allow-lossy", action="store_true", help="allow a lossy EXR compression (dwaa, b44, ...)")
    c.add_argument("--units", choices=["counts", "normalized"], default="counts",
                   help="output units (default: counts)")
    c.add_argument("--overwrite", action="store_true",
                   help="replace existing outputs (and remove the earlier run's frames this run does not rewrite)")
    c.add_argument("--resume", action="store_true",
                   help="continue the interrupted run in the output folder from its last checkpoint (same inputs "
                        "and options; see run.json)")
    c.add_argument("--checkpoint-seconds", type=float, default=5.0, metavar="S",
                   help="run time between two checkpoints of the estimator state (default 5; 0: every chunk)")
    c.add_argument("--writer-threads", type=int, help="EXR encoder threads (default: the CPU count, >= 2)")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    dist = c.add_argument_group("distributed (pip install 'nuc-warp[distributed]')")
    where = dist.add_mutually_exclusive_group()
    where.add_argument("--workers", metavar="N|auto",
                       help="one Dask task per sequence on a local cluster of N worker processes (auto: one per "
                            "visible GPU, else per CPU core)")
    where.add_argument("--scheduler", metavar="tcp://HOST:8786",
                       help="one Dask task per sequence on the running cluster of this scheduler")
    dist.add_argument("--per-task", metavar="N|auto",
                      help="same-shape sequences per Dask task, corrected as one batch (default auto: 1 on CPU "
                           "workers; on a GPU up to 4, as many as leave no worker idle)")
    _add_input_options(c)
    _add_common_options(c)

    m = sub.add_parser("model", help="fit and validate the generalized Gauss-Markov model (Table 1 report)",
                       description="Run the estimators on INPUT (default: the bundled sample), fit Phi, G and the "
                                   "noise variances to each parameter history, and write report.md/.json, EXR "
                                   "maps and PNG figures.")
    m.add_argument("input", nargs="?", metavar="INPUT")
    m.add_argument("-o", "--output", default="nuc_warp_model", help="output folder (default: nuc_warp_model)")
    m.add_argument("--methods", default="lms,rls,statistical",
                   help="comma-separated, of lms, rls, statistical, kalman (default: the first three)")
    m.add_argument("--estimator", choices=["centered", "raw", "eiv"], default="centered",
                   help="correlation estimator (default centered; raw = the paper's eq. 12/13; eiv = centered with "
                        "the estimation noise removed from R(0), statistical method)")
    m.add_argument("--centre", choices=["population", "pixel"], default="population",
                   help="mean removed by the centered estimator (default population)")
    m.add_argument("--sample-every", type=int, default=1, help="LMS/RLS frames per parameter sample (default 1)")
    _add_estimator_options(m, block_default=16)
    _add_kalman_options(m)
    m.add_argument("--truth", help="a simulate *_truth.npz: use its true scene as T(n) in the MSE (and its full "
                                   "scale for the input)")
    m.add_argument("--device", help="cpu or cuda:N (default: cuda:0 when present, else cpu)")
    m.add_argument("--chunk", type=int, default=32, help="frames per chunk (default 32)")
    m.add_argument("--overwrite", action="store_true", help="replace an existing report")
    m.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_input_options(m)
    _add_common_options(m)

    s = sub.add_parser("simulate", help="write a simulated raw sequence with known truth (.npy + _truth.npz)")
    s.add_argument("output", metavar="OUT.npy")
    s.add_argument("--frames", type=int, default=200)
    s.add_argument("--shape", nargs=2, type=int, default=(120, 160), metavar=("H", "W"))
    s.add_argument("--block", type=int, help="frames per block of constant gain/offset (default: all)")
    s.add_argument("--phi", nargs=4, type=float, metavar=("A", "R", "D", "B"),
                   help="transition matrix [[alpha, rho], [delta, beta]] of the drift between blocks (default "
                        "0.9 0 0 0.9; needs --block)")
    s.add_argument("--drive-std", nargs=2, type=float, metavar=("SA", "SB"),
                   help="std of the drive W of a and b per block (default 0.005 0.005; needs --block)")
    s.add_argument("--start", choices=["stationary", "spread"],
                   help="first block's (a, b): drawn from the drift's stationary distribution (default with "
                        "--block) or around the mean with --gain-spread/--offset-spread (default without)")
    s.add_argument("--gain-spread", type=float, default=0.05, help="std of a over pixels with --start spread")
    s.add_argument("--offset-spread", type=float, default=0.05,
                   help="std of b over pixels with --start spread, normalised units")
    s.add_argument("--read-noise", type=float, default=0.001)
    s.add_argument("--bits", type=int, default=14)
    s.add_argument("--scene", choices=["texture", "uniform"], default="texture")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--overwrite", action="store_true")
    _add_common_options(s)
    return parser


def method_parameters(args, full_scale: float | None = None, method: str | None = None) -> dict:
    """The chosen estimator's keyword parameters from the parsed options.
    ``full_scale``: the inputs' counts per normalised unit; options in input
    counts (``--gate``, ``--adaptive-scale``) are divided by it, and a float
    flat field (``--noise-var-from``) is normalised with it, so that its
    variance is in the same normalised units. ``method``: default
    ``args.method``."""
    method = method or args.method
    if method == "lms":
        # checked here, in the units the user gave (the estimator sees them divided by the full scale)
        if not args.gate >= 0:
            raise InputError(f"--gate must be >= 0 input counts (0: off), got {args.gate:g}")
        if args.adaptive_scale is not None and not 0 < args.adaptive_scale < float("inf"):
            raise InputError(f"--adaptive-scale must be a positive number of input counts, "
                             f"got {args.adaptive_scale:g}")
        counts = full_scale or 1.0
        scale = None if args.adaptive_scale is None else args.adaptive_scale / counts
        return {"step": args.lr, "window": 3 if args.window is None else args.window,
                "neighbourhood": args.neighbourhood, "adaptive": args.adaptive, "adaptive_scale": scale,
                "gate": args.gate / counts, "constraint": args.constraint or "mean"}
    if method == "rls":
        return {"forgetting": args.forgetting, "delta": args.delta, "prior": args.prior,
                "window": 5 if args.window is None else args.window, "filter": args.filter, "sigma": args.sigma,
                "constraint": args.constraint or "none"}
    noise_var = args.noise_var
    if args.noise_var_from:
        from .statistical import temporal_noise_variance

        flat = _open_input(args, args.noise_var_from)
        if flat.full_scale_source == "data" and full_scale:
            flat = _open_input(args, args.noise_var_from, full_scale)
        noise_var = temporal_noise_variance(flat)
        print(f"read-noise variance from {args.noise_var_from}: {noise_var:.4g} (normalised units^2)",
              file=sys.stderr)
    if method == "kalman":
        return {"block": args.block, "t_min": args.tmin, "t_max": args.tmax, "noise_var": noise_var,
                "causal": not args.noncausal, "model_from": args.model_from, "kalman_model": args.kalman_model,
                "model_method": args.model_method, "correction": args.kalman_correction, "phi": args.phi, "q": args.q, "mean": args.mean,
                "adapt_every": args.adapt_every}
    return {"block": args.block, "t_min": args.tmin, "t_max": args.tmax, "noise_var": noise_var,
            "smoothing": args.smoothing, "causal": not args.noncausal}


def _inputs_full_scale(args, readers) -> float:
    """The inputs' full scale (counts per normalised unit), for the options
    given in input counts; they must agree when ``--gate`` or
    ``--adaptive-scale`` is given."""
    scales = sorted({r.full_scale for r in readers})
    if len(scales) > 1 and args.method == "lms" and (args.gate or args.adaptive_scale is not None):
        raise InputError(f"--gate and --adaptive-scale are in input counts, but the inputs have different full "
                         f"scales ({', '.join(f'{s:g}' for s in scales)}): correct them in separate runs")
    return readers[0].full_scale


# options that only some methods read: given to another method they would be ignored without a word
_METHOD_OPTIONS = {
    "window": ("--window", ("lms", "rls")), "constraint": ("--constraint", ("lms", "rls")),
    "lr": ("--lr", ("lms",)), "neighbourhood": ("--neighbourhood", ("lms",)), "adaptive": ("--adaptive", ("lms",)),
    "adaptive_scale": ("--adaptive-scale", ("lms",)), "gate": ("--gate", ("lms",)),
    "forgetting": ("--forgetting", ("rls",)), "delta": ("--delta", ("rls",)), "filter": ("--filter", ("rls",)),
    "sigma": ("--sigma", ("rls",)), "prior": ("--prior", ("rls",)),
    "block": ("--block", ("statistical", "kalman")), "tmin": ("--tmin", ("statistical", "kalman")),
    "tmax": ("--tmax", ("statistical", "kalman")), "noise_var": ("--noise-var", ("statistical", "kalman")),
    "noise_var_from": ("--noise-var-from", ("statistical", "kalman")), "smoothing": ("--smoothing", ("statistical",)),
    "noncausal": ("--noncausal", ("statistical", "kalman")),
    "model_from": ("--model-from", ("kalman",)), "kalman_model": ("--kalman-model", ("kalman",)),
    "model_method": ("--model-method", ("kalman",)), "kalman_correction": ("--kalman-correction", ("kalman",)),
    "phi": ("--phi", ("kalman",)), "q": ("--q", ("kalman",)), "mean": ("--mean", ("kalman",)),
    "adapt_every": ("--adapt-every", ("kalman",)),
}


def given_options(argv: list) -> set:
    """The destinations of the options written on the command line ``argv``
    (a value equal to the default counts too): a parse with no defaults."""
    parser = build_parser()
    parsers = [parser] + [p for a in parser._actions if isinstance(a, argparse._SubParsersAction)
                          for p in a.choices.values()]
    for p in parsers:
        for action in p._actions:
            if action.dest not in ("command", "help"):
                action.default = argparse.SUPPRESS
    return set(vars(parser.parse_args(argv)))


def _given_dests(args) -> set:
    """The options given: those on the command line (``args.given``, from
    ``main``), else those that differ from their defaults."""
    if getattr(args, "given", None) is not None:
        return args.given
    defaults = vars(build_parser().parse_args([args.command]))
    return {dest for dest, value in vars(args).items() if dest in defaults and value != defaults[dest]}


def refuse_unread_options(args, methods: list) -> None:
    """Refuse an option that none of ``methods`` (the methods the command
    runs) reads (``--lr`` with ``--method rls``, ``--block`` with LMS, ...):
    the run would ignore it."""
    given = _given_dests(args)
    for dest, (flag, readers) in _METHOD_OPTIONS.items():
        if dest in given and not set(methods) & set(readers):
            if args.command == "correct":
                raise InputError(f"{flag} applies to --method {' or '.join(readers)} only, not to --method "
                                 f"{args.method}: drop it or choose that method")
            raise InputError(f"{flag} applies to the {' or '.join(readers)} method only, which --methods "
                             f"{','.join(methods)} does not include: drop it or add the method")


def check_method_options(args) -> None:
    """Refuse an option that the chosen method does not read
    (``refuse_unread_options``) and options that contradict each other."""
    refuse_unread_options(args, [args.method])
    defaults = build_parser().parse_args(["correct"])
    if args.adaptive_scale is not None and not args.adaptive:
        raise InputError("--adaptive-scale sets the scale of --adaptive, which is not given: add --adaptive")
    if args.sigma is not None and args.filter != "gaussian":
        raise InputError("--sigma is the Gaussian filter's width, but the filter is box: add --filter gaussian")
    if args.noise_var_from and args.noise_var != defaults.noise_var:
        raise InputError("give --noise-var or --noise-var-from, not both")


def _run_correct(args) -> int:
    from .correct import correct_sequences
    from .sample import sample_reader

    check_method_options(args)
    if args.workers is not None or args.scheduler is not None:
        return _run_correct_distributed(args)
    if args.per_task is not None:
        raise InputError("--per-task needs --workers or --scheduler")
    if args.inputs:
        readers = [_open_input(args, p) for p in args.inputs]
    else:
        readers = [sample_reader()]
        print(f"no INPUT: correcting the bundled sample ({readers[0].name}, {readers[0].num_frames} frames)",
              file=sys.stderr)
    params = method_parameters(args, _inputs_full_scale(args, readers))
    summary = correct_sequences(readers, args.output, method=args.method, device=args.device, method_params=params,
                                chunk_frames=args.chunk, pixel_type=args.pixel_type, compression=args.compression,
                                allow_lossy=args.allow_lossy, units=args.units, overwrite=args.overwrite,
                                progress=not args.quiet, writer_threads=args.writer_threads, resume=args.resume,
                                checkpoint_seconds=args.checkpoint_seconds)
    from .io import display_path

    for line in summary.lines():
        print(display_path(line))
    return 0


def _run_correct_distributed(args) -> int:
    from .distributed import correct_distributed, parse_per_task, parse_workers
    from .io import display_path

    if not args.inputs:
        raise InputError("--workers and --scheduler need INPUT sequences")
    input_options = {"shape": args.shape, "dtype": args.dtype, "header_bytes": args.header_bytes,
                     "frame_header_bytes": args.frame_header_bytes, "bits": args.bits, "full_scale": args.full_scale}
    result = correct_distributed(
        args.inputs, args.output, open_input=lambda p: _open_input(args, p), input_options=input_options,
        workers=None if args.workers is None else parse_workers(args.workers), scheduler=args.scheduler,
        per_task=parse_per_task(args.per_task or "auto"),
        method_params=lambda readers: method_parameters(args, _inputs_full_scale(args, readers)),
        progress=not args.quiet, overwrite=args.overwrite, resume=args.resume, method=args.method,
        device=args.device, chunk_frames=args.chunk, pixel_type=args.pixel_type, compression=args.compression,
        allow_lossy=args.allow_lossy, units=args.units, writer_threads=args.writer_threads,
        checkpoint_seconds=args.checkpoint_seconds)
    for line in result.lines():
        print(display_path(line))
    if result.failures:
        return _fail(f"{len(result.failures)} of {len(args.inputs)} sequence(s) failed (see the summary); the "
                     f"others are complete")
    return 0


def _run_model(args) -> int:
    from .correct import probe_output_folder
    from .model import run_model
    from .report import markdown, report_targets, write_report
    from .sample import sample_reader

    scene, truth_scale = None, None
    if args.truth:
        if not os.path.exists(args.truth):
            raise InputError(f"{args.truth}: no such file")
        with np.load(args.truth) as z:
            if "scene" not in z.files or "full_scale" not in z.files:
                raise InputError(f"{args.truth}: expected a simulate *_truth.npz with 'scene' and 'full_scale'")
            scene, truth_scale = z["scene"], float(z["full_scale"])
    if args.input:
        given = args.full_scale or (float(2**args.bits - 1) if args.bits else None)
        if truth_scale is not None and given is not None and abs(given - truth_scale) > 1e-9 * truth_scale:
            raise InputError(f"{args.truth} was simulated with full scale {truth_scale:g}, but --bits/--full-scale "
                             f"give {given:g}")
        reader = _open_input(args, args.input, None if given else truth_scale)
    else:
        if truth_scale is not None:
            raise InputError("--truth needs the INPUT it was simulated with")
        reader = sample_reader()
        print(f"no INPUT: modelling the bundled sample ({reader.name}, {reader.num_frames} frames)", file=sys.stderr)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    twice = sorted({m for m in methods if methods.count(m) > 1})
    if twice:
        raise InputError(f"--methods lists {', '.join(twice)} more than once")
    refuse_unread_options(args, methods)
    report_targets(args.output, methods, args.overwrite)  # refuse before the run, not after it
    probe_output_folder(args.output)
    params = {m: method_parameters(args, reader.full_scale, m) for m in methods if m in ("lms", "rls", "statistical", "kalman")}
    report = run_model(reader, methods=methods, estimator=args.estimator, centre=args.centre, device=args.device,
                       sample_every=args.sample_every, method_params=params, scene=scene, chunk_frames=args.chunk,
                       progress=not args.quiet)
    write_report(report, args.output, overwrite=args.overwrite)
    print(markdown({k: v for k, v in report.items() if not k.startswith("_")}))
    print(f"wrote {args.output}/report.md, report.json, model_<method>.exr, figure_corrected.png, roughness.png")
    return 0


def _run_simulate(args) -> int:
    from .simulate import simulate_sequence

    if not args.output.endswith(".npy"):
        raise InputError(f"output must end in .npy, got {args.output}")
    truth_path = args.output[:-4] + "_truth.npz"
    for path in (args.output, truth_path):
        if os.path.exists(path) and not args.overwrite:
            raise InputError(f"{path} exists already: pass --overwrite to replace it")
    if args.block is None and (args.phi is not None or args.drive_std is not None):
        raise InputError("--phi and --drive-std describe the drift between blocks: give --block too (e.g. "
                         "--block 100; without it the sequence is one block and nothing drifts)")
    a, r, d, b = args.phi or (0.9, 0.0, 0.0, 0.9)
    sim = simulate_sequence(args.frames, args.shape[0], args.shape[1], block_length=args.block,
                            phi=((a, r), (d, b)), drive_std=tuple(args.drive_std or (0.005, 0.005)),
                            gain_spread=args.gain_spread, offset_spread=args.offset_spread,
                            read_noise=args.read_noise, bits=args.bits, scene=args.scene, seed=args.seed,
                            start=args.start)
    np.save(args.output, sim.frames)
    np.savez_compressed(truth_path, scene=sim.scene, gain=sim.gain, offset=sim.offset, phi=sim.phi,
                        block_length=sim.block_length, full_scale=sim.full_scale,
                        drive_std=np.asarray(sim.drive_std), read_noise=args.read_noise)
    print(f"wrote {args.output} {sim.frames.shape} {sim.frames.dtype} and {truth_path}")
    return 0


def _init_warp_quietly() -> None:
    """wp.init() without its C-level 'no CUDA driver' notice on a CPU-only
    machine (the CLI reports a missing device itself); other output passes."""
    import tempfile

    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read().decode(errors="replace")
    kept = [line for line in text.splitlines() if "Could not find or load the NVIDIA CUDA driver" not in line]
    if kept:
        print("\n".join(kept), file=sys.stderr)


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    args = None
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if _main_thread() else None
    try:
        args = build_parser().parse_args(argv)
        args.given = given_options(sys.argv[1:] if argv is None else argv)
        _init_warp_quietly()
        runners = {"correct": _run_correct, "model": _run_model, "simulate": _run_simulate}
        return runners[args.command](args)
    except InputError as exc:
        return _fail(exc, notes=exc)
    except KeyboardInterrupt as exc:
        return _fail("interrupted (outputs written so far are complete files)", 130, notes=exc)
    except Terminated as exc:
        return _fail("terminated (outputs written so far are complete files)", 143, notes=exc)
    except OSError as exc:  # the environment: permissions, a full disk, a file that vanished
        return _fail(_os_error_text(exc), notes=exc)
    except MemoryError:
        return _fail("out of memory: use a smaller --chunk or fewer inputs per run")
    except Exception as exc:  # a bug: one line unless --debug asks for the traceback
        if args is not None and getattr(args, "debug", False):
            raise
        return _fail(f"internal error: {type(exc).__name__}: {exc} (pass --debug for the traceback, and please "
                     f"report it)", 1)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _fail(message, status: int = 2, notes: BaseException | None = None) -> int:
    """Print ``nuc-warp: error: message`` on one line (paths with non-UTF-8
    bytes as \\xNN escapes), followed by the exception's notes (e.g. how far
    an interrupted run got and how to resume it), and return the exit status."""
    from .io import display_path

    message = "; ".join([str(message), *getattr(notes, "__notes__", [])])
    text = " ".join(display_path(message).split("\n"))
    print(f"nuc-warp: error: {text}", file=sys.stderr)
    return status


def _os_error_text(exc: OSError) -> str:
    if exc.strerror:
        return f"{exc.filename}: {exc.strerror}" if exc.filename is not None else exc.strerror
    return str(exc)


if __name__ == "__main__":
    sys.exit(main())
