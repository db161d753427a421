"""A batch of sequences: one process, ``--workers N`` (Dask), and the parts alone.

    python bench/distributed.py [--sequences 8] [--size T H W] [--workers 1 2] [--per-task auto]
                                [--method lms] [--device cpu|cuda:0] [--repeat 3] [--budget S] [--json OUT]
                                [--kinds pipeline nowrite writer dask] [--tmp DIR]

The inputs: one simulated sequence (uint16, 14 bits), hard-linked (else
copied) to ``--sequences`` files (``--distinct``: S simulated sequences).
Then, each ``--repeat`` times in turn, it times:

- ``one process``: ``nuc-warp correct <all> -o OUT --device D --bits 14 --quiet``
  (the same-shape sequences run as one batch: one launch for all S per frame);
- ``--workers N --per-task P``: the same command on a local Dask cluster, for
  every N of ``--workers`` and P of ``--per-task``;
- ``no write, B=..``: the pipeline without the EXR writers, in one process
  (read, copy to the device, correct, copy back: the kernel and PCIe side), the
  sequences in batches of B (all S, and each integer P of ``--per-task``);
- ``writer alone, N proc``: N processes that read the raw frames, convert them
  as the pipeline does (float32 normalised, times the full scale) and write
  them with the pipeline's EXR writer (same pixel type, compression and
  attributes; each process ``max(2, cores / N)`` writer threads, as a Dask
  worker): the encoder and file system side.

Per configuration: the wall time of the whole command (for Dask: the cluster's
start and stop, the workers' imports, CUDA contexts and kernel loads included)
and the run's own seconds (the summary's: first frame read to last frame
written; for the parts alone, the same span), min and median, and frames/s of
both. The pipeline's rate is about the lower of the two parts' rates: the part
it matches names the bottleneck. A configuration that fails (or runs past
``--timeout``) is recorded with its error and the others go on; ``--budget``
skips what would start after that many seconds. The JSON (``--json``) is
rewritten after every run, with the command, CPU, GPU, file system and versions.
``--tmp /dev/shm`` puts inputs and outputs on tmpfs: the writer alone there
against on disk separates the encoder from the file system.
Every run writes a fresh output folder, removed afterwards.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
# this file is named like Dask's package: import that one, not this file
sys.path[:] = [ROOT] + [p for p in sys.path if os.path.abspath(p or os.curdir) != HERE]

KINDS = ["pipeline", "nowrite", "writer", "dask"]
SUMMARY = re.compile(r"(\d+) frames in, (\d+) written(?: \(\d+ corrected by this run\))?, ([\d.]+) s")


def _cpu_model() -> str:
    """bench/run.py's ``cpu_model`` (loaded by its path: this file's folder is off sys.path)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("nuc_warp_bench_run", os.path.join(HERE, "run.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.cpu_model()


def _gpus() -> list:
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=20)
        return [line.strip() for line in out.stdout.splitlines() if line.strip()] if out.returncode == 0 else []
    except (OSError, subprocess.SubprocessError):
        return []


def _file_system(path: str) -> dict:
    """The mount that holds ``path`` (from /proc/mounts) and its free space."""
    real, best = os.path.realpath(path), ("", "?")
    try:
        with open("/proc/mounts") as f:
            for line in f:
                _, mnt, fstype = line.split()[:3]
                if (real == mnt or real.startswith(mnt.rstrip("/") + "/")) and len(mnt) >= len(best[0]):
                    best = (mnt, fstype)
    except OSError:
        pass
    st = os.statvfs(path)
    return {"mount": best[0], "type": best[1],
            "free_gib": round(st.f_bavail * st.f_frsize / 2**30, 1)}


def _versions() -> dict:
    out = {"python": platform.python_version(), "numpy": np.__version__}
    for name, module in (("warp", "warp"), ("openimageio", "OpenImageIO"), ("dask", "dask"),
                         ("distributed", "distributed"), ("nuc_warp", "nuc_warp")):
        try:
            out[name] = __import__(module).__version__
        except Exception:  # noqa: BLE001 - not installed
            out[name] = None
    try:
        out["git"] = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        out["git"] = None
    return out


def make_inputs(work: str, sequences: int, size, distinct: bool, sim_frames: int) -> tuple:
    """``(paths, how)``: one simulated sequence linked to S files, or S
    simulated; each of ``sim_frames`` simulated frames repeated to T."""
    from nuc_warp.simulate import simulate_sequence

    t, h, w = size
    paths = [os.path.join(work, "in", f"seq{k:02d}.npy") for k in range(sequences)]
    os.makedirs(os.path.dirname(paths[0]))
    n = min(t, sim_frames)
    how = "simulated" if n == t else f"{n} simulated frames repeated to {t}"
    linked = ""
    for k, path in enumerate(paths):
        if k == 0 or distinct:
            frames = simulate_sequence(n, h, w, seed=k, bits=14).frames
            np.save(path, np.resize(frames, (t, h, w)) if n < t else frames)
            continue
        try:
            os.link(paths[0], path)
            linked = linked or "hard-linked"
        except OSError:
            shutil.copyfile(paths[0], path)
            linked = "copied"
    return paths, (f"one sequence ({how}), {linked}" if linked else how)


# -- the parts alone, each in its own process (--mode) ---------------------------------------------


def part_nowrite(args) -> dict:
    """The pipeline without writers: read, correct, copy back, in batches of ``--batch``."""
    from nuc_warp.cli import _init_warp_quietly
    from nuc_warp.correct import kernel_modules, load_kernels, make_estimator, resolve_device
    from nuc_warp.io import open_sequence
    from nuc_warp.pipeline import run_chunks

    _init_warp_quietly()
    device = resolve_device(args.device)
    load_kernels(kernel_modules(args.method), device, notice=False)
    readers = [open_sequence(p, bits=args.bits) for p in args.inputs]
    frames = 0
    t0 = time.perf_counter()
    for at in range(0, len(readers), args.batch):
        group = readers[at:at + args.batch]
        _, h, w = group[0].shape
        est = make_estimator(args.method, len(group), h, w, device)
        seen = []
        run_chunks(group, est, args.chunk, lambda start, corrected, raw, corr: seen.append(corrected.shape[0]) or [],
                   depth=3, scales=[np.float32(r.full_scale) for r in group])
        est.finish()
        frames += sum(seen) * len(group)
    return {"frames": frames, "seconds": time.perf_counter() - t0, "device": str(device)}


def part_writer(args) -> dict:
    """Sequences ``k % of == part``: read, convert, write EXR as the pipeline's writers."""
    from concurrent.futures import ThreadPoolExecutor

    from nuc_warp import __version__
    from nuc_warp.correct import output_pixel_type
    from nuc_warp.exr import FrameWriter
    from nuc_warp.io import open_sequence

    mine = [p for k, p in enumerate(args.inputs) if k % args.of == args.part]
    t0, frames = time.time(), 0
    with ThreadPoolExecutor(args.threads) as pool:
        for path in mine:
            r = open_sequence(path, bits=args.bits)
            ptype, _ = output_pixel_type(r, "counts", None)
            attrs = {"nucwarp:source": os.path.abspath(r.path), "nucwarp:method": args.method,
                     "nucwarp:parameters": {}, "nucwarp:version": __version__, "nucwarp:units": "counts",
                     "nucwarp:full_scale": r.full_scale, "nucwarp:full_scale_source": r.full_scale_source}
            w = FrameWriter(os.path.join(args.output, r.name), r.num_frames, pixel_type=ptype, compression="zip",
                            attributes=attrs)
            scale = np.float32(r.full_scale)
            futures = []
            for start in range(0, r.num_frames, args.chunk):
                chunk = r.read(start, min(start + args.chunk, r.num_frames)) * scale  # normalised, then counts
                futures += [pool.submit(w.write, start + i, chunk[i]) for i in range(chunk.shape[0])]
                if len(futures) > 8 * args.chunk:  # bounded memory, as the pipeline's ring
                    for f in futures[:-4 * args.chunk]:
                        f.result()
                    futures = futures[-4 * args.chunk:]
            for f in futures:
                f.result()
            frames += w.written
    return {"frames": frames, "start": t0, "stop": time.time(), "pixel_type": ptype}


# -- the driver ----------------------------------------------------------------------------------


class Failed(Exception):
    pass


_RUNNING = set()  # runs started and not yet finished: killed if the bench stops (Ctrl-C)


def _start(cmd: list) -> subprocess.Popen:
    """A run in its own session: on a timeout, it and its children (a local
    cluster's workers) are killed together."""
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    _RUNNING.add(p)
    return p


def _kill(p: subprocess.Popen) -> None:
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except OSError:
        pass


def _finish(p: subprocess.Popen, timeout: float) -> str:
    """Its stdout once it exits with status 0; else Failed with its error."""
    try:
        stdout, stderr = p.communicate(timeout=max(1.0, timeout))
    except subprocess.TimeoutExpired:
        _kill(p)
        p.communicate()
        raise Failed("timed out") from None
    finally:
        _RUNNING.discard(p)
    if p.returncode != 0:
        tail = (stderr.strip() or stdout.strip())[-400:]
        raise Failed(f"exit status {p.returncode}: {' '.join(tail.split())}")
    return stdout


def _run(cmd: list, timeout: float) -> str:
    try:
        return _finish(_start(cmd), timeout)
    except Failed as exc:
        raise Failed(f"{exc} after {timeout:g} s" if str(exc) == "timed out" else str(exc)) from None


def time_cli(base: list, out: str, extra: list, timeout: float) -> tuple:
    t0 = time.perf_counter()
    done = _run([*base, "-o", out, *extra], timeout)
    wall = time.perf_counter() - t0
    m = SUMMARY.search(done)
    if not m:
        raise Failed(f"no summary line in: {done.strip()[-300:]}")
    tasks = re.search(r"(\d+) Dask worker\(s\), (\d+) task\(s\)", done)
    return wall, float(m.group(3)), int(m.group(1)), ({"tasks": int(tasks.group(2))} if tasks else {})


def time_nowrite(args, batch: int) -> tuple:
    t0 = time.perf_counter()
    done = _run([sys.executable, __file__, "--mode", "nowrite", "--batch", str(batch), *_part_args(args)],
                args.timeout)
    res = json.loads(done.strip().splitlines()[-1])
    return time.perf_counter() - t0, res["seconds"], res["frames"], {}


def time_writer(args, procs: int, out: str) -> tuple:
    threads = max(2, (os.cpu_count() or 1) // procs)
    t0 = time.perf_counter()
    running = [_start([sys.executable, __file__, "--mode", "writer", "--part", str(i), "--of", str(procs),
                       "--threads", str(threads), "--output", out, *_part_args(args)]) for i in range(procs)]
    results, errors = [], []
    for p in running:
        try:
            results.append(json.loads(_finish(p, args.timeout - (time.perf_counter() - t0)).strip().splitlines()[-1]))
        except Failed as exc:
            errors.append(f"{exc} after {args.timeout:g} s" if str(exc) == "timed out" else str(exc))
    if errors:
        raise Failed("; ".join(errors))
    wall = time.perf_counter() - t0
    own = max(r["stop"] for r in results) - min(r["start"] for r in results)
    return wall, own, sum(r["frames"] for r in results), {"threads_per_process": threads}


def _part_args(args) -> list:
    return ["--method", args.method, "--device", args.device, "--bits", str(args.bits), "--chunk", str(args.chunk),
            "--inputs", *args.inputs]


def rows_of(configs: list, samples: dict) -> list:
    rows = []
    for c in configs:
        runs = [s for s in samples[c["config"]] if "error" not in s]
        row = {k: v for k, v in c.items() if k != "run"}
        row["errors"] = [s["error"] for s in samples[c["config"]] if "error" in s]
        row["runs"] = len(runs)
        if runs:
            walls, secs, frames = [s["wall_s"] for s in runs], [s["own_s"] for s in runs], runs[0]["frames"]
            row.update({k: v for k, v in runs[0].items() if k not in ("wall_s", "own_s", "frames")})
            row.update(frames=frames, wall_s_min=min(walls), wall_s_median=statistics.median(walls),
                       own_s_min=min(secs), own_s_median=statistics.median(secs),
                       frames_per_s_wall=frames / statistics.median(walls),
                       frames_per_s_own=frames / statistics.median(secs) if statistics.median(secs) > 0 else None)
        rows.append(row)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sequences", type=int, default=8)
    p.add_argument("--size", nargs=3, type=int, default=(300, 120, 160), metavar=("T", "H", "W"))
    p.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    p.add_argument("--per-task", nargs="+", default=["auto"], help="values of --per-task to run (N or auto)")
    p.add_argument("--method", default="lms")
    p.add_argument("--device", default="cpu", help="cpu or cuda:0 (Dask workers each see their GPU as cuda:0)")
    p.add_argument("--bits", type=int, default=14, help="input bits (14: half EXR output)")
    p.add_argument("--chunk", type=int, default=32)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--kinds", nargs="+", default=KINDS, choices=KINDS,
                   help="what to time (default all): one process, the parts alone, Dask")
    p.add_argument("--distinct", action="store_true", help="simulate every sequence (default: one, linked)")
    p.add_argument("--sim-frames", type=int, default=64,
                   help="frames simulated, repeated to T (default 64: simulating is slow at 512x640)")
    p.add_argument("--tmp", help="folder for inputs and outputs (default: the system's temporary folder)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per run before it counts as failed")
    p.add_argument("--budget", type=float, help="start no run after this many seconds (the rest: skipped)")
    p.add_argument("--json")
    # one part in its own process (internal)
    p.add_argument("--mode", choices=["nowrite", "writer"], help=argparse.SUPPRESS)
    p.add_argument("--inputs", nargs="+", help=argparse.SUPPRESS)
    p.add_argument("--batch", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--part", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--of", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--threads", type=int, default=2, help=argparse.SUPPRESS)
    p.add_argument("--output", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.mode:
        print(json.dumps(part_nowrite(args) if args.mode == "nowrite" else part_writer(args)))
        return
    from nuc_warp.distributed import parse_per_task

    for v in args.per_task:
        parse_per_task(v)
    began = time.perf_counter()
    work = tempfile.mkdtemp(prefix="nuc-warp-bench-dist-", dir=args.tmp)
    try:
        t, h, w = args.size
        args.inputs, how = make_inputs(work, args.sequences, args.size, args.distinct, args.sim_frames)
        inputs_s = time.perf_counter() - began
        base = [sys.executable, "-m", "nuc_warp", "correct", *args.inputs, "--device", args.device, "--quiet",
                "--method", args.method, "--bits", str(args.bits), "--chunk", str(args.chunk)]
        configs = []
        if "pipeline" in args.kinds:
            configs.append({"config": "one process", "kind": "pipeline", "workers": 0, "per_task": None,
                            "run": lambda out: time_cli(base, out, [], args.timeout)})
        if "nowrite" in args.kinds:
            for b in sorted({args.sequences, *(int(v) for v in args.per_task if v != "auto")}, reverse=True):
                configs.append({"config": f"no write, B={b}", "kind": "no write", "workers": 0, "per_task": b,
                                "run": lambda out, b=b: time_nowrite(args, b)})
        if "writer" in args.kinds:
            for n in args.workers:
                configs.append({"config": f"writer alone, {n} proc", "kind": "writer", "workers": n,
                                "per_task": None, "run": lambda out, n=n: time_writer(args, n, out)})
        for n in args.workers if "dask" in args.kinds else []:
            for v in args.per_task:
                configs.append({"config": f"--workers {n} --per-task {v}", "kind": "dask", "workers": n,
                                "per_task": v, "run": lambda out, n=n, v=v: time_cli(
                                    base, out, ["--workers", str(n), "--per-task", v], args.timeout)})
        samples = {c["config"]: [] for c in configs}
        report = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "sequences": args.sequences,
                  "size": [t, h, w], "inputs": how, "method": args.method, "device": args.device,
                  "bits": args.bits, "chunk": args.chunk, "repeat": args.repeat, "cpu_count": os.cpu_count(),
                  "cpu": _cpu_model(), "gpus": _gpus(), "file_system": _file_system(work), "versions": _versions(),
                  "inputs_s": round(inputs_s, 2), "warp_cache_path_set": bool(os.environ.get("WARP_CACHE_PATH")),
                  "skipped": [], "rows": []}

        def save():
            report["rows"] = rows_of(configs, samples)
            report["elapsed_s"] = round(time.perf_counter() - began, 1)
            report["load_average"] = os.getloadavg()
            if args.json:
                tmp = args.json + ".tmp"
                with open(tmp, "w") as f:
                    json.dump(report, f, indent=1)
                os.replace(tmp, args.json)

        save()
        try:  # kernels compiled (and the cache warm) before anything is timed (the writer alone needs none)
            if set(args.kinds) == {"writer"}:
                raise Failed("skipped: the writer alone loads no kernels")
            warm = os.path.join(work, "warm.npy")
            np.save(warm, np.load(args.inputs[0], mmap_mode="r")[:2 * args.chunk])
            _run([*base[:4], warm, *base[4 + len(args.inputs):], "-o", os.path.join(work, "warm")], args.timeout)
            report["warm_s"] = round(time.perf_counter() - began - inputs_s, 2)
        except Failed as exc:
            report["warm_error"] = str(exc)
        for r in range(args.repeat):
            for c in configs:
                if args.budget is not None and time.perf_counter() - began > args.budget:
                    report["skipped"].append(f"{c['config']} (run {r + 1})")
                    continue
                out = os.path.join(work, f"out-{r}")
                try:
                    wall, own, frames, extra = c["run"](out)
                    samples[c["config"]].append({"wall_s": wall, "own_s": own, "frames": frames, **extra})
                except Failed as exc:
                    samples[c["config"]].append({"error": str(exc)})
                    print(f"{c['config']}: failed: {exc}", file=sys.stderr)
                shutil.rmtree(out, ignore_errors=True)
                save()
        save()
        print(f"{args.sequences} sequences of {t}x{h}x{w} ({how}), {args.method} on {args.device}; "
              f"{os.cpu_count()} cores {report['cpu']}; {', '.join(report['gpus']) or 'no GPU'}; "
              f"{report['file_system']['type']} file system; median of {args.repeat}")
        print(f"{'config':<28} {'tasks':>5} {'wall s':>8} {'own s':>8} {'fps wall':>9} {'fps own':>9}")
        for row in report["rows"]:
            if row["runs"]:
                print(f"{row['config']:<28} {row.get('tasks', ''):>5} {row['wall_s_median']:8.2f} "
                      f"{row['own_s_median']:8.2f} {row['frames_per_s_wall']:9.1f} {row['frames_per_s_own'] or 0:9.1f}")
            else:
                print(f"{row['config']:<28} {'failed: ' + row['errors'][0][:60] if row['errors'] else 'skipped'}")
        if report["skipped"]:
            print(f"skipped (--budget {args.budget:g} s): {len(report['skipped'])} run(s)")
        print(f"{report['elapsed_s']:.0f} s in all (load average at end {os.getloadavg()[0]:.1f})")
    finally:
        for p in list(_RUNNING):
            _kill(p)
            p.wait()
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
