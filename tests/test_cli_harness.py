"""The CLI harness: every subcommand of ``ulscal`` driven with generated bad arguments and bad files.

The subcommands are read from the argparse parser (`build_parser`), so a new one is covered
without touching this file; so are its options: every option that takes a value declares what it
takes with a `ulscal.cli.validate` type (`Number` with its range, `PathArg` with its role —
input file / folder, output file / folder, name or file, serial port —, `Spec`, `Text`) or with
``choices``, and `test_every_option_declares_what_it_takes` fails on one that does not.

A case is a command's base arguments (realistic inputs in a fresh temp folder: a calibration
file, a simulated scan folder, a cloud, a sonar recording …) with one or two arguments replaced by
bad ones that Hypothesis draws from the declarations: numbers 0 / negative / below or above the
range / NaN / ±inf / huge / not numbers; paths missing, a folder where a file is expected, a
file where a folder is expected, under a regular file, an output that is one of the inputs;
input files empty, truncated, garbage bytes, not UTF-8, invalid JSON, JSON of the wrong shape or
nested too deeply; unknown names and choices; bad specs. Each case runs in-process
(``main(argv)``, cwd the temp folder; fd 1 and 2 captured too, for libraries that print from C)
and must give

* exit code 2 (argparse's SystemExit(2) counts);
* one line on stderr, no traceback, naming the bad argument (its option or its value);
* nothing new in the temp folder (no output, no temp file, no empty folder);
* every file in it byte-identical (sha256 before / after);
* within `BUDGET_S` (a refusal takes milliseconds; longer means work started before the check:
  a command is never run with valid arguments only, so no case starts the long work, opens a
  serial device or serves on a port for longer than that).

Two passes per command, both deterministic: a sweep — every option with one value of each of its
kinds of bad value (and every bad content for the first option that reads each kind of input
file) — and a Hypothesis search (``derandomize=True``, no example database) for one or two bad
arguments at once, with values drawn from outside the declared ranges. SIGTERM and SIGINT are
checked in subprocesses (exit 143 / 130, one line, the new output folder removed), sent as soon
as ``ulscal`` has its handlers (while it imports) and while it renders. The figures (subcommands, cases, tracebacks, outputs left, inputs changed) are
printed at the end of the module and, with ``ULSCAL_CLI_HARNESS_FIGURES=FILE``, written there
as JSON (``benchmarks/cli_harness.py``).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ulscal.cli.main import build_parser, main
from ulscal.cli.validate import Number, PathArg, Spec, Text

ROOT = Path(__file__).resolve().parents[1]
BUDGET_S = 8.0
EXAMPLES_PER_COMMAND = 12
SURVEY = bool(os.environ.get("ULSCAL_HARNESS_SURVEY"))      # record problems instead of failing (for development)

FIGURES = {"subcommands": 0, "cases": 0, "sweep_cases": 0, "hypothesis_cases": 0, "signal_cases": 0,
           "tracebacks": 0, "outputs_left": 0, "inputs_changed": 0, "over_budget": 0, "wrong_exit": 0,
           "not_one_line": 0, "max_case_s": 0.0, "per_command": {}}
PROBLEMS: list = []
MESSAGES: list = []                                        # survey mode: every message, for review


# ----------------------------------------------------------------------------- the command tree
def command_tree(parser, path=()):
    """``(words, parser)`` of every leaf command, and the groups (``calibrate``, ``sim`` …) as
    ``(words, None)``."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield path, parser
        return
    if path:
        yield path, None
    for s in subs:
        seen = set()
        for name, p in s.choices.items():
            if id(p) not in seen:
                seen.add(id(p))
                yield from command_tree(p, (*path, name))


PARSER = build_parser()
LEAVES = {" ".join(w): p for w, p in command_tree(PARSER) if p is not None}
GROUPS = [" ".join(w) for w, p in command_tree(PARSER) if p is None]


def value_actions(parser):
    """The arguments of a command that take a value (not --help, not flags)."""
    return [a for a in parser._actions
            if not isinstance(a, (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction))
            and a.nargs != 0]


def nvalues(a) -> int:
    return a.nargs if isinstance(a.nargs, int) else 1


# ----------------------------------------------------------------------------- inputs
#: Template inputs by what a `PathArg` says it is; copied into every case's folder.
TEMPLATE_OF = {"calibration file": "cal.json", "capture file or scan folder": "scan_folder", "cloud file": "scan.ply",
               "recording": "rec.npz", "pose file": "poses.csv", "navigation file": "poses.csv", "map": "map.npz",
               "thresholds file": "thresholds.json", "metadata file": "meta.json", "folder of images": "images"}
#: The file suffix a bad replacement of a folder template gets.
FILE_SUFFIX = {"scan_folder": ".ulsraw", "images": ".png"}

#: Realistic base arguments; a command not listed gets one from its declarations (`generic_base`).
BASE = {
    "demo": ["--out", "demo_out"],
    "calibrate intrinsics": ["--images", "images", "--target", "chessboard:9x6:25mm", "--out", "cal_out.json",
                             "--no-progress"],
    "calibrate station": ["--sim", "--images", "station", "--out", "station_cal.json", "--no-progress"],
    "convert": ["scan_folder", "--cal", "cal.json", "--out", "cloud_out.ply", "--no-progress"],
    "sim scan": ["--scene", "wall:1.0:15", "--sector-deg", "-1", "1", "--step-deg", "1", "--out", "sim_out"],
    "sim boards": ["--views", "3", "--out", "boards_out"],
    "sim rig": ["--out", "rig_out"],
    "sim export-jig": ["test_jig", "--out", "jig_out.ply"],
    "sim msis": ["--revolutions", "0.1", "--out", "msis_out"],
    "report": ["scan.ply", "--jig", "test_jig", "--out", "report_out"],
    "scan": ["--port", "sim", "--sim-source", "synthetic", "--cal", "cal.json", "--sector=-1:1", "--step-deg", "1",
             "--out", "capture_out.ulsraw", "--no-progress"],
    "sim-device": ["--tcp", "0", "--source", "synthetic"],
    "msis info": ["rec.npz"],
    "msis image": ["rec.npz", "--out", "image_out.png"],
    "msis capture": ["--port", "sim", "--range-m", "10", "--beams", "5", "--out", "capture_out.msisraw",
                     "--no-progress"],
    "msis match": ["rec.npz", "--out", "match_out", "--no-png"],
    "msis localize": ["rec.npz", "--map", "map.npz", "--out", "localize_out"],
    "msis corners": ["rec.npz", "--out", "corners_out"],
    "sim-msis": ["--tcp", "0"],
    "water": ["--temperature-c", "10"],
}

#: Contents a bad input file gets (a truncated copy of its template is added per input).
BAD_CONTENTS = {
    "empty": b"",
    "garbage": bytes(range(256)) * 3,
    "not UTF-8": b'\xff\xfe{"schema": 1}',
    "invalid JSON": b'{"schema": "ulscal.calibration/1", "a": [1, 2',
    "a JSON list": b"[1, 2, 3]",
    "a JSON string": b'"text"',
    "a JSON object of the wrong shape": b'{"schema": 5, "serial_number": [], "intrinsics": "x", "features": 3}',
    "JSON nested too deeply": b"[" * 100_000 + b"]" * 100_000,
    "JSON with NaN": b'{"schema": NaN, "x": Infinity}',
}


def _write_templates(d: Path) -> None:
    import cv2

    from ulscal.calib.calfile import write_calibration
    from ulscal.io.clouds import write_cloud
    from ulscal.msis.beams import Beams, SonarInfo
    from ulscal.msis.likelihood import LikelihoodField
    from ulscal.scanner.device import load_device
    from ulscal.sim.synthetic import true_calibration

    write_calibration(d / "cal.json", true_calibration(load_device("uls100")))
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main(["sim", "scan", "--scene", "wall:1.0:15", "--sector-deg", "-1", "1", "--step-deg", "1",
                     "--out", str(d / "scan_folder")]) == 0
    rng = np.random.default_rng(0)
    write_cloud(d / "scan.ply", {"xyz": rng.normal([0.8, 0, 0], 0.1, (3000, 3))})
    n, bins = 240, 64
    inten = rng.integers(0, 40, size=(n, bins)).astype(np.uint8)
    Beams(time_s=100.0 + 0.05 * np.arange(n), head_angle_rad=np.mod(np.radians(10.0 + 3.0 * np.arange(n)), 2 * np.pi),
          intensity=inten, n_bins=bins, range_m=bins * 0.1, bin_length_m=0.1, db_low=0.0, db_span=80.0, gain=0.5,
          ad_interval_s=float("nan"), info=SonarInfo(model="test")).save(d / "rec.npz")
    (d / "poses.csv").write_text("time_s,x_m,y_m,theta_rad\n100.0,0.0,0.0,0.0\n105.0,0.5,0.0,0.1\n"
                                 "112.0,1.0,0.25,0.2\n")
    LikelihoodField(f=np.full((40, 40), 0.5, np.float32), resolution_m=0.2, x_max_m=4.0, y_min_m=-4.0,
                    x_world_frame=np.zeros(3), time_s=100.0).save(d / "map.npz")
    (d / "thresholds.json").write_text('{"rms_px_max": 0.5}')
    (d / "meta.json").write_text(json.dumps({"schema": "ulscal.cloudmeta/1", "device_serial": "X"}))
    (d / "images").mkdir()
    for k in range(2):
        cv2.imwrite(str(d / "images" / f"view_{k:03d}.png"), rng.integers(0, 255, (48, 64), dtype=np.uint8))
    (d / "input.dat").write_bytes(b"an input of a kind the harness has no template for\n")
    (d / "adir").mkdir()                                  # a folder where a file is expected
    (d / "afile.txt").write_text("a regular file\n")      # a file where a folder is expected


@pytest.fixture(scope="module")
def templates(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_harness_templates")
    _write_templates(d)
    return d


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("cli_harness_cases")


# ----------------------------------------------------------------------------- one case
@dataclass
class Mutation:
    """One argument replaced: ``dest`` ← ``values``; ``files``/``dirs`` to create first; the
    message must contain one of ``needles``."""

    dest: str
    values: list
    what: str
    needles: tuple
    files: dict = field(default_factory=dict)
    dirs: tuple = ()


class CaseTimeout(BaseException):
    """The case ran longer than `BUDGET_S`."""


def _alarm(signum, frame):
    raise CaseTimeout()


def _snapshot(d: Path) -> dict:
    out = {}
    for root, dirs, files in os.walk(d):
        for name in dirs:
            out[os.path.relpath(os.path.join(root, name), d) + "/"] = None
        for name in files:
            p = os.path.join(root, name)
            with open(p, "rb") as f:
                out[os.path.relpath(p, d)] = hashlib.sha256(f.read()).hexdigest()
    return out


@contextlib.contextmanager
def _captured_fds():
    """fd 1 and 2 into temp files (libraries that print from C); yields a dict filled on exit."""
    got = {}
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    files = {fd: tempfile.TemporaryFile() for fd in (1, 2)}
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        for fd in (1, 2):
            os.dup2(files[fd].fileno(), fd)
        yield got
    finally:
        for fd in (1, 2):
            os.dup2(saved[fd], fd)
            os.close(saved[fd])
            files[fd].seek(0)
            got[fd] = files[fd].read().decode("utf-8", "replace")
            files[fd].close()


@dataclass
class Outcome:
    argv: list
    rc: object = None
    err: str = ""
    exc: str | None = None
    seconds: float = 0.0
    left: list = field(default_factory=list)
    changed: list = field(default_factory=list)


def run_case(argv, case_dir: Path) -> Outcome:
    """``main(argv)`` in ``case_dir`` (its cwd), with the signal handlers restored after."""
    before = _snapshot(case_dir)
    o = Outcome(list(argv))
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGALRM)}
    cwd = os.getcwd()
    err = io.StringIO()
    t0 = time.perf_counter()
    try:
        os.chdir(case_dir)
        signal.signal(signal.SIGALRM, _alarm)
        with _captured_fds() as fds:
            signal.setitimer(signal.ITIMER_REAL, BUDGET_S)
            try:
                with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                    try:
                        o.rc = main(list(argv))
                    except SystemExit as e:
                        o.rc = e.code if isinstance(e.code, int) else (1 if e.code else 0)
                        if e.code is not None and not isinstance(e.code, int):
                            err.write(f"{e.code}\n")
            except CaseTimeout:
                o.rc = "timeout"
            except BaseException as e:          # noqa: BLE001 — a traceback is what the harness looks for
                o.rc = "exception"
                o.exc = "".join(traceback.format_exception(type(e), e, e.__traceback__)[-3:])
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
    finally:
        o.seconds = time.perf_counter() - t0
        os.chdir(cwd)
        for s, h in handlers.items():
            signal.signal(s, h)
    o.err = err.getvalue() + fds.get(2, "")
    after = _snapshot(case_dir)
    o.left = sorted(set(after) - set(before))
    o.changed = sorted(k for k in before if k in after and before[k] != after[k]) + sorted(set(before) - set(after))
    return o


def problems(o: Outcome, needles) -> list:
    lines = [ln for ln in o.err.splitlines() if ln.strip()]
    p = []
    if o.exc is not None or "Traceback" in o.err:
        p.append(f"traceback: {o.exc or o.err[-600:]}")
    if o.rc == "timeout":
        p.append(f"still running after {BUDGET_S} s: work started before the bad argument was refused")
    elif o.rc != 2:
        p.append(f"exit code {o.rc}, not 2")
    if len(lines) != 1:
        p.append(f"{len(lines)} lines on stderr, not 1: {o.err[-600:]!r}")
    elif needles and not any(n in lines[0] for n in needles):
        p.append(f"the message names none of {needles}: {lines[0]!r}")
    if o.left:
        p.append(f"left behind: {o.left[:6]}")
    if o.changed:
        p.append(f"inputs changed: {o.changed[:6]}")
    return p


def record(command: str, kind: str, o: Outcome, found: list) -> None:
    F = FIGURES
    F["cases"] += 1
    F[f"{kind}_cases"] += 1
    F["per_command"][command] = F["per_command"].get(command, 0) + 1
    F["tracebacks"] += o.exc is not None or "Traceback" in o.err
    F["outputs_left"] += bool(o.left)
    F["inputs_changed"] += bool(o.changed)
    F["over_budget"] += o.rc == "timeout"
    F["wrong_exit"] += o.rc != 2
    F["not_one_line"] += len([ln for ln in o.err.splitlines() if ln.strip()]) != 1
    F["max_case_s"] = max(F["max_case_s"], round(o.seconds, 3))
    F.setdefault("seconds_per_command", {})
    F["seconds_per_command"][command] = round(F["seconds_per_command"].get(command, 0.0) + o.seconds, 2)
    if found:
        PROBLEMS.append({"command": command, "argv": o.argv, "problems": found})
    if SURVEY:
        MESSAGES.append({"command": command, "argv": o.argv, "rc": o.rc, "err": o.err.strip()[-300:]})


# ----------------------------------------------------------------------------- base arguments
def _by_option(parser):
    return {o: a for a in value_actions(parser) for o in a.option_strings}


def parse_base(parser, tokens) -> dict:
    """``dest → argv tokens`` of a base argument list (values of an option with it; flags under
    their own option string)."""
    opts = _by_option(parser)
    flags = {o for a in parser._actions if a.nargs == 0 for o in a.option_strings}
    positionals = [a for a in value_actions(parser) if not a.option_strings]
    items, i = {}, 0
    while i < len(tokens):
        t = tokens[i]
        if t in flags:
            items[t] = [t]
            i += 1
        elif t.startswith("--"):
            name, eq, _ = t.partition("=")
            a = opts[name]
            n = 0 if eq else nvalues(a)
            items[a.dest] = tokens[i:i + 1 + n]
            i += 1 + n
        else:
            a = positionals.pop(0)
            items[a.dest] = [t]
            i += 1
    return items


def _valid_value(a, role_template) -> str:
    t = a.type
    if a.choices:
        return str(list(a.choices)[0])
    if isinstance(t, PathArg):
        if t.role.startswith("in-"):
            return role_template(t)
        return {"out-file": f"out_{a.dest}.out", "out-dir": f"out_{a.dest}", "dir": f"dir_{a.dest}",
                "port": "sim", "name-or-file": str(a.default or "uls100")}[t.role]
    if isinstance(t, Number):
        for v in (1, 0, t.lo, t.hi):
            if v is not None and t.contains(v):
                return str(v)
        return str(t.lo + 1)
    if isinstance(t, Spec):
        return t.example or "x"
    return "x"


def generic_base(parser, role_template) -> list:
    """Base arguments from the declarations: every required argument with a valid value."""
    argv = []
    for a in value_actions(parser):
        if a.required:
            vals = [_valid_value(a, role_template)] * nvalues(a)
            argv += (vals if not a.option_strings else [a.option_strings[0], *vals])
    return argv


def _template_for(t: PathArg) -> str:
    return TEMPLATE_OF.get(t.what, "input.dat" if t.role != "in-dir" else "adir")


def base_items(command: str, parser) -> dict:
    return parse_base(parser, BASE.get(command) or generic_base(parser, _template_for))


def render(parser, items: dict) -> list:
    """argv tokens of ``items`` (positionals in order, then the options)."""
    pos = [a.dest for a in value_actions(parser) if not a.option_strings]
    argv = []
    for dest in pos:
        argv += items.get(dest, [])
    for dest, toks in items.items():
        if dest not in pos:
            argv += toks
    return argv


def tokens_for(a, values) -> list:
    if not a.option_strings:
        return list(values)
    if len(values) == 1:
        return [f"{a.option_strings[0]}={values[0]}"]        # '=': a value may start with '-'
    return [a.option_strings[0], *values]


def input_files(items: dict, parser) -> list:
    """The base's input files (for "an output that is one of the inputs")."""
    out = []
    for a in value_actions(parser):
        if isinstance(a.type, PathArg) and a.type.role in ("in-file", "in-any") and a.dest in items:
            v = items[a.dest][-1].partition("=")[2] or items[a.dest][-1]
            if "." in Path(v).name and not v.endswith("_folder"):
                out.append(v)
    return out


# ----------------------------------------------------------------------------- bad values
GENERIC_NUMBERS = ["nan", "inf", "-inf", "1e999", "NaN", "-1e999", "abc", "", "0x10", "1,5"]
SPEC_GARBAGE = ["", "garbage", ":", "::", ",", "nan", "nan:nan", "1e999:1e999", "nan,nan,nan", "1:2:3:4:5"]


@dataclass
class Kind:
    """A kind of bad value of one argument: fixed ``examples`` (for the sweep) and a ``strategy``
    (for Hypothesis), both of ``(value, what, files, dirs, needles)``."""

    examples: list
    strategy: object


def _refused(t, text) -> bool:
    try:
        t(text)
    except (argparse.ArgumentTypeError, ValueError, TypeError):
        return True
    return False


def number_kinds(t: Number) -> dict:
    """Kinds of bad number → (texts, strategy of texts), every one refused by the declaration."""
    bad = (lambda s: _refused(t, s))
    kinds = {"not a number / not finite": (GENERIC_NUMBERS + (["1.5", "1e3"] if t.kind is int else []),
                                           None)}
    if t.lo is not None:
        near = t.lo - 1 if t.kind is int else (t.lo if t.lo_open else t.lo - max(1.0, abs(t.lo)) * 1e-6)
        kinds["below the range"] = ([repr(near), "-1e300" if t.kind is float else str(-10**30)],
                                    (st.integers(max_value=t.lo - 1) if t.kind is int else
                                     st.floats(max_value=t.lo, allow_nan=False, allow_infinity=False)).map(repr))
    if t.hi is not None:
        near = t.hi + 1 if t.kind is int else (t.hi if t.hi_open else t.hi + max(1.0, abs(t.hi)) * 1e-6)
        kinds["above the range"] = ([repr(near), "1e300" if t.kind is float else str(10**30)],
                                    (st.integers(min_value=t.hi + 1) if t.kind is int else
                                     st.floats(min_value=t.hi, allow_nan=False, allow_infinity=False)).map(repr))
    out = {}
    for k, (examples, strategy) in kinds.items():
        examples = [e for e in examples if bad(e)]
        strategy = st.sampled_from(examples) if strategy is None else st.one_of(st.sampled_from(examples),
                                                                               strategy.filter(bad))
        out[k] = (examples, strategy)
    return out


def path_kinds(a, t: PathArg, base_value: str, inputs: list) -> dict:
    """Kinds of bad path → (examples, strategy) of (value, what, files, dirs, needles)."""
    suffix = Path(base_value).suffix or FILE_SUFFIX.get(base_value, ".json")
    names = tuple(a.option_strings)

    def m(value, what, files=None, dirs=()):
        return (value, what, files or {}, dirs, names + (Path(value).name or value,))

    def one(*args):
        x = m(*args)
        return ([x], st.just(x))

    kinds = {}
    if t.role in ("in-file", "in-any", "in-dir"):
        kinds["missing"] = one(f"missing{suffix}", "missing")
        kinds["under a regular file"] = one(f"afile.txt/x{suffix}", "under a file")
    if t.role == "in-file":
        kinds["a folder"] = one("adir", "a folder where a file is expected")
    if t.role == "in-dir":
        kinds["a file"] = one("afile.txt", "a file where a folder is expected")
    if t.role in ("in-file", "in-any", "name-or-file"):
        bad = f"bad{suffix if t.role != 'name-or-file' else '.json'}"
        contents = {**BAD_CONTENTS, "truncated": None}                    # None: half the template
        examples = [m(bad, f"a file: {k}", {bad: contents[k]}) for k in sorted(contents)]
        kinds["a bad file"] = (examples, st.one_of(st.sampled_from(examples), st.binary(min_size=1, max_size=64).map(
            lambda b: m(bad, "a file of random bytes", {bad: b}))))
    if t.role in ("in-dir", "in-any"):
        first = {"scan_folder": "manifest.json", "images": "view_000.png"}.get(base_value, "x.dat")
        examples = [m("bad_dir", f"a folder holding {k or 'nothing'}",
                      {f"bad_dir/{first}": BAD_CONTENTS[k]} if k else {}, ("bad_dir",))
                    for k in ("", "a JSON list", "garbage", "invalid JSON", "a JSON object of the wrong shape")]
        kinds["a bad folder"] = (examples, st.sampled_from(examples))
    if t.role == "out-file":
        kinds["folder missing"] = one(f"nodir/x{suffix}", "in a missing folder")
        kinds["under a regular file"] = one(f"afile.txt/x{suffix}", "under a file")
        kinds["a folder"] = one("adir", "a folder")
    if t.role in ("out-dir", "dir"):
        kinds["a file"] = one("afile.txt", "a file")
        kinds["under a regular file"] = one("afile.txt/sub", "under a file")
    if t.role in ("out-file", "out-dir", "dir") and inputs:
        examples = [m(v, "one of the inputs") for v in inputs]
        kinds["one of the inputs"] = (examples, st.sampled_from(examples))
    if t.role == "name-or-file":
        kinds["unknown name"] = one("no_such_name_xyz", "an unknown name")
        kinds["missing file"] = one("missing.json", "a missing file")
        kinds["a folder"] = one("adir", "a folder")
        kinds["under a regular file"] = one("afile.txt/x.json", "under a file")
    if t.role == "port":
        kinds["missing device"] = one("./no-such-tty", "a missing device")
        kinds["a regular file"] = one("afile.txt", "a regular file")
        kinds["a folder"] = one("adir", "a folder")
        kinds["under a regular file"] = one("afile.txt/tty", "under a file")
    return kinds


def kinds_of(a, base: dict, inputs: list) -> dict:
    """Every kind of bad value of argument ``a`` → `Kind`."""
    t = a.type
    names = tuple(a.option_strings) or tuple(x for x in (a.metavar, a.dest) if x)    # a positional: its name
    if isinstance(t, PathArg):
        toks = base.get(a.dest) or [""]
        base_value = toks[-1].partition("=")[2] or toks[-1]
        if t.role.startswith("in-") and not base_value:
            base_value = _template_for(t)
        return {k: Kind(*v) for k, v in path_kinds(a, t, base_value, inputs).items()}

    def texts(examples, strategy, what):
        wrap = (lambda v: (v, what, {}, (), names + ((v,) if v else ())))
        return Kind([wrap(v) for v in examples], strategy.map(wrap))

    if a.choices:
        choices = {str(c) for c in a.choices}
        bad = [v for v in ("no-such-choice", "", "3") if v not in choices]
        return {"not a choice": texts(bad, st.sampled_from(bad), "not a choice")}
    if isinstance(t, Number):
        return {k: texts(ex, strat, k) for k, (ex, strat) in number_kinds(t).items()}
    if isinstance(t, Spec):
        strat = st.sampled_from(SPEC_GARBAGE)
        if t.parse is not None:
            strat = st.one_of(strat, st.text(max_size=8).filter(lambda s: _refused(t, s)))
        return {"bad spec": texts(SPEC_GARBAGE, strat, "a bad spec")}
    if isinstance(t, Text):
        return {"empty text": texts([""], st.just(""), "empty")}
    return {}


@dataclass
class Command:
    name: str
    parser: argparse.ArgumentParser
    base: dict
    inputs: list
    kinds: dict                          # dest → {kind: strategy}
    actions: dict                        # dest → action


def command(name: str) -> Command:
    p = LEAVES[name]
    base = base_items(name, p)
    inputs = input_files(base, p)
    acts = {a.dest: a for a in value_actions(p)}
    kinds = {d: k for d, a in acts.items() if (k := kinds_of(a, base, inputs))}
    return Command(name, p, base, inputs, kinds, acts)


def mutation_from(cmd: Command, dest: str, drawn, draw_other=None) -> Mutation:
    value, what, files, dirs, needles = drawn
    a = cmd.actions[dest]
    n = nvalues(a)
    if n == 1:
        values = [value]
    else:                                  # nargs=2: the bad value beside a valid one
        ok = (cmd.base.get(dest) or [a.option_strings[0], *["1"] * n])[1:]
        values = [value, *ok[1:]] if not draw_other else [*ok[:-1], value]
    return Mutation(dest, values, f"{dest}: {what}", tuple(x for x in needles if x), files, dirs)


def apply(cmd: Command, muts, templates: Path, case_dir: Path) -> list:
    """Fill ``case_dir`` (the templates the arguments name, the mutations' files) and return the argv."""
    items = dict(cmd.base)
    for m in muts:
        for d in m.dirs:
            (case_dir / d).mkdir(parents=True, exist_ok=True)
        for name, content in m.files.items():
            if content is None:                                  # truncated template, cut inside a line
                src = _template_bytes(cmd, m.dest, templates)
                cut = max(1, len(src) // 2)
                while cut < len(src) - 1 and (src[cut - 1:cut + 1].strip(b"\r\n") != src[cut - 1:cut + 1]):
                    cut += 1
                content = src[:cut]
            (case_dir / name).parent.mkdir(parents=True, exist_ok=True)
            (case_dir / name).write_bytes(content)
        items[m.dest] = tokens_for(cmd.actions[m.dest], m.values)
    argv = [*cmd.name.split(), *render(cmd.parser, items)]
    named = {Path(t.partition("=")[2] or t).parts[0] for t in argv if t.partition("=")[2] or t}
    for item in templates.iterdir():
        if item.name in named | {"adir", "afile.txt"} and not (case_dir / item.name).exists():
            (shutil.copytree if item.is_dir() else shutil.copy2)(item, case_dir / item.name)
    return argv


def _template_bytes(cmd: Command, dest: str, templates: Path) -> bytes:
    a = cmd.actions[dest]
    base_value = (cmd.base.get(dest) or [""])[-1]
    base_value = base_value.partition("=")[2] or base_value
    p = templates / (base_value or _template_for(a.type))
    if p.is_dir():
        p = next((f for f in sorted(p.rglob("*")) if f.is_file()), templates / "afile.txt")
    elif not p.is_file():
        p = templates / ("cal.json" if a.type.role == "name-or-file" else "afile.txt")
    return p.read_bytes()


def run_mutations(cmd: Command, muts, templates: Path, workdir: Path, kind: str) -> list:
    case_dir = Path(tempfile.mkdtemp(prefix="case-", dir=workdir))
    try:
        argv = apply(cmd, muts, templates, case_dir)
        o = run_case(argv, case_dir)
        found = problems(o, tuple(n for m in muts for n in m.needles))
        record(cmd.name, kind, o, [f"[{'; '.join(m.what for m in muts)}] {p}" for p in found])
        return found
    finally:
        shutil.rmtree(case_dir, ignore_errors=True)


# ----------------------------------------------------------------------------- the tests
def test_every_subcommand_is_found_and_has_a_base():
    assert {"demo", "convert", "report", "scan", "sim scan", "sim msis", "msis corners", "water"} <= set(LEAVES)
    assert set(GROUPS) >= {"calibrate", "sim", "msis"}
    FIGURES["subcommands"] = len(LEAVES)
    for name, p in LEAVES.items():                 # a command not in BASE gets one from its declarations,
        assert render(p, base_items(name, p)), name
        PARSER.parse_args([*name.split(), *generic_base(p, _template_for)])     # which parses


def test_every_option_declares_what_it_takes():
    """So that a new option gets bad values generated (and is range-checked): a validate type or choices."""
    undeclared = [f"{name} {a.option_strings[0] if a.option_strings else a.dest}"
                  for name, p in LEAVES.items() for a in value_actions(p)
                  if not a.choices and not isinstance(a.type, (Number, PathArg, Spec, Text))]
    assert not undeclared, f"options without a ulscal.cli.validate type or choices: {undeclared}"


@pytest.mark.parametrize("group", GROUPS)
def test_a_group_without_its_stage_is_a_one_line_usage_error(group, workdir):
    case_dir = Path(tempfile.mkdtemp(prefix="group-", dir=workdir))
    o = run_case(group.split(), case_dir)
    found = problems(o, (group.split()[-1],))
    record(group, "sweep", o, found)
    assert SURVEY or not found, found


#: `what`s of input files already given every bad content (the sweep gives the others one each).
SWEPT_IN_FULL: set = set()


@pytest.mark.parametrize("name", sorted(LEAVES))
def test_sweep_every_option_with_every_kind_of_bad_value(name, templates, workdir):
    """Each option of the command with one value of each of its kinds of bad value (the examples
    taken in turn from option to option); the first option that reads a kind of input file gets
    every bad content."""
    cmd = command(name)
    found = []
    for i, (dest, kinds) in enumerate(cmd.kinds.items()):
        what = getattr(cmd.actions[dest].type, "what", None)
        full = isinstance(cmd.actions[dest].type, PathArg) and what not in SWEPT_IN_FULL
        SWEPT_IN_FULL.add(what)
        for kind, k in kinds.items():
            every = full and kind in ("a bad file", "a bad folder")
            chosen = k.examples if every else [k.examples[i % len(k.examples)]]
            for drawn in chosen:
                found += run_mutations(cmd, [mutation_from(cmd, dest, drawn)], templates, workdir, "sweep")
    assert SURVEY or not found, "\n".join(found[:20])


@st.composite
def bad_cases(draw, cmd: Command):
    k = draw(st.integers(1, min(2, len(cmd.kinds))))
    dests = draw(st.lists(st.sampled_from(sorted(cmd.kinds)), min_size=k, max_size=k, unique=True))
    muts = []
    for dest in dests:
        kinds = cmd.kinds[dest]
        kind = draw(st.sampled_from(sorted(kinds)))
        muts.append(mutation_from(cmd, dest, draw(kinds[kind].strategy), draw(st.booleans())))
    return muts


@pytest.mark.parametrize("name", sorted(LEAVES))
def test_hypothesis_bad_arguments_are_refused_cleanly(name, templates, workdir):
    cmd = command(name)

    @settings(max_examples=EXAMPLES_PER_COMMAND, derandomize=True, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(bad_cases(cmd))
    def case(muts):
        found = run_mutations(cmd, muts, templates, workdir, "hypothesis")
        assert SURVEY or not found, "\n".join(found)

    case()


# ----------------------------------------------------------------------------- signals
def _spawn(args, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "ULSCAL_WORKERS": "1"}
    return subprocess.Popen([sys.executable, "-m", "ulscal.cli.main", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


#: (signal, seconds after ulscal's handlers are in place): at once is while it imports its modules.
SIGNAL_CASES = [(signal.SIGTERM, 0.0), (signal.SIGTERM, 3.0), (signal.SIGINT, 0.0), (signal.SIGINT, 3.0)]


def _handlers_installed(pid: int, timeout_s: float = 20.0) -> float:
    """Wait until process ``pid`` catches SIGTERM (``main`` has installed its handlers: before, the
    signal would kill it with no Python code run); the time it happened."""
    status = Path(f"/proc/{pid}/status")
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            caught = next(int(ln.split()[1], 16) for ln in status.read_text().splitlines() if ln.startswith("SigCgt:"))
        except (OSError, StopIteration):
            caught = None
        if caught is None and not status.parent.exists():
            break
        if caught is not None and caught >> (signal.SIGTERM - 1) & 1:
            break
        time.sleep(0.002)
    return time.monotonic()


def test_a_signal_ends_a_command_with_its_exit_code_one_line_and_nothing_left(tmp_path):
    """SIGTERM is handled like Ctrl-C from the start (while ulscal imports its modules, and while it
    renders): exit 143 / 130, one line, the folder the command created removed. The runs go at once."""
    runs = []
    for k, (sig, delay_s) in enumerate(SIGNAL_CASES):
        d = tmp_path / f"run{k}"
        d.mkdir()
        runs.append((sig, delay_s, d, _spawn(["sim", "scan", "--scene", "wall:1.0:15", "--sector-deg", "-20", "20",
                                              "--step-deg", "0.1", "--out", "s"], d)))
    ready = {id(proc): _handlers_installed(proc.pid) for _, _, _, proc in runs}
    for sig, delay_s, _, proc in sorted(runs, key=lambda r: r[1]):
        time.sleep(max(0.0, ready[id(proc)] + delay_s - time.monotonic()))
        proc.send_signal(sig)
    found = []
    for sig, delay_s, d, proc in runs:
        try:
            _, err = proc.communicate(timeout=30)
        finally:
            proc.kill()
        code, word = (143, "terminated (SIGTERM)") if sig == signal.SIGTERM else (130, "interrupted")
        lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and "rendering frames" not in ln]
        left = sorted(p.name for p in d.iterdir())
        what = f"{sig.name} after {delay_s} s"
        if proc.returncode != code:
            found.append(f"{what}: exit code {proc.returncode}, not {code}")
        if lines != [f"ulscal: {word}"]:
            found.append(f"{what}: stderr {lines!r}, not the one line 'ulscal: {word}'")
        if left:
            found.append(f"{what}: left behind {left}")
        FIGURES["cases"] += 1
        FIGURES["signal_cases"] += 1
        FIGURES["tracebacks"] += "Traceback" in err
        FIGURES["outputs_left"] += bool(left)
    if found:
        PROBLEMS.append({"command": "sim scan", "argv": ["<signals>"], "problems": found})
    assert SURVEY or not found, found


# ----------------------------------------------------------------------------- the figures
@pytest.fixture(scope="module", autouse=True)
def figures(request):
    t0 = time.perf_counter()
    yield
    F = dict(FIGURES, seconds=round(time.perf_counter() - t0, 1), problems=len(PROBLEMS))
    F["subcommands"] = len(LEAVES)
    line = (f"cli harness: {F['subcommands']} subcommands (+{len(GROUPS)} groups), {F['cases']} cases "
            f"({F['sweep_cases']} sweep, {F['hypothesis_cases']} Hypothesis, {F['signal_cases']} signal), "
            f"{F['tracebacks']} tracebacks, {F['outputs_left']} outputs left behind, {F['inputs_changed']} inputs "
            f"changed, {F['problems']} problems, {F['seconds']} s")
    cap = request.config.pluginmanager.get_plugin("capturemanager")
    with cap.global_and_fixture_disabled() if cap is not None else contextlib.nullcontext():
        print(f"\n{line}")                    # shown without -s
    path = os.environ.get("ULSCAL_CLI_HARNESS_FIGURES")
    if path:
        Path(path).write_text(json.dumps({**F, "problem_list": PROBLEMS, **({"messages": MESSAGES} if SURVEY else {})},
                                         indent=1, default=str))
