"""A real `kill -9` of a capturing process mid-stream, then resume: nothing that was written is lost,
and the resumed capture holds every profile of the scan exactly once."""

import os
import signal
import subprocess
import sys
import textwrap
import warnings

import numpy as np

from ulscal.capture.errors import CaptureDamageWarning
from ulscal.capture.rawfile import RawCaptureWriter, iter_profiles, summarize

N = 400
# The same deterministic scan in the child (which is killed) and in the test (which checks).
SCAN = textwrap.dedent('''
    import numpy as np
    from ulscal.capture.rawfile import CaptureHeader, ScanPlan
    from ulscal.protocol.profile import ProfileRecord

    N, ROWS = 400, 582

    def scan_header():
        return CaptureHeader("ULS100-SIM-0001", "uls100", "5" * 64, 10.0, 35.0, ScanPlan(-20.0, 20.0, 0.1, N),
                             rows_per_profile=ROWS, started_utc="2024-01-01T00:00:00Z", host={"hostname": "rov"})

    def profile(i):
        rng = np.random.default_rng(i)
        v = np.arange(ROWS)
        u = 380.0 + 40.0 * np.sin(v / 70.0 + 0.01 * i) + rng.normal(0.0, 0.1, ROWS)
        pk = 80.0 + rng.normal(0.0, 4.0, ROWS)
        return ProfileRecord(i, i - N // 2, 1, 40_000 * i, 4000.0, u, pk, np.ones(ROWS, np.uint8))
''')

CHILD = SCAN + textwrap.dedent('''
    import sys, time
    from ulscal.capture.rawfile import RawCaptureWriter

    path, start = sys.argv[1], int(sys.argv[2])
    w = (RawCaptureWriter.create(path, scan_header(), fsync="never") if start == 0
         else RawCaptureWriter.resume(path, expect=scan_header(), fsync="never"))
    for i in range(start, N):
        w.append(profile(i))
        print(i, flush=True)          # the parent knows what append() returned from
        time.sleep(0.001)
    w.finish()
    print("done", flush=True)
''')

ns: dict = {}
exec(SCAN, ns)


def run_until_killed(path, start, n_lines):
    """Start a capturing child, kill -9 it after it reported ``n_lines`` appends; return them."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(start)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    done = []
    try:
        for line in proc.stdout:
            done.append(int(line))
            if len(done) >= n_lines:
                os.kill(proc.pid, signal.SIGKILL)
                break
    finally:
        proc.stdout.close()
        rc = proc.wait(timeout=30)
        err = proc.stderr.read()
        proc.stderr.close()
    assert rc == -signal.SIGKILL, err
    return done


def test_kill_9_mid_scan_then_resume_loses_nothing(tmp_path):
    p = tmp_path / "scan.ulsraw"
    reported = run_until_killed(p, 0, 60)
    # every append that returned before the kill is in the file (the kernel has it), maybe one more
    s = summarize(p)
    assert s.header is not None and s.header.serial_number == "ULS100-SIM-0001"
    assert set(reported) <= s.indices and s.indices == set(range(s.n_profiles)) and not s.damaged
    # a second session, killed too, resumes where the first stopped
    w = RawCaptureWriter.resume(p, expect=ns["scan_header"]())
    start = w.next_index
    w.close()
    reported2 = run_until_killed(p, start, 50)
    assert reported2[0] == start
    # the last session completes the scan
    w = RawCaptureWriter.resume(p, expect=ns["scan_header"]())
    for i in w.missing():
        w.append(ns["profile"](i))
    w.finish()
    with warnings.catch_warnings():
        warnings.simplefilter("error", CaptureDamageWarning)
        stream = iter_profiles(p, chunk_profiles=64)
        got = [r for chunk in stream for r in chunk]
    assert [r.index for r in got] == list(range(N))                        # each exactly once, in order
    assert all(r.same_as(ns["profile"](r.index)) for r in got)
    sm = stream.summary
    assert sm.complete and sm.intact
    assert [e["kind"] for e in sm.events] == ["resume", "resume", "resume"]
    torn = sum(e["data"]["torn_bytes"] for e in sm.events)
    sidecars = sorted(tmp_path.glob("scan.ulsraw.torn-*"))
    assert sum(f.stat().st_size for f in sidecars) == torn                 # torn bytes were kept, not deleted
    assert np.all(np.diff([r.timestamp_us for r in got]) > 0)
