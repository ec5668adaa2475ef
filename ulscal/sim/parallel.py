"""Independent renders on several cores: a process pool that keeps the order of its jobs.

The virtual scanner's images are pure functions of their seeds and poses, so rendering them in
worker processes gives the same bytes as rendering them one after the other; only the wall time
changes. `worker_count` is the number of processes to use: ``ULSCAL_WORKERS`` when set (1 turns
the pool off), else the cores this process may run on. The workers start from a fork server
(not a fork of a process that may hold threads — a progress bar's monitor, OpenMP's pool in
Open3D's ray casting — which can deadlock the child); like every spawned `multiprocessing`
worker they import the calling script again, so a script that uses them must guard its top
level with ``if __name__ == "__main__":``. Library functions therefore use one process unless
asked (the CLI asks). The fork server is one per process: the first pool's ``preload`` and the
environment of that moment are what every later pool's workers start from.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor

from ulscal.cores import WORKERS_ENV, worker_count

__all__ = ["worker_count", "run_ordered", "WORKERS_ENV"]


def run_ordered(fn: Callable, jobs: Iterable[tuple], *, workers: int | None = None,
                on_done: Callable[[], None] | None = None, preload: Iterable[str] = (),
                initializer: Callable | None = None, initargs: tuple = (), max_ahead: int | None = None) -> Iterator:
    """``fn(*job)`` for every job, in worker processes, yielded in the order of ``jobs``.

    Parameters
    ----------
    fn : callable
        A module-level function (it is pickled by name); its results are pickled back.
    jobs : iterable of tuple
        Arguments of each call (taken as the pool has room: a generator is fine).
    workers : int, optional
        Processes (default `worker_count`); 1 runs the jobs here, one after the other.
    on_done : callable, optional
        Called once per job as its result is yielded (a progress bar's update).
    preload : iterable of str
        Modules the fork server imports once, so that each worker starts warm.
    initializer, initargs : optional
        Run once in each worker before its first job (here too with one worker).
    max_ahead : int, optional
        Jobs submitted ahead of the one being waited for (default 4 per worker): bounds the
        work lost when the caller stops early and the results held.

    Yields
    ------
    The results, in the order of ``jobs``. An exception in a job is raised here and the jobs
    not yet started are cancelled; closing the generator cancels them too.
    """
    n = worker_count() if workers is None else max(1, int(workers))
    if n <= 1:
        if initializer is not None:
            initializer(*initargs)
        for job in jobs:
            r = fn(*job)
            if on_done is not None:
                on_done()
            yield r
        return
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(list(preload))
    ahead = max(n, int(max_ahead) if max_ahead is not None else 4 * n)
    todo = iter(enumerate(jobs))
    pending: dict = {}
    pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=initializer, initargs=tuple(initargs))
    try:
        def fill():
            while len(pending) < ahead:
                try:
                    k, job = next(todo)
                except StopIteration:
                    return
                pending[k] = pool.submit(fn, *job)

        fill()
        k = 0
        while pending:
            r = pending.pop(k).result()
            k += 1
            fill()
            if on_done is not None:
                on_done()
            yield r
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
