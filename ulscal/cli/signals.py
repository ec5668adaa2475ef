"""SIGINT and SIGTERM while a command runs: raised as KeyboardInterrupt / `Terminated` so that the
same cleanup runs (temp files removed, captures closed, the emulator stopped), with exit 130 / 143.

A module of its own (never ``__main__``, which ``python -m ulscal.cli.main`` makes of main.py), so
that every command catches the one `Terminated` class.

Not inside an import: an exception raised there can be swallowed or turned into an ImportError
by the module being imported (numpy's C extension does), and a half-imported extension can fail
the exit. A signal that arrives in an import of the command is sent again 20 ms later (one
timer at a time), until the import is over; imports above the command's entry (a script that runs
``main()`` while it is itself being imported) do not count. When the command ends, the timer is
cancelled; a signal that was never delivered is reported by `undelivered`.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading

__all__ = ["Terminated", "signals_as_interrupts", "received", "undelivered"]


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C's KeyboardInterrupt."""


class _State:
    active = False
    stop_frame = None
    received: list = []
    delivered = False
    timer: threading.Timer | None = None
    lock = threading.Lock()


def received() -> int | None:
    """The first signal received while the current (or last) command ran, or None."""
    return _State.received[0] if _State.received else None


def undelivered() -> bool:
    """A signal arrived but was never raised in the command (it ended inside the deferral)."""
    return bool(_State.received) and not _State.delivered


def _importing(frame) -> bool:
    """The main thread is inside an import below the command's entry frame."""
    while frame is not None and frame is not _State.stop_frame:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def _resend(signum: int) -> None:
    with _State.lock:
        _State.timer = None
        if not _State.active:
            return
    os.kill(os.getpid(), signum)


def _on_signal(signum, frame):
    if not _State.received:
        _State.received.append(signum)
    if _importing(frame):
        with _State.lock:
            if _State.active and _State.timer is None:
                _State.timer = threading.Timer(0.02, _resend, (signum,))
                _State.timer.daemon = True
                _State.timer.start()
        return
    _State.delivered = True
    if signum == signal.SIGTERM:
        raise Terminated(f"terminated by signal {signum}")
    raise KeyboardInterrupt


@contextlib.contextmanager
def signals_as_interrupts(entry_frame=None):
    """While the block runs, SIGINT and SIGTERM raise KeyboardInterrupt / `Terminated` (module
    docstring); ``entry_frame`` is the command's entry (imports above it do not defer a signal).
    The previous handlers are restored after and a pending re-send is cancelled. Only the main
    thread can set handlers: elsewhere the signals keep theirs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _State.received = []
    _State.delivered = False
    _State.stop_frame = entry_frame
    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    _State.active = True
    try:
        yield
    finally:
        with _State.lock:
            _State.active = False
            if _State.timer is not None:
                _State.timer.cancel()
                _State.timer = None
        for s, h in previous.items():
            signal.signal(s, h)
        _State.stop_frame = None
