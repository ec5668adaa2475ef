"""Typed exceptions of ulscal (see docs/conventions.md, "Errors").

Every error names the offending value or shape and, where it can, says what to do.
"""

from __future__ import annotations

__all__ = [
    "UlscalError",
    "ShapeError",
    "OutOfRangeError",
    "DegenerateGeometryError",
    "TotalInternalReflectionError",
    "NotConvergedError",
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
