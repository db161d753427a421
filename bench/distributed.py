"""A batch of sequences in one process against ``--workers N`` (Dask).

    python bench/distributed.py [--sequences 8] [--size T H W] [--workers 1 2] [--method lms] [--repeat 3]
                                [--json OUT]

Writes the sequences (simulated, uint16) to a temporary folder, then times
``nuc-warp correct <all> -o OUT --device cpu --quiet`` (one process: the
same-shape sequences run as one batch of B launches per frame) and the same
command with ``--workers N``, each ``--repeat`` times in turn. Reports per
configuration the wall time of the whole command (for Dask: starting the
cluster, the workers' imports and kernel loads, and closing it included) and
the batch's own seconds from the summary (first frame read to last frame
written), min and median, and the frames/s of both. Every run writes a fresh
output folder, removed afterwards.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from nuc_warp.simulate import simulate_sequence  # noqa: E402

SUMMARY = re.compile(r"(\d+) frames in, (\d+) written, ([\d.]+) s")


def run(cmd: list) -> tuple:
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    frames, _, seconds = SUMMARY.search(done.stdout).groups()
    return wall, float(seconds), int(frames)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sequences", type=int, default=8)
    p.add_argument("--size", nargs=3, type=int, default=(300, 120, 160), metavar=("T", "H", "W"))
    p.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    p.add_argument("--method", default="lms")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--json")
    args = p.parse_args()
    work = tempfile.mkdtemp(prefix="nuc-warp-bench-dist-")
    try:
        t, h, w = args.size
        inputs = []
        for k in range(args.sequences):
            path = os.path.join(work, f"seq{k}.npy")
            np.save(path, simulate_sequence(t, h, w, seed=k, bits=14).frames)
            inputs.append(path)
        base = [sys.executable, "-m", "nuc_warp", "correct", *inputs, "--device", "cpu", "--quiet",
                "--method", args.method]
        configs = {"one process": []} | {f"--workers {n}": ["--workers", str(n)] for n in args.workers}
        samples = {name: [] for name in configs}
        run([*base, "-o", os.path.join(work, "warm")])  # kernel cache warm
        for r in range(args.repeat):
            for name, extra in configs.items():
                out = os.path.join(work, f"out-{r}")
                samples[name].append(run([*base, "-o", out, *extra]))
                shutil.rmtree(out)
        rows = []
        for name, runs in samples.items():
            walls, secs = [s[0] for s in runs], [s[1] for s in runs]
            frames = runs[0][2]
            rows.append({"config": name, "frames": frames, "wall_s_min": min(walls),
                         "wall_s_median": statistics.median(walls), "batch_s_min": min(secs),
                         "batch_s_median": statistics.median(secs),
                         "frames_per_s_wall": frames / statistics.median(walls),
                         "frames_per_s_batch": frames / statistics.median(secs)})
        report = {"command": " ".join(sys.argv), "sequences": args.sequences, "size": [t, h, w],
                  "method": args.method, "repeat": args.repeat, "cpu_count": os.cpu_count(),
                  "cpu": platform.processor() or platform.machine(), "load_average_at_end": os.getloadavg(),
                  "rows": rows}
        print(f"{args.sequences} sequences of {t}x{h}x{w}, {args.method}, cpu, {os.cpu_count()} cores, "
              f"median of {args.repeat} (load average at end {os.getloadavg()[0]:.1f})")
        print(f"{'config':<14} {'wall s':>8} {'batch s':>8} {'fps wall':>9} {'fps batch':>10}")
        for row in rows:
            print(f"{row['config']:<14} {row['wall_s_median']:8.2f} {row['batch_s_median']:8.2f} "
                  f"{row['frames_per_s_wall']:9.1f} {row['frames_per_s_batch']:10.1f}")
        if args.json:
            with open(args.json, "w") as f:
                json.dump(report, f, indent=1)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
