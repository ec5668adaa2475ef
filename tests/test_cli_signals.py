"""Signals and the command line's folders, from the review of the validation layer: a signal
deferred in an import never fires after the command ended, a command run from inside an import
still stops on Ctrl-C, SIGTERM is "terminated" whichever way ulscal was started, a folder named
like a built-in device does not break the defaults, and a failed run removes only its own folders."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from ulscal.cli.validate import BadArgumentError, check_path, removing_new_folder_on_failure


def test_a_signal_deferred_in_the_last_import_is_cancelled_and_reported(tmp_path):
    (tmp_path / "killer.py").write_text("import os, signal\nos.kill(os.getpid(), signal.SIGTERM)\n")
    drive = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(tmp_path)!r})
        from ulscal.cli import signals
        with signals.signals_as_interrupts(sys._getframe()):
            import killer                         # SIGTERM inside an import: deferred
        print("undelivered", signals.undelivered(), signals.received(), flush=True)
        time.sleep(0.3)                           # a re-send after the block would kill us here
        print("alive", flush=True)
    """)
    r = subprocess.run([sys.executable, "-c", drive], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (r.returncode, r.stderr)
    assert r.stdout.split() == ["undelivered", "True", str(int(signal.SIGTERM)), "alive"]


def _until(proc, text: str, timeout_s: float = 120.0) -> str:
    seen = ""
    t0 = time.monotonic()
    while text not in seen:
        ch = proc.stderr.read(1)
        assert ch, f"ended before {text!r}: {seen[-500:]}"
        seen += ch
        assert time.monotonic() - t0 < timeout_s, seen[-500:]
    return seen


def _signal_at_work(cmd, cwd, at_work: str, sig) -> tuple[int, str]:
    p = subprocess.Popen(cmd, cwd=cwd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                         env=dict(os.environ, PYTHONPATH=str(cwd) + os.pathsep + os.environ.get("PYTHONPATH", "")))
    try:
        _until(p, at_work)                                      # the command is at work
        p.send_signal(sig)
        rest = p.stderr.read()
        return p.wait(timeout=120), rest
    finally:
        if p.poll() is None:
            p.kill()


def test_ctrl_c_stops_a_command_run_from_inside_an_import(tmp_path):
    argv = ["sim", "scan", "--scene", "wall:1.0:15", "--sector-deg", "-20", "20", "--step-deg", "0.1", "--out", "s"]
    (tmp_path / "job.py").write_text(f"import sys\nfrom ulscal.cli.main import main\nsys.exit(main({argv!r}))\n")
    code, rest = _signal_at_work([sys.executable, "-c", "import job"], tmp_path, "rendering frames", signal.SIGINT)
    assert code == 130 and "interrupted" in rest.strip().splitlines()[-1], (code, rest[-300:])
    assert not (tmp_path / "s").exists()                        # its new folder is gone


def test_sigterm_is_terminated_under_python_dash_m_too(tmp_path):
    # under `python -m ulscal.cli.main` main.py is __main__: scan must still see the one Terminated
    from ulscal.calib.calfile import write_calibration
    from ulscal.scanner.device import load_device
    from ulscal.sim.synthetic import true_calibration

    write_calibration(tmp_path / "cal.json", true_calibration(load_device("uls100")))
    cmd = [sys.executable, "-m", "ulscal.cli.main", "scan", "--port", "sim", "--cal", "cal.json",
           "--sector=-20:20", "--step-deg", "0.018", "--out", "c.ulsraw", "--no-convert"]
    code, rest = _signal_at_work(cmd, tmp_path, "scanning:", signal.SIGTERM)
    last = rest.strip().splitlines()[-1]
    assert code == 143 and "terminated (SIGTERM)" in last and "resume" in last, (code, rest[-300:])
    assert (tmp_path / "c.ulsraw").is_file()                    # the capture is kept for the resume


def test_a_folder_named_like_a_built_in_device_does_not_hide_the_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "uls100").mkdir()
    (tmp_path / "test_jig").write_text("not json")
    check_path("--device", "uls100", "name-or-file", "device profile")          # a built-in name
    check_path("--jig", "test_jig", "name-or-file", "jig model")
    with pytest.raises(BadArgumentError, match="is a folder"):
        check_path("--device", "./uls100", "name-or-file", "device profile")   # a path: that folder
    with pytest.raises(BadArgumentError, match="no such file"):
        check_path("--device", "mine/uls.json", "name-or-file", "device profile")


def test_a_failed_run_removes_its_own_folder_never_a_neighbour(tmp_path):
    a, b = tmp_path / "runs" / "new" / "a", tmp_path / "runs" / "new" / "b"
    with removing_new_folder_on_failure(a):
        with pytest.raises(RuntimeError):
            with removing_new_folder_on_failure(b):             # a second run into the same new parents
                a.mkdir(parents=True, exist_ok=True)
                (a / "result.txt").write_text("kept")            # the first run's output, meanwhile
                b.mkdir(parents=True)
                (b / "half").write_text("x")
                raise RuntimeError("the second run fails")
    assert (a / "result.txt").read_text() == "kept" and not b.exists()
    c = tmp_path / "fresh" / "deep" / "c"
    with pytest.raises(KeyboardInterrupt):
        with removing_new_folder_on_failure(c):
            c.mkdir(parents=True)
            raise KeyboardInterrupt
    assert not (tmp_path / "fresh").exists()                    # its own empty parents go too
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "before.txt").write_text("mine")
    (existing / "old").mkdir()
    with pytest.raises(RuntimeError):
        with removing_new_folder_on_failure(existing):
            (existing / "half.png").write_text("x")                # what the failed run added
            (existing / "old" / "new.png").write_text("x")
            (existing / "rig").mkdir()
            (existing / "rig" / "laser_off.png").write_text("x")
            raise RuntimeError
    assert existing.is_dir() and sorted(p.relative_to(existing).as_posix() for p in existing.rglob("*")) == \
        ["before.txt", "old"] and (existing / "before.txt").read_text() == "mine"
    with removing_new_folder_on_failure(existing):               # a run that succeeds keeps what it wrote
        (existing / "done.txt").write_text("ok")
    assert (existing / "done.txt").is_file()
