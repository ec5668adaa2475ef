"""A SIGTERM at a random moment of a `ulscal convert` leaves the previous cloud and its sidecar
intact or the new pair complete — never a partial file, a stale sidecar or a temp file — for
every format, 50 runs each.

The runs are real processes killed from outside. To keep 150 of them fast, each is forked from
a runner that has already imported ulscal and converted once (so the fork only pays for the
conversion itself); the runner is single-threaded (one BLAS/OpenMP thread), so forking it is
safe. The kill moment is drawn uniformly over 1.3 × the duration of an uninterrupted run."""

from __future__ import annotations

import hashlib
import json
import os
import select
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from _captures import write_wall_capture
from ulscal.io.cloud_meta import cloud_meta_path
from ulscal.io.clouds import read_cloud

RUNS = 50

RUNNER = textwrap.dedent("""
    import json, os, sys
    proto = os.fdopen(os.dup(1), "w")             # answers go here; what ulscal prints goes nowhere
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    os.dup2(null, 2)
    import tqdm
    tqdm.tqdm.monitor_interval = 0                # no tqdm monitor thread: this process forks
    from ulscal.cli.main import main
    warm = main(json.loads(sys.argv[1]))          # every lazy import of convert, done once here
    threads = int(next(l for l in open("/proc/self/status") if l.startswith("Threads:")).split()[1])
    print(json.dumps({"warm_exit": warm, "threads": threads}), file=proto, flush=True)
    for line in sys.stdin:
        pid = os.fork()
        if pid == 0:
            try:
                code = main(json.loads(line))
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else 1
            except BaseException:
                code = 99
            os._exit(code)
        print(json.dumps({"pid": pid}), file=proto, flush=True)
        _, status = os.waitpid(pid, 0)
        print(json.dumps({"exit": os.waitstatus_to_exitcode(status)}), file=proto, flush=True)
""")

@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return write_wall_capture(tmp_path_factory.mktemp("cap"), range(-600, 601, 50), yaw_deg=20.0,
                              plan_deg=(-10.8, 10.8, 0.9))


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class _Runner:
    def __init__(self, warm_argv):
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self.p = subprocess.Popen([sys.executable, "-c", RUNNER, json.dumps(warm_argv)], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, env=env)
        self.hello = self._read(120.0)

    def _read(self, timeout_s: float) -> dict:
        r, _, _ = select.select([self.p.stdout], [], [], timeout_s)
        assert r, "the convert runner did not answer"
        line = self.p.stdout.readline()
        assert line, f"the convert runner ended (exit {self.p.poll()})"
        return json.loads(line)

    def run(self, argv, kill_after_s: float | None) -> tuple[int, float]:
        self.p.stdin.write(json.dumps(argv) + "\n")
        self.p.stdin.flush()
        t0 = time.perf_counter()
        pid = self._read(30.0)["pid"]
        if kill_after_s is not None:
            time.sleep(max(0.0, kill_after_s - (time.perf_counter() - t0)))
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        code = self._read(120.0)["exit"]
        return code, time.perf_counter() - t0

    def close(self):
        self.p.stdin.close()
        self.p.wait(timeout=30)


@pytest.mark.parametrize("suffix", [".ply", ".las", ".e57"])
def test_sigterm_at_a_random_moment_of_convert_leaves_the_old_pair_or_the_new_one(capture, tmp_path, suffix):
    out = tmp_path / f"cloud{suffix}"
    meta = cloud_meta_path(out)
    base = ["convert", str(capture["path"]), "--cal", str(capture["cal"]), "--out", str(out), "--no-progress"]
    runner = _Runner(base)                                       # its warm-up writes the first cloud
    try:
        assert runner.hello == {"warm_exit": 0, "threads": 1}   # forking a threaded process is not safe
        n_points = read_cloud(out)["xyz"].shape[0]
        assert n_points > 10000
        durations = []
        for _ in range(3):                                       # uninterrupted runs: the duration to draw from
            code, dt = runner.run(base, None)
            assert code == 0
            durations.append(dt)
        previous = _digest(out)
        expect = {previous: _digest(meta)}                       # cloud digest → its sidecar's digest
        rng = np.random.default_rng(20261225)
        codes = []
        for k in range(RUNS):
            temp_c = round(4.0 + 0.01 * k, 2)                    # each run's cloud differs from the one before
            code, _ = runner.run(base + ["--temperature-c", str(temp_c)],
                                 float(rng.uniform(0.0, 1.3 * float(np.median(durations)))))
            codes.append(code)
            assert code in (0, 143, -signal.SIGTERM), (k, code)
            names = sorted(p.name for p in tmp_path.iterdir())
            assert names == sorted([out.name, meta.name]), (k, code, names)          # no temp file left
            now = _digest(out)
            if now == previous:
                assert code != 0, k                             # a finished run must have replaced it
                assert _digest(meta) == expect[previous], (k, "the previous cloud with another sidecar")
                continue
            # the new pair, complete: every point, and the sidecar of this run
            cloud = read_cloud(out)
            assert cloud["xyz"].shape[0] == n_points and np.all(np.isfinite(cloud["xyz"])), k
            m = json.loads(meta.read_text(encoding="utf-8"))
            assert m["water"]["temperature_c"] == temp_c, (k, m.get("water"))
            previous, expect = now, {now: _digest(meta)}
        killed = sum(c != 0 for c in codes)
        assert killed >= 5 and codes.count(143) >= 3, codes      # the kills did land inside the runs
    finally:
        runner.close()
