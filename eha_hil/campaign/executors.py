"""Where a campaign's runs go: this process, a local process pool, or a Dask cluster.

Both pools start their workers afresh (a fork server, Dask's spawned processes): a script that
calls :func:`run_tasks` keeps its own work under ``if __name__ == "__main__":``, as
multiprocessing and Dask ask of it.

Each executor yields the rows as their runs finish, in whatever order that is; a row depends
only on its :class:`~eha_hil.campaign.runs.RunTask` (the sample's values travel with it), so
every executor gives the same rows. Closing the iterator early (Ctrl-C, an error) cancels the
runs not yet done and releases the workers: the pool is terminated, the Dask futures cancelled,
and a cluster this process started is closed.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager

from eha_hil.config import ConfigError

from . import runs
from .runs import RunTask

EXECUTORS = ("local", "dask")
# what every run imports, loaded once in the fork server rather than in each worker (and the
# command line's modules, which a worker of eha-hil imports again as its main module's)
PRELOAD = ["eha_hil.cli", "eha_hil.campaign.runs", "eha_hil.runs.lockstep", "scipy.signal"]


def default_jobs() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:      # not on Linux
        return os.cpu_count() or 1


def run_tasks(tasks: Sequence[RunTask], executor: str = "local", jobs: int | None = None,
              scheduler: str | None = None) -> Iterator[dict]:
    """The rows of ``tasks`` as they finish. ``local``: ``jobs`` processes (1, or a single
    task: this process); ``dask``: the scheduler at ``scheduler``, else a cluster of ``jobs``
    worker processes on 127.0.0.1 for this campaign alone."""
    jobs = default_jobs() if jobs is None else jobs
    if executor == "dask":
        return _dask(tasks, jobs, scheduler)
    if executor != "local":
        raise ValueError(f"unknown executor {executor!r}; known: {', '.join(EXECUTORS)}")
    if jobs <= 1 or len(tasks) <= 1:
        return _here(tasks)
    return _pool(tasks, jobs)


def _here(tasks: Sequence[RunTask]) -> Iterator[dict]:
    for task in tasks:
        yield runs.run_one(task)


def _quiet_worker() -> None:
    # Ctrl-C reaches the whole process group: the parent alone answers it (keeps the rows,
    # terminates the pool); a worker interrupted mid-run would only print a traceback
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _start_method() -> multiprocessing.context.BaseContext:
    """Workers forked from a fork server: a process of its own, started afresh with the run's
    modules imported and no thread but its own. A fork of this process would copy whatever
    its threads hold at that instant (a log writer's lock, a bus's receive thread): a worker
    then waits on a lock no thread of its own will release."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(PRELOAD)
        return context
    return multiprocessing.get_context("spawn")


def _pool(tasks: Sequence[RunTask], jobs: int) -> Iterator[dict]:
    pool = _start_method().Pool(min(jobs, len(tasks)), initializer=_quiet_worker)
    try:
        yield from pool.imap_unordered(runs.run_one, tasks, chunksize=1)
        pool.close()
    finally:
        pool.terminate()
        pool.join()


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored while the cluster's worker processes start, so that they ignore it too:
    a Ctrl-C reaches the whole process group, and only this process should answer it (the
    workers would print a traceback each). A Ctrl-C within those seconds is lost."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _dask(tasks: Sequence[RunTask], jobs: int, scheduler: str | None) -> Iterator[dict]:
    from distributed import Client, LocalCluster, as_completed

    with ExitStack() as stack:
        if scheduler:
            try:
                client = stack.enter_context(Client(scheduler))
            except OSError as err:      # no scheduler there, or it did not answer in time
                raise ConfigError("--scheduler", f"{scheduler}: {err}") from None
        else:
            with _sigint_ignored():     # what the worker processes inherit
                cluster = stack.enter_context(LocalCluster(
                    n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                    dashboard_address=None, silence_logs=logging.ERROR))
            client = stack.enter_context(Client(cluster))
        futures = client.map(runs.run_one, list(tasks), pure=False)
        try:
            for future in as_completed(futures):
                yield future.result()
        finally:
            client.cancel([f for f in futures if not f.done()])
