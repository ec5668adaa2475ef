"""JSON-safe values and atomic file writes, shared by every stage that writes artefacts."""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["to_plain", "atomic_write_bytes", "atomic_write_text"]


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


@contextlib.contextmanager
def atomic_output(path, *, fsync: bool = True, mode: int | None = None):
    """Open a temp file next to ``path`` for writing (binary); on a clean exit it is flushed,
    fsync'ed (if ``fsync``), given ``mode`` (e.g. 0o644) and moved onto ``path``; on any error it
    is removed and the previous file, if any, survives. The file is complete or absent."""
    path = Path(path)
    d = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=d)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    """Write a file so that it is either complete or absent (`atomic_output`)."""
    with atomic_output(path) as f:
        f.write(data)


def atomic_write_text(path, text: str) -> None:
    """`atomic_write_bytes` of UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))
