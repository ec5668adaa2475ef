"""Typed exceptions of ulscal (see docs/conventions.md, "Errors").

Every error names the offending value or shape and, where it can, says what to do.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from _typeshed import StrPath

__all__ = [
    "UlscalError",
    "ShapeError",
    "OutOfRangeError",
    "DegenerateGeometryError",
    "TotalInternalReflectionError",
    "NotConvergedError",
    "document_errors",
    "read_json_object",
]


class UlscalError(Exception):
    """Base class of every error that ulscal raises on purpose."""


class ShapeError(UlscalError, ValueError):
    """An array does not have the core shape a function needs (e.g. ``(..., 3)``)."""


class OutOfRangeError(UlscalError, ValueError):
    """A physical input lies outside the validity range of a model (e.g. water at 40 °C)."""


class DegenerateGeometryError(UlscalError, ValueError):
    """Geometry that has no unique answer: a ray parallel to a plane, a point behind a port."""


class TotalInternalReflectionError(UlscalError, ValueError):
    """A ray is totally internally reflected at an interface and never leaves it."""


class NotConvergedError(UlscalError, RuntimeError):
    """An iterative solver stopped before reaching its tolerance."""


@contextlib.contextmanager
def document_errors(source: object, error: type[Exception]) -> Iterator[None]:
    """Turn what reading a JSON document ``source`` raises into ``error`` with ``source`` in its message.

    A `KeyError` becomes ``error("<source>: missing field '<key>'")``; a `TypeError` or
    `ValueError` (a lower layer's typed error among them) ``error("<source>: <message>")``; an
    ``error`` raised inside passes unchanged.
    """
    try:
        yield
    except KeyError as e:
        raise error(f"{source}: missing field {e.args[0]!r}") from None
    except (TypeError, ValueError) as e:
        if isinstance(e, error):
            raise
        raise error(f"{source}: {e}") from None


def read_json_object(path: StrPath, error: type[Exception], what: str = "JSON file") -> dict[str, Any]:
    """The JSON object in the file ``path``; every way reading it can fail is ``error`` naming the
    file: unreadable, not UTF-8, not valid JSON, nested too deeply to parse, not an object.

    Parameters
    ----------
    path : path
    error : type
        The caller's typed error (an `UlscalError` subclass taking one message).
    what : str
        What the file should be, for the messages ("device profile", "jig model" …).
    """
    from pathlib import Path

    p = Path(path)
    try:
        doc = json.loads(p.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as e:
        raise error(f"{p}: not UTF-8 text ({e.reason} at byte {e.start}): it is not a {what}") from None
    except json.JSONDecodeError as e:
        raise error(f"{p}: not valid JSON: {e}") from None
    except RecursionError:
        raise error(f"{p}: nested too deeply to be a {what}") from None
    except OSError as e:
        raise error(f"{p}: cannot read: {e.strerror or e}") from None
    if not isinstance(doc, dict):
        raise error(f"{p}: (top level): expected a JSON object (a {what}); got {type(doc).__name__}")
    return doc
