"""Typed exceptions of ulscal (see docs/conventions.md, "Errors").

Every error names the offending value or shape and, where it can, says what to do.
"""

from __future__ import annotations

import contextlib

__all__ = [
    "UlscalError",
    "ShapeError",
    "OutOfRangeError",
    "DegenerateGeometryError",
    "TotalInternalReflectionError",
    "NotConvergedError",
    "document_errors",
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
def document_errors(source, error: type[Exception]):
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
