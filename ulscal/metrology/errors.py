"""Typed errors of `ulscal.metrology` (all derive from `ulscal.errors.UlscalError`).

The report command maps them to exit code 2 ("could not produce a report"); a report that was
produced but has features out of tolerance is not an error (exit code 1).
"""

from __future__ import annotations

from ulscal.errors import UlscalError

__all__ = ["MetrologyError", "CloudInputError", "MetaError", "RegistrationError"]


class MetrologyError(UlscalError):
    """Base class of the metrology errors."""


class CloudInputError(MetrologyError, ValueError):
    """The scan cloud is unusable: missing, empty, non-finite, too small, or attributes that
    do not match the points (the message names the file, the attribute and the count)."""


class MetaError(MetrologyError, ValueError):
    """The cloud's metadata sidecar (``<cloud>.meta.json``, schema ``ulscal.cloudmeta/1``) is
    unreadable or malformed (a *missing* sidecar is not an error: the header says "unknown")."""


class RegistrationError(MetrologyError, RuntimeError):
    """The scan could not be registered to the jig model with confidence: no convergence, too
    little of the scan on the model (not a scan of this jig?), a degenerate geometry, or several
    distinct poses that explain the scan equally well (a symmetric, ambiguous solution).

    Attributes
    ----------
    diagnostics : dict
        Figures of the failed attempt (fitness, inlier RMSE, pose spread …), for the log.
    """

    def __init__(self, message: str, diagnostics: dict | None = None):
        super().__init__(message)
        self.diagnostics = dict(diagnostics or {})
