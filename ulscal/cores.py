"""How many cores a computation may use: one rule for every package (level 1, on the errors).

``ULSCAL_WORKERS`` (an integer ≥ 1) overrides the default, the cores this process may run on.
The simulator's process pools (`ulscal.sim.parallel`) and the jig report's boss threads
(`ulscal.metrology.features`) both ask `worker_count`.
"""

from __future__ import annotations

import os

from ulscal.errors import UlscalError

__all__ = ["WORKERS_ENV", "WorkersSettingError", "worker_count"]

WORKERS_ENV = "ULSCAL_WORKERS"


class WorkersSettingError(UlscalError, ValueError):
    """``ULSCAL_WORKERS`` is set to something other than a positive integer."""


def worker_count(n_jobs: int | None = None) -> int:
    """Processes (or threads) to use for ``n_jobs`` independent jobs (at least 1, at most ``n_jobs``).

    ``ULSCAL_WORKERS`` (an integer ≥ 1) overrides the default, the number of cores this process
    may run on (its CPU affinity).

    Raises
    ------
    WorkersSettingError
        ``ULSCAL_WORKERS`` is set to something other than a positive integer.
    """
    env = os.environ.get(WORKERS_ENV, "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            n = 0
        if n < 1:
            raise WorkersSettingError(f"{WORKERS_ENV}={env!r}: give a positive integer (1: no worker processes)")
    else:
        try:
            n = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            n = os.cpu_count() or 1
    if n_jobs is not None:
        n = min(n, int(n_jobs))
    return max(1, n)
