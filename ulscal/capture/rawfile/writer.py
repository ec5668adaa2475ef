"""The writer layer of a ``.ulsraw`` capture: `RawCaptureWriter` (create, resume, append,
events, end record), the ``fsync`` policy, the writer's lock (``flock``), moving a torn tail to
a sidecar, and the low-level write helpers.

The durability and resume rules are in the docstring of `ulscal.capture.rawfile`.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

from ulscal import __version__
from ulscal.capture.errors import (CaptureLockedError, DuplicateProfileError, HeaderMismatchError, RawCaptureError,
                                   RawCaptureFormatError)
from ulscal.capture.rawfile.codec import (REC_END, REC_EVENT, REC_HEADER, REC_PROFILE, InvalidProfileError, _frame,
                                          _json_bytes, encode_profile)
from ulscal.capture.rawfile.header import CaptureHeader, _host_info, _preamble, _utc_now
from ulscal.capture.rawfile.reader import _READ_BLOCK, CaptureSummary, _walk
from ulscal.protocol.profile import ProfileRecord

__all__ = ["FSYNC_MODES", "RawCaptureWriter"]

FSYNC_MODES = ("every", "interval", "never")

_clock = time.monotonic          # the interval policy's clock (a module attribute, so tests can drive it)
_EVENT_KIND = re.compile(r"[a-z][a-z0-9_]{0,63}")


# =============================================================================== writing
def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _fsync_dir(path: Path) -> None:
    """Make the creation of ``path`` durable: fsync its folder (`ulscal.io.files.fsync_dir`)."""
    from ulscal.io.files import fsync_dir

    fsync_dir(path.parent if str(path.parent) else Path("."))


def _lock(fd: int, path: Path) -> None:
    try:
        import fcntl
    except ImportError:  # pragma: no cover  (not POSIX: no advisory lock)
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise CaptureLockedError(f"{path}: another process is writing this capture; stop it first") from None


def _move_tail(fd: int, path: Path, start: int, size: int, kind: str = "torn") -> Path:
    """Copy bytes ``start:size`` to a new ``<file>.<kind>-<n>`` (fsynced), then truncate."""
    n = 1
    while True:
        side = path.with_name(f"{path.name}.{kind}-{n}")
        try:
            sfd = os.open(side, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            break
        except FileExistsError:
            n += 1
    try:
        pos = start
        while pos < size:
            chunk = os.pread(fd, min(_READ_BLOCK, size - pos), pos)
            if not chunk:
                break
            _write_all(sfd, chunk)
            pos += len(chunk)
        os.fsync(sfd)
    finally:
        os.close(sfd)
    _fsync_dir(side)
    os.ftruncate(fd, start)
    os.fsync(fd)
    return side


def _check_policy(fsync, every, interval) -> None:
    if fsync not in FSYNC_MODES:
        raise ValueError(f"fsync must be one of {FSYNC_MODES}; got {fsync!r}")
    for name, v in (("fsync_every", every), ("fsync_interval_s", interval)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
            raise ValueError(f"{name} must be a number > 0 or None; got {v!r}")


class _AppendOnlyFile:
    """`close` and the context manager of an append-only writer on the file descriptor ``_fd``
    (`RawCaptureWriter`, `ulscal.msis.capture_file.MsisRawWriter`)."""

    _fd: int | None

    def _fsync_at_close(self, fd: int) -> None:
        os.fsync(fd)

    def close(self) -> None:
        """fsync and close (idempotent). Does not write an end record (see `finish`)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            self._fsync_at_close(fd)
        finally:
            os.close(fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class RawCaptureWriter(_AppendOnlyFile):
    """Append-only writer of a ``.ulsraw`` capture; create one with `create`, `resume` or
    `open` (see the `ulscal.capture.rawfile` docstring for the layout, the durability and the
    resume rules).

    Parameters (of `create`, `resume`, `open`)
    ----------------------------------------
    fsync : {"every", "interval", "never"}
        Durability policy (`ulscal.capture.rawfile` docstring: what a crash can lose in each
        mode).
    fsync_every : int or None
        ``"interval"``: fsync after this many records (None: no count limit).
    fsync_interval_s : float or None
        ``"interval"``: fsync when this many seconds passed since the last fsync, checked at
        each append (None: no time limit).

    Attributes
    ----------
    path : Path
    header : CaptureHeader
    resumed : CaptureSummary or None
        The state found on resume (indices present, missing, torn bytes, ``torn_sidecar``).
    torn_sidecar : Path or None
        Where the torn tail was moved on resume.
    fsync_count : int
        fsyncs of the capture so far (header and close included).
    """

    def __init__(self, path: Path, fd: int, header: CaptureHeader, indices: set, *, fsync: str,
                 fsync_every, fsync_interval_s):
        self.path = path
        self.header = header
        self._fd: int | None = fd
        self._indices = set(indices)
        self._end = os.lseek(fd, 0, os.SEEK_END)
        self._mode = fsync
        self._every = fsync_every
        self._interval = fsync_interval_s
        self._since = 0
        self._last = _clock()
        self.fsync_count = 0
        self.resumed: CaptureSummary | None = None
        self.torn_sidecar: Path | None = None
        self.replaced_sidecar: Path | None = None      # a profile-less file of another scan, moved aside
        self._broken: str | None = None

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, path, header: CaptureHeader, *, fsync: str = "interval", fsync_every: int | None = 64,
               fsync_interval_s: float | None = 1.0) -> "RawCaptureWriter":
        """Create a new capture (refuses an existing file) and write its header, fsynced.

        Raises
        ------
        RawCaptureError
            The file exists (resume it, or choose another name).
        """
        if not isinstance(header, CaptureHeader):
            raise TypeError(f"header must be a CaptureHeader; got {type(header).__name__}")
        _check_policy(fsync, fsync_every, fsync_interval_s)
        path = Path(path)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        except FileExistsError:
            raise RawCaptureError(f"{path} exists: resume it (RawCaptureWriter.resume / open) or choose another "
                                  "name") from None
        _lock(fd, path)
        w = cls(path, fd, header, set(), fsync=fsync, fsync_every=fsync_every, fsync_interval_s=fsync_interval_s)
        w._write_header()
        _fsync_dir(path)
        return w

    @classmethod
    def resume(cls, path, *, expect: CaptureHeader | None = None, fsync: str = "interval",
               fsync_every: int | None = 64, fsync_interval_s: float | None = 1.0,
               message: str = "capture resumed") -> "RawCaptureWriter":
        """Re-open an existing capture for appending (see "Resume" in the
        `ulscal.capture.rawfile` docstring).

        Parameters
        ----------
        path : path
        expect : CaptureHeader, optional
            The header the caller would write for this scan; the file's must match it
            (`CaptureHeader.mismatches`). Needed to restart a file that was interrupted before
            its header was complete (nothing captured): its bytes go to a sidecar and the file
            starts afresh with ``expect``.
        message : str
            Message of the ``resume`` event.

        Returns
        -------
        RawCaptureWriter
            With ``resumed`` (the `CaptureSummary` found) and ``torn_sidecar``.

        Raises
        ------
        RawCaptureError
            No such file.
        HeaderMismatchError
            The file belongs to another device, calibration or scan plan.
        RawCaptureFormatError
            Not a capture, or its header is damaged while profiles follow it (read them with
            `iter_profiles`; start a new file).
        CaptureLockedError
            Another writer has the file open.
        """
        _check_policy(fsync, fsync_every, fsync_interval_s)
        path = Path(path)
        restarted = None
        try:
            fd = os.open(path, os.O_RDWR | os.O_APPEND)
        except FileNotFoundError:
            raise RawCaptureError(f"{path}: no such capture to resume") from None
        _lock(fd, path)
        try:
            s = CaptureSummary(str(path))
            with os.fdopen(os.dup(fd), "rb") as f:
                for _ in _walk(f, os.fstat(fd).st_size, s, decode=False, warn=False):
                    pass
            size = s.file_bytes
            sidecar = None
            header = s.header
            if header is None:
                nothing = s.n_profiles == 0 and not s.events and s.end is None and not s.unknown_records
                if not nothing:
                    raise RawCaptureFormatError(
                        f"{path}: the header record is damaged ({'; '.join(s.problems) or 'missing'}); the "
                        f"{s.n_profiles} profiles in it can be read with iter_profiles, but it cannot be resumed "
                        "without knowing its device: start a new capture file")
                if expect is None:
                    raise RawCaptureFormatError(
                        f"{path}: the capture was interrupted before its header was written (nothing was "
                        "captured); resume it with expect=<the header> to start it afresh")
                if size:
                    sidecar = _move_tail(fd, path, 0, size)
                s.torn_bytes, s.good_end = size, 0
                header = expect
            else:
                diffs = header.mismatches(expect) if expect is not None else {}
                empty = s.n_profiles == 0 and not s.damaged and not s.unknown_records
                if diffs and empty:
                    # a file of another scan that holds no profile (e.g. a scan the device refused):
                    # nothing to resume and nothing to lose — its bytes (header, events) go to a
                    # sidecar and the file starts afresh with ``expect``
                    sidecar = _move_tail(fd, path, 0, size, kind="replaced")
                    s.torn_bytes, s.good_end = 0, 0
                    header = expect
                    restarted = diffs
                elif diffs:
                    what = "; ".join(f"{k}: file has {a!r}, expected {b!r}" for k, a, b in
                                     ((k, *v) for k, v in diffs.items()))
                    raise HeaderMismatchError(f"{path}: this capture is of another scan ({what}); resume the "
                                              "matching capture or start a new file", diffs)
                if s.torn_bytes:
                    sidecar = _move_tail(fd, path, s.good_end, size)
        except BaseException:
            os.close(fd)
            raise
        w = cls(path, fd, header, set(s.indices), fsync=fsync, fsync_every=fsync_every,
                fsync_interval_s=fsync_interval_s)
        if restarted:
            # not a resume: a new capture in the place of a file that held no profile of another scan
            w.resumed, w.torn_sidecar, w.replaced_sidecar = None, None, sidecar
            w._write_header()
            _fsync_dir(path)
            w.add_event("restart", f"the file held no profile of another scan ({', '.join(sorted(restarted))} "
                                   f"differed); its bytes are in {sidecar.name}: a new capture starts",
                        replaced_sidecar=str(sidecar), differed=sorted(restarted), software_version=__version__,
                        host=_host_info())
            return w
        s.torn_sidecar = str(sidecar) if sidecar is not None else None
        w.resumed, w.torn_sidecar = s, sidecar
        if s.header is None:
            w._write_header()
            _fsync_dir(path)
        data = {"n_profiles": s.n_profiles, "next_index": s.next_index, "n_missing": len(s.missing),
                "torn_bytes": s.torn_bytes, "torn_sidecar": s.torn_sidecar,
                "damaged_regions": len(s.damaged), "software_version": __version__, "host": _host_info()}
        if expect is not None:
            data["water"] = {"temperature_c": expect.temperature_c, "salinity_psu": expect.salinity_psu}
        w.add_event("resume", message, **data)
        return w

    @classmethod
    def open(cls, path, header: CaptureHeader, **kw) -> "RawCaptureWriter":
        """`create` if ``path`` does not exist, else `resume` it with ``expect=header``."""
        return cls.resume(path, expect=header, **kw) if Path(path).exists() else cls.create(path, header, **kw)

    # ------------------------------------------------------------------ state
    def __contains__(self, index) -> bool:
        return int(index) in self._indices

    @property
    def indices(self) -> frozenset:
        """Indices of the profiles in the file."""
        return frozenset(self._indices)

    @property
    def n_profiles(self) -> int:
        return len(self._indices)

    @property
    def next_index(self) -> int:
        """One past the highest index present (0 if none)."""
        return max(self._indices) + 1 if self._indices else 0

    def missing(self) -> list:
        """Planned indices not in the file, ascending."""
        return sorted(set(range(self.header.plan.n_profiles)) - self._indices)

    def gaps(self) -> list:
        """Indices below `next_index` not in the file (to request again), ascending."""
        return sorted(set(range(self.next_index)) - self._indices)

    @property
    def closed(self) -> bool:
        return self._fd is None

    # ------------------------------------------------------------------ writing
    def _check(self) -> None:
        if self._fd is None:
            raise RawCaptureError(f"{self.path}: the capture writer is closed")
        if self._broken:
            raise RawCaptureError(f"{self.path}: {self._broken}")

    def _write_header(self) -> None:
        data = _frame(REC_HEADER, _json_bytes(self.header.to_dict()))
        if self._end == 0:
            data = _preamble() + data
        self._append(data, "the header")
        self.sync()

    def _append(self, data: bytes, what: str) -> None:
        try:
            _write_all(self._fd, data)
        except OSError as e:
            try:                                   # leave no partial record behind if we can
                os.ftruncate(self._fd, self._end)
            except OSError:
                pass
            self._broken = (f"writing {what} failed ({e.strerror or e}); every record before it is intact: free "
                            "the disk / fix the fault and resume the capture")
            raise RawCaptureError(f"{self.path}: {self._broken}") from e
        self._end += len(data)

    def sync(self) -> None:
        """fsync now (e.g. before a pause in interval mode)."""
        self._check()
        os.fsync(self._fd)
        self.fsync_count += 1
        self._since = 0
        self._last = _clock()

    def append(self, rec: ProfileRecord) -> None:
        """Append one profile.

        Raises
        ------
        DuplicateProfileError
            A profile with this index is already in the capture (nothing is written); test
            ``rec.index in writer`` first when re-requested profiles may arrive twice.
        InvalidProfileError
            The record cannot be stored (see `encode_profile`) or has another number of rows
            than ``header.rows_per_profile``.
        RawCaptureError
            The writer is closed, or the write failed (disk full …; the file stays valid up to
            the previous record).
        """
        self._check()
        if not isinstance(rec, ProfileRecord):
            raise TypeError(f"expected a ProfileRecord; got {type(rec).__name__}")
        idx = int(rec.index)
        if idx in self._indices:
            raise DuplicateProfileError(f"{self.path}: profile {idx} is already in the capture; a profile is stored "
                                        "once", idx)
        rows = self.header.rows_per_profile
        if rows is not None and rec.n_rows != rows:
            raise InvalidProfileError(f"profile {idx} has {rec.n_rows} rows; this capture holds {rows} per profile")
        self._append(_frame(REC_PROFILE, encode_profile(rec)), f"profile {idx}")
        self._indices.add(idx)
        self._since += 1
        if self._mode == "every":
            self.sync()
        elif self._mode == "interval":
            if ((self._every is not None and self._since >= self._every)
                    or (self._interval is not None and _clock() - self._last >= self._interval)):
                self.sync()

    def add_event(self, kind: str, message: str = "", **data) -> None:
        """Append an event to the session log (fsynced unless the policy is ``"never"``).

        Parameters
        ----------
        kind : str
            Lowercase identifier: ``"disconnect"``, ``"reconnect"``, ``"resume"``, ``"note"``,
            ``"error"`` … (``[a-z][a-z0-9_]*``).
        message : str
            For people.
        **data
            JSON-able details (numbers, strings, lists, dicts; numpy values are converted).
        """
        self._check()
        if not isinstance(kind, str) or not _EVENT_KIND.fullmatch(kind):
            raise ValueError(f"event kind must match [a-z][a-z0-9_]* (≤ 64 characters); got {kind!r}")
        doc = {"kind": kind, "message": str(message), "utc": _utc_now("milliseconds"),
               "n_profiles": len(self._indices), "data": data}
        self._append(_frame(REC_EVENT, _json_bytes(doc)), f"a {kind} event")
        if self._mode != "never":
            self.sync()

    def finish(self, *, complete: bool | None = None, message: str = "") -> dict:
        """Write the end record and close.

        Parameters
        ----------
        complete : bool, optional
            Whether the scan is complete; default: no planned profile is missing.

        Returns
        -------
        dict
            The end record.
        """
        self._check()
        missing = self.missing()
        doc = {"complete": (not missing) if complete is None else bool(complete), "n_profiles": len(self._indices),
               "n_missing": len(missing), "next_index": self.next_index, "utc": _utc_now("milliseconds"),
               "message": str(message)}
        self._append(_frame(REC_END, _json_bytes(doc)), "the end record")
        self.close()
        return doc

    def _fsync_at_close(self, fd: int) -> None:
        if not self._broken:
            os.fsync(fd)
            self.fsync_count += 1

    def __repr__(self) -> str:
        state = "closed" if self._fd is None else "open"
        return f"RawCaptureWriter({str(self.path)!r}, {len(self._indices)} profiles, {state})"
