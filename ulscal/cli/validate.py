"""The command line's input validation: argparse types that check every value before a command
starts work, and the path checks `ulscal.cli.main` runs on every command before it dispatches.

Every option that takes a value declares what it takes (the CLI harness,
tests/test_cli_harness.py, reads these declarations to generate bad arguments, and fails on an
option that declares nothing):

`Number`
    a finite int or float in a range (NaN, ±inf, text and out-of-range values are refused by
    argparse: exit 2, one line naming the option and the range);
`PathArg`
    a path with a role — an input file, folder or either, an output file or folder, a built-in
    name or a file, a serial port — checked by `check_paths` before the command runs: an input
    that is missing or a folder where a file is expected, an output whose folder is missing, is
    a file, or that is a folder where a file is expected, a path under a regular file, an
    output that is one of the inputs (`ulscal.io.files.OverwritesInputError`), a JSON input
    that is not a JSON object (unreadable, not UTF-8, invalid, nested too deeply, a list …);
    a serial port the command checks itself, last, just before it opens it (`check_port`);
`Spec`
    a small grammar (``A:B``, ``X,Y,DEG`` …), parsed at once where a parser is given;
`Text`
    free text (a serial number, a topic): only refused when empty.

Errors found after parsing are `BadArgumentError` (an `ulscal.errors.UlscalError`): exit 2 and
a one-line message.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import stat
from pathlib import Path

from ulscal.errors import UlscalError

__all__ = ["BadArgumentError", "Number", "PathArg", "Spec", "Text", "FINITE", "POSITIVE", "NONNEG", "COUNT",
           "NONNEG_INT", "SEED", "TCP_PORT", "ANGLE_STEP", "angle_pair", "number_tuple", "add_serve_options",
           "check_paths", "check_port", "read_json_object", "reading", "naming", "check_motor_step",
           "removing_new_folder_on_failure"]


class BadArgumentError(UlscalError, ValueError):
    """A command-line argument is unusable (a path of the wrong kind, a file that cannot be read,
    a value that contradicts another one)."""


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


class Number:
    """argparse ``type=``: a finite number of ``kind`` (int or float) in ``[lo, hi]`` (either
    bound optional; ``lo_open``/``hi_open`` exclude it). ``words`` are accepted as such
    (lower-cased), e.g. ``("auto",)``."""

    def __init__(self, kind=float, lo=None, hi=None, *, lo_open: bool = False, hi_open: bool = False, words=()):
        self.kind, self.lo, self.hi, self.lo_open, self.hi_open = kind, lo, hi, lo_open, hi_open
        self.words = tuple(words)
        self.__name__ = "integer" if kind is int else "number"       # argparse's fallback message

    def describe(self) -> str:
        noun = "an integer" if self.kind is int else "a finite number"
        lo, hi = self.lo, self.hi
        if lo is not None and hi is not None:
            if self.kind is int:
                rng = f"in {lo}..{hi}"
            else:
                rng = f"in {'(' if self.lo_open else '['}{_fmt(lo)}, {_fmt(hi)}{')' if self.hi_open else ']'}"
        elif lo is not None:
            rng = f"{'>' if self.lo_open else '≥'} {_fmt(lo)}"
        elif hi is not None:
            rng = f"{'<' if self.hi_open else '≤'} {_fmt(hi)}"
        else:
            rng = ""
        words = "".join(f" or '{w}'" for w in self.words)
        return f"{noun}{' ' + rng if rng else ''}{words}"

    def contains(self, v) -> bool:
        """``v`` lies in the range (and is finite)."""
        if not math.isfinite(v):
            return False
        if self.lo is not None and (v < self.lo or (self.lo_open and v == self.lo)):
            return False
        return not (self.hi is not None and (v > self.hi or (self.hi_open and v == self.hi)))

    def __call__(self, text):
        t = str(text).strip()
        if t.lower() in self.words:
            return t.lower()
        try:
            v = self.kind(t)
        except (ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"expected {self.describe()}; got {text!r}") from None
        if not self.contains(v):
            raise argparse.ArgumentTypeError(f"expected {self.describe()}; got {text!r}")
        return v

    def __repr__(self) -> str:
        return f"Number({self.describe()})"


FINITE = Number(float)
POSITIVE = Number(float, 0.0, lo_open=True)
NONNEG = Number(float, 0.0)
COUNT = Number(int, 1)
NONNEG_INT = Number(int, 0)
SEED = Number(int, 0, 2**32 - 1)
TCP_PORT = Number(int, 0, 65535)
ANGLE_STEP = Number(float, 0.0, 360.0, lo_open=True)


class Spec:
    """argparse ``type=``: text in a small grammar, described by ``what`` (e.g. ``"A:B in
    degrees"``). With ``parse`` (a function of the text that raises ValueError or an
    `UlscalError` on bad text) it is parsed at once: the parsed value is the argument's
    value, or the text itself with ``keep_text``. Without, the command parses it before work."""

    def __init__(self, what: str, parse=None, *, keep_text: bool = False, example: str | None = None):
        self.what, self.parse, self.keep_text, self.example = what, parse, keep_text, example
        self.__name__ = "spec"

    def __call__(self, text):
        if not str(text).strip():
            raise argparse.ArgumentTypeError(f"expected {self.what}; got an empty string")
        if self.parse is None:
            return text
        try:
            value = self.parse(text)
        except (ValueError, UlscalError) as e:
            raise argparse.ArgumentTypeError(str(e) if isinstance(e, UlscalError) else
                                             f"expected {self.what}; got {text!r}") from None
        return text if self.keep_text else value

    def __repr__(self) -> str:
        return f"Spec({self.what})"


class Text:
    """argparse ``type=``: free text (a serial number, a topic name …), refused only when empty."""

    __name__ = "text"

    def __init__(self, what: str = "text"):
        self.what = what

    def __call__(self, text):
        if not str(text).strip():
            raise argparse.ArgumentTypeError(f"expected {self.what}; got an empty string")
        return text

    def __repr__(self) -> str:
        return f"Text({self.what})"


def number_tuple(n: int, sep: str, what: str, *, radians_last: bool = False):
    """A `Spec` of ``n`` finite numbers separated by ``sep`` (e.g. ``X,Y,DEG``), parsed into a
    tuple; with ``radians_last`` the last one, degrees, is returned in radians."""
    def parse(text):
        vals = tuple(float(v) for v in str(text).split(sep))
        if len(vals) != n or not all(math.isfinite(v) for v in vals):
            raise ValueError(text)
        return (*vals[:-1], math.radians(vals[-1])) if radians_last else vals

    return Spec(what, parse, example=sep.join(["1"] * n))


def angle_pair(what: str = "A:B in degrees, e.g. -85:85"):
    """`Spec` of two finite angles ``A:B`` (returns a tuple of floats)."""
    return number_tuple(2, ":", what)


def add_serve_options(p, host_help: str) -> None:
    """``--pty`` or ``--tcp PORT``, and ``--host`` (help ``host_help``), of a command that serves an
    emulated device (``sim-device``, ``sim-msis``)."""
    where = p.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true", help="serve on a pseudo-terminal (default)")
    where.add_argument("--tcp", type=TCP_PORT, metavar="PORT", default=None,
                       help="serve on this TCP port (0: any free)")
    p.add_argument("--host", default="127.0.0.1", type=Text("a host name or address"), help=host_help)


# ----------------------------------------------------------------------------- paths
ROLES = {
    "in-file": "an input file",
    "in-dir": "an input folder",
    "in-any": "an input file or folder",
    "out-file": "an output file",
    "out-dir": "an output folder (created)",
    "dir": "a folder, read or created",
    "name-or-file": "a built-in name or a file",
    "port": "a serial device, a URL or a word (checked by the command, `check_port`)",
}


class PathArg:
    """argparse ``type=``: a path with a ``role`` (one of `ROLES`), returned unchanged; `check_paths`
    checks it before the command runs. ``what`` names what it is in messages (``"cloud file"``);
    ``json``: the file is a JSON object (always so for a name-or-file), read once by
    `check_paths` so that a file that is not one is refused naming it."""

    __name__ = "path"

    def __init__(self, role: str, what: str | None = None, *, json: bool = False):
        if role not in ROLES:
            raise ValueError(f"unknown path role {role!r}")
        self.role, self.what = role, what or ROLES[role].split(" ", 1)[1]
        self.json = json or role == "name-or-file"

    def __call__(self, text):
        if not str(text):
            raise argparse.ArgumentTypeError(f"expected {ROLES[self.role]}; got an empty string")
        return text

    def __repr__(self) -> str:
        return f"PathArg({self.role})"


def _under_a_file(p: Path):
    """The first existing ancestor of a missing ``p`` (as given: relative stays relative) if it is
    not a folder, else None."""
    for a in p.parents:                         # a relative path ends at "."
        if os.path.lexists(a):
            return None if a.is_dir() else a
    return None


def _looks_like_a_path(text: str) -> bool:
    return os.sep in text or "/" in text or Path(text).suffix.lower() == ".json"


def _is_a_file(value, role: str) -> bool:
    """``value`` names a file to read (a name-or-file option's built-in name does not)."""
    if role == "name-or-file" and not _looks_like_a_path(str(value)):
        return False
    return Path(value).is_file()


def check_path(label: str, value, role: str, what: str) -> None:
    """Raise `BadArgumentError` if ``value`` cannot serve as ``role`` (module docstring); ``label``
    is the option (empty for a positional argument)."""
    label = f"{label} {value}" if label else str(value)
    p = Path(value)
    try:
        exists = p.exists()
    except (OSError, ValueError) as e:                     # a name too long, a NUL byte …
        raise BadArgumentError(f"{label}: not a usable path ({getattr(e, 'strerror', None) or e})") from None
    if not exists:
        parent_file = _under_a_file(p)
        if parent_file is not None:
            raise BadArgumentError(f"{label}: {parent_file} is a file, not a folder")
    if role == "port":
        if str(value) == "sim" or "://" in str(value) or not ("/" in str(value) or exists):
            return
        if not exists:
            raise BadArgumentError(f"{label}: no such serial device; check the device path (ls /dev/tty*) "
                                   "or give a URL (socket://HOST:PORT) or 'sim'")
        if not stat.S_ISCHR(p.stat().st_mode):
            raise BadArgumentError(f"{label} is a {'folder' if p.is_dir() else 'file'}, not a serial device")
        return
    if role == "name-or-file":
        if not _looks_like_a_path(str(value)):
            return                              # a built-in name: the loaders read it so, whatever is here
        if exists and p.is_dir():
            raise BadArgumentError(f"{label} is a folder; give a {what} or a built-in name")
        if not exists:
            raise BadArgumentError(f"{label}: no such file (a {what} or a built-in name)")
        return
    if role.startswith("in-"):
        if not exists:
            raise BadArgumentError(f"{label}: no such {what}")
        if role == "in-file" and p.is_dir():
            raise BadArgumentError(f"{label} is a folder; give a {what}")
        if role == "in-dir" and not p.is_dir():
            raise BadArgumentError(f"{label} is a file; give a {what}")
        if not os.access(p, os.R_OK):
            raise BadArgumentError(f"{label}: permission denied (not readable)")
        return
    if role == "out-file":
        if p.is_dir():
            raise BadArgumentError(f"{label} is a folder; give a file name")
        parent = p.parent
        if not parent.is_dir():
            raise BadArgumentError(f"{label}: the folder {parent} does not exist; create it first")
        _writable(label, parent)
        return
    if exists and not p.is_dir():                              # out-dir, dir
        raise BadArgumentError(f"{label} is a file; give a folder")
    _writable(label, next(a for a in (p, *p.parents) if os.path.lexists(a)))


def _writable(label: str, folder: Path) -> None:
    if not os.access(folder, os.W_OK | os.X_OK):
        raise BadArgumentError(f"{label}: the folder {folder} is not writable (permission denied)")


def check_port(port: str, label: str = "--port") -> None:
    """A serial port given as a path must be a character device (a pty, /dev/ttyUSB0): a missing
    path, a file or a folder is refused before it is opened. A command calls it after its other
    checks, just before it opens the port ("sim" and URLs pass)."""
    check_path(label, port, "port", "serial device")


def _label(action) -> str:
    return action.option_strings[0] if action.option_strings else ""


def path_arguments(parser, args):
    """``(label, value, PathArg)`` of every path argument of ``parser`` set in ``args``."""
    for action in parser._actions:
        if not isinstance(action.type, PathArg):
            continue
        value = getattr(args, action.dest, None)
        for v in (value if isinstance(value, list) else [value]):
            if v is not None:
                yield _label(action), v, action.type


def check_paths(parser, args) -> None:
    """The path checks of every `PathArg` of ``parser`` (the command's own parser) on the parsed
    ``args``, then the refusal of an output file that is one of the input files. Raises
    `BadArgumentError` or `ulscal.io.files.OverwritesInputError` before the command runs."""
    from ulscal.io.files import refuse_overwriting_inputs

    found = list(path_arguments(parser, args))
    for label, value, t in found:
        if t.role == "port":             # the command checks it last, just before it opens it
            continue
        check_path(label, value, t.role, t.what)
        if t.json and _is_a_file(value, t.role):
            read_json_object(value, label, t.what)        # not a JSON object: one message naming it
    inputs = [(f"the input {label or t.what}", v) for label, v, t in found
              if t.role in ("in-file", "in-any", "name-or-file") and _is_a_file(v, t.role)]
    outputs = [(f"{label} {v}".strip(), v) for label, v, t in found if t.role == "out-file"]
    refuse_overwriting_inputs(outputs, inputs, hint="give the output another name")


def read_json_object(path, label: str, what: str = "JSON file") -> dict:
    """The JSON object in ``path``; any failure — unreadable, not UTF-8, not JSON, too deeply
    nested, not an object — is a `BadArgumentError` naming ``label`` and the file."""
    label = f"{label} {path}" if label else str(path)
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as e:
        raise BadArgumentError(f"{label}: cannot read the {what}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise BadArgumentError(f"{label}: the {what} is not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise BadArgumentError(f"{label}: the {what} is not valid JSON ({e.msg} at line {e.lineno} "
                               f"column {e.colno})") from None
    except RecursionError:
        raise BadArgumentError(f"{label}: the {what} is nested too deeply") from None
    if not isinstance(doc, dict):
        raise BadArgumentError(f"{label}: the {what} must hold a JSON object {{…}}, not a "
                               f"{type(doc).__name__}")
    return doc


@contextlib.contextmanager
def reading(label: str, path, what: str):
    """Around a reader of an input file: the parsing errors that readers let through (a CSV field
    over the csv module's limit, bytes that are not UTF-8, nesting too deep) become a
    `BadArgumentError` naming ``label`` and the file."""
    import csv

    try:
        yield
    except (csv.Error, UnicodeDecodeError, RecursionError) as e:
        raise BadArgumentError(f"{label} {path}: not a readable {what} ({type(e).__name__}: {e})") from None


@contextlib.contextmanager
def naming(label: str, *errors):
    """Around work that reads an input given by ``label`` (e.g. ``"--nav nav.csv"``): one of
    ``errors`` raised without naming it is raised again (same type) with ``label`` in front."""
    try:
        yield
    except errors as e:
        raise type(e)(f"{label}: {e}") from None


def check_motor_step(step_deg: float, motor_step_deg: float, *, label: str = "--step-deg", device: str = "") -> None:
    """A head step below one motor step cannot be scanned (it would be rounded up to one step):
    `BadArgumentError` naming the motor step."""
    if step_deg < motor_step_deg * (1.0 - 1e-9):
        raise BadArgumentError(f"{label} {step_deg:g} is less than one motor step{' of ' + device if device else ''} "
                               f"({motor_step_deg:.6g}°): give a multiple of it")


class removing_new_folder_on_failure:
    """Context manager: if ``folder`` does not exist on entry and the block fails (an exception,
    KeyboardInterrupt/SIGTERM included), ``folder`` is removed with what was written into it,
    and so are the missing parent folders this run made for it (on entry, one by one) — each only
    if empty, so that a concurrent run's output beside it is never touched. A folder that existed
    is kept with what it held on entry; the files and folders the block added to it are removed.
    A refused or interrupted command leaves nothing behind."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.leaf_is_new = not os.path.lexists(self.folder)
        self.made: list = []                    # parents this run created, outermost first
        # what an existing folder held on entry (everything else in it on failure is this run's)
        self.held: set[Path] = set() if self.leaf_is_new or not self.folder.is_dir() else set(self.folder.rglob("*"))

    def __enter__(self):
        if self.leaf_is_new:
            missing = []
            for p in self.folder.absolute().parents:
                if os.path.lexists(p):
                    break
                missing.append(p)
            for p in reversed(missing):
                try:
                    os.mkdir(p)
                except FileExistsError:         # another run made it first: it is not ours
                    continue
                except OSError:
                    break                       # the command reports what is wrong with the path
                self.made.append(p)
        return self.folder

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            return False
        import shutil

        if self.leaf_is_new and self.folder.is_dir():
            shutil.rmtree(self.folder, ignore_errors=True)
        elif not self.leaf_is_new and self.folder.is_dir():
            added = [p for p in self.folder.rglob("*") if p not in self.held]
            for p in sorted(added, key=lambda q: len(q.parts), reverse=True):     # files before their folders
                try:
                    shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
                except OSError:
                    pass
        for p in reversed(self.made):
            try:
                os.rmdir(p)                     # only if empty
            except OSError:
                break
        return False
