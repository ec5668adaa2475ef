"""JSON-safe values, atomic file writes and the refusal to overwrite inputs, shared by every
stage that writes artefacts.

Atomic writes: a file is written into a temp file in its own folder (hidden:
``.NAME.tmp-XXXXXXXX.SUFFIX``, with the target's suffix so that libraries which pick the format
from the name — Open3D, laspy, pye57 — see the right one), flushed, fsync'ed and renamed onto
its name. On an error, KeyboardInterrupt or SIGTERM (which ``ulscal``'s entry point turns into
KeyboardInterrupt) the temp file is removed and the previous file survives; SIGINT/SIGTERM are
held off while a temp file is being created and while the renames are done, so a signal never
leaves a temp file behind nor a half-done set of renames (`atomic_paths`).
"""

from __future__ import annotations

import contextlib
import fnmatch
import math
import os
import signal
import tempfile
from pathlib import Path

import numpy as np

from ulscal.errors import UlscalError

__all__ = ["to_plain", "atomic_output", "atomic_paths", "atomic_write_bytes", "atomic_write_text",
           "OverwritesInputError", "refuse_overwriting_inputs", "fsync_dir"]


def to_plain(x, *, nonfinite: str = "keep"):
    """numpy scalars/arrays and tuples → Python floats, ints, bools and lists (recursively).

    Parameters
    ----------
    nonfinite : {"keep", "null"}
        What to do with NaN/±inf floats: keep them (a strict-JSON writer will then refuse
        them) or turn them into ``None`` (reports: "no value").
    """
    if isinstance(x, dict):
        return {str(k): to_plain(v, nonfinite=nonfinite) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_plain(v, nonfinite=nonfinite) for v in x]
    if isinstance(x, np.ndarray):
        return to_plain(x.tolist(), nonfinite=nonfinite)
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        if nonfinite == "null" and not math.isfinite(x):
            return None
        return x
    return x


_HELD_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _hold_signals():
    """Block SIGINT and SIGTERM in this thread (they stay pending); returns the previous mask
    for `_release_signals`, or None where signal masks do not exist (Windows)."""
    if not hasattr(signal, "pthread_sigmask"):
        return None
    return signal.pthread_sigmask(signal.SIG_BLOCK, _HELD_SIGNALS)


def _release_signals(old) -> None:
    """Restore the mask `_hold_signals` returned: a signal that arrived meanwhile is delivered
    now (its Python handler raises at the caller's next instruction)."""
    if old is not None:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def signals_held():
    """SIGINT and SIGTERM wait (pending) while the block runs and arrive when it ends: for code in
    a C library that a Python exception between two of its calls would leave half-done (pye57's
    E57 writer then crashes the process in its close instead of letting the cleanup run)."""
    old = _hold_signals()
    try:
        yield
    finally:
        _release_signals(old)


def _default_mode() -> int:
    """The mode a plain ``open(path, "w")`` would give a new file: 0o666 less the umask (a temp
    file is created 0o600, which must not become the artefact's mode)."""
    try:                                   # Linux: read it without changing it (threads)
        with open("/proc/self/status") as f:
            umask = next(int(line.split()[1], 8) for line in f if line.startswith("Umask:"))
    except (OSError, StopIteration, ValueError, IndexError):
        umask = os.umask(0)
        os.umask(umask)
    return 0o666 & ~umask


def _temp_next_to(path: Path) -> Path:
    """Create an empty hidden temp file in ``path``'s folder, ending in ``path``'s suffix."""
    d = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", suffix=path.suffix, dir=d)
    os.close(fd)
    return Path(tmp)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(folder) -> None:
    """Make the renames in ``folder`` durable (where a folder can be opened: not on Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _unlink_quietly(path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


@contextlib.contextmanager
def atomic_paths(*paths, fsync: bool = True, mode: int | None = None):
    """Write one or more files by name, all or none: yields a list of temp paths, one per
    target, each in its target's folder with its target's suffix (for writers that need a file
    name: Open3D, laspy, pye57 …).

    When the block completes, every temp file is fsync'ed (if ``fsync``), given ``mode`` (default:
    0o666 less the umask, as for any new file; a temp file is created 0o600) and committed onto
    its target; on any error, and on
    KeyboardInterrupt (SIGINT, or SIGTERM under ``ulscal``'s entry point), every temp file is
    removed and every target is left as it was.

    The commit, for ``paths = (primary, *sidecars)`` where the sidecars describe the primary
    (a cloud's ``.meta.json``): (1) the previous sidecars are removed, (2) the primary is
    renamed onto its target, (3) the sidecars are renamed onto theirs. SIGINT and SIGTERM are
    held off for the whole commit, so a signal leaves the previous set or the new one. A hard
    stop inside the commit (SIGKILL, power loss) can leave the primary — previous or new —
    without its sidecars, never with the other one's: a missing sidecar reads as "unknown", a
    stale one would describe another file.
    """
    targets = [Path(p) for p in paths]
    temps: list[Path] = []
    held = _hold_signals()            # no signal between creating a temp file and recording it
    try:
        for t in targets:
            temps.append(_temp_next_to(t))
        _release_signals(held)
        held = None
        yield list(temps)
        for tmp in temps:
            if fsync:
                _fsync_file(tmp)
            os.chmod(tmp, _default_mode() if mode is None else mode)
        held = _hold_signals()
        for t in targets[1:]:
            _unlink_quietly(t)
        for tmp, t in zip(temps, targets):
            os.replace(tmp, t)
        temps = []
        if fsync:
            for folder in dict.fromkeys(t.parent if str(t.parent) else Path(".") for t in targets):
                fsync_dir(folder)
    except BaseException:
        if held is None:
            held = _hold_signals()
        for tmp in temps:
            _unlink_quietly(tmp)
        raise
    finally:
        _release_signals(held)


@contextlib.contextmanager
def atomic_output(path, *, fsync: bool = True, mode: int | None = None):
    """Open a temp file next to ``path`` for writing (binary); on a clean exit it is flushed,
    fsync'ed (if ``fsync``), given ``mode`` (e.g. 0o644) and moved onto ``path``; on any error it
    is removed and the previous file, if any, survives. The file is complete or absent
    (`atomic_paths`)."""
    with atomic_paths(path, fsync=fsync, mode=mode) as (tmp,):
        with open(tmp, "wb") as f:
            yield f


def atomic_write_bytes(path, data: bytes) -> None:
    """Write a file so that it is either complete or absent (`atomic_output`)."""
    with atomic_output(path) as f:
        f.write(data)


def atomic_write_text(path, text: str) -> None:
    """`atomic_write_bytes` of UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


# ----------------------------------------------------------------------------- inputs vs outputs
class OverwritesInputError(UlscalError, ValueError):
    """An output of a command is one of its inputs: writing it would destroy that input."""


def _real(path) -> str:
    return os.path.normcase(os.path.realpath(os.fspath(path)))


def _file_id(path):
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_dev, st.st_ino)


def refuse_overwriting_inputs(outputs, inputs, *, hint: str = "") -> None:
    """Refuse, before anything is written, outputs that would overwrite one of the inputs.

    Parameters
    ----------
    outputs : iterable
        What the command writes, each ``(label, path)`` — a file (``label`` names it as the
        user gave it, e.g. ``"--out c.ply"``) — or ``(label, folder, patterns)`` — the files
        named by the fnmatch ``patterns`` that it writes into ``folder`` (a report folder whose
        PNG names follow the data).
    inputs : iterable of (label, path)
        The files it reads (e.g. ``("the capture", path)``). A path that does not exist yet
        still counts by its name.
    hint : str
        What to do, appended to the message (default: choose another name for the output).

    Raises
    ------
    OverwritesInputError
        Naming the output, the input it would overwrite and what to do. The same file is the
        same resolved path (symbolic links followed) or the same inode (hard links).
    """
    ins = []
    for label, path in inputs:
        if path is None:
            continue
        ins.append((label, Path(path), _real(path), _file_id(path)))
    if not ins:
        return
    for out in outputs:
        if len(out) == 2:
            label, path = out
            if path is None:
                continue
            real, fid = _real(path), _file_id(path)
            for in_label, in_path, in_real, in_fid in ins:
                if real == in_real or (fid is not None and fid == in_fid):
                    raise OverwritesInputError(
                        f"{label} is {in_label} ({in_path}): writing it would destroy that input; "
                        f"{hint or 'give the output another name'} (nothing was written)")
        else:
            label, folder, patterns = out
            if folder is None:
                continue
            real_folder = _real(folder)
            for in_label, in_path, in_real, _ in ins:
                name = os.path.basename(in_real)
                if os.path.dirname(in_real) == real_folder and any(
                        fnmatch.fnmatch(name, os.path.normcase(p)) for p in patterns):
                    raise OverwritesInputError(
                        f"{label} would write {Path(folder) / name}, which is {in_label} ({in_path}): writing it "
                        f"would destroy that input; {hint or 'give the output another folder'} (nothing was written)")
