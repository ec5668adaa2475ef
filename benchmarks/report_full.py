"""The jig report on a full-resolution scan: wall time and peak memory of `ulscal report` on
5.5 M points, and how fast a cloud of 5 M points of noise (nothing to register) is refused.
Prints one JSON document.

The scan is the simulated test-jig scan of `ulscal.metrology.synthetic.simulate_jig_scan` at the
full resolution of uls100 (one motor step, 0.018°, over the whole −80…76° sector, 0.04° between
samples along a profile: 5.5 M points, about the size of the real thing), written as a PLY.
Each report runs as its own process (``python -m ulscal.cli.main report``), as a user runs it;
its peak resident memory is the child's ``ru_maxrss``. The goal (reliability issue, item 9):
≤ 60 s and ≤ 2 GiB on a 2-core machine.

Usage: python benchmarks/report_full.py [--step-deg S] [--sample-deg S] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _run(cmd) -> dict:
    """Run ``cmd``; its exit code, wall time, peak resident memory (its own ``wait4`` rusage) and
    the last line it printed."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        out.seek(0)
        err.seek(0)
        text = out.read() if proc.returncode == 0 else err.read()
    return {"exit_code": proc.returncode, "seconds": round(wall, 2),
            "peak_rss_gib": round(usage.ru_maxrss / 2 ** 20, 3),
            "last_line": (text.strip().splitlines() or [""])[-1]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--step-deg", type=float, default=0.018)
    ap.add_argument("--sample-deg", type=float, default=0.04)
    ap.add_argument("--noise-points", type=int, default=5_000_000)
    ap.add_argument("--keep", metavar="DIR", help="write into DIR and keep the files")
    args = ap.parse_args(argv)

    import numpy as np

    from ulscal.io.clouds import write_cloud
    from ulscal.jigs.models import load_jig
    from ulscal.metrology.synthetic import simulate_jig_scan

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="ulscal-bench-report-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        scan = simulate_jig_scan(load_jig("test_jig"), seed=3, step_deg=args.step_deg, sample_deg=args.sample_deg)
        cloud = work / "full.ply"
        write_cloud(cloud, scan.cloud)
        n = int(scan.cloud["xyz"].shape[0])
        del scan
        noise = work / "noise.ply"
        g = np.random.default_rng(1)
        write_cloud(noise, {"xyz": g.uniform([-0.6, -0.6, 0.2], [0.6, 0.6, 1.4], (args.noise_points, 3))})
        py = [sys.executable, "-m", "ulscal.cli.main", "report"]
        full = _run(py + [str(cloud), "--jig", "test_jig", "--out", str(work / "report")])
        refused = _run(py + [str(noise), "--jig", "test_jig", "--out", str(work / "report_noise")])
        doc = {"benchmark": "report_full", "cores": len(os.sched_getaffinity(0)),
               "full_scan": {"points": n, **full},
               "noise_cloud": {"points": args.noise_points, **refused},
               "goal": {"seconds": 60, "peak_rss_gib": 2.0}}
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(doc, indent=1))
    return doc


if __name__ == "__main__":
    main()
