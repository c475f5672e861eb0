"""The Dask client of a cohort run: a LocalCluster of worker processes, or an existing scheduler.

- ``workers=N`` (N >= 1): a ``LocalCluster`` of N worker processes with one thread each. A worker
  process keeps its compiled JAX programs for every subject it fits, and a dead worker is
  restarted by its nanny while the scheduler hands its tasks to the others.
- ``workers=0``: one worker thread inside this process (no process start-up: the quickest for one
  subject; a crash of the fit takes the command down with it).
- ``scheduler="tcp://HOST:PORT"``: connect to a running scheduler (``dask scheduler`` plus
  ``dask worker`` processes, or dask-jobqueue's ``SLURMCluster``/``PBSCluster``; see docs/guide/cohort.md).
  Its workers must import the same jaxmesh and read the inputs and ``--out`` at the same paths.

``distributed`` is imported here, when a client is opened, so ``jaxmesh --help`` does not pay it.
"""

from __future__ import annotations

import contextlib
import os
import re

__all__ = ["CONNECT_TIMEOUT", "WORKER_CONFIG", "default_workers", "open_client"]

#: Seconds to wait for a scheduler given by address.
CONNECT_TIMEOUT = 10.0

#: Dask settings of the LocalCluster's workers (for a cluster of your own, set them in its
#: configuration, e.g. ``DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False`` in the workers' environment).
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}

_ADDRESS = re.compile(r"^([a-z][a-z0-9+.-]*://)?[^\s/:]+(:\d+)?$|^[a-z][a-z0-9+.-]*://\[[0-9a-fA-F:]+\](:\d+)?$")


def default_workers(n_tasks: int) -> int:
    """Worker processes when ``--workers`` is not given: one per CPU core, at most one per task;
    0 (in process) for a single task."""
    if n_tasks <= 1:
        return 0
    return max(1, min(os.cpu_count() or 1, n_tasks))


@contextlib.contextmanager
def open_client(*, workers: int | None = None, scheduler: str | None = None, n_tasks: int = 1,
                connect_timeout: float | None = None):
    """Yield a ``distributed.Client`` and close it (and the LocalCluster it started) afterwards.

    Parameters
    ----------
    workers : int or None
        LocalCluster worker processes (0: in process; None: :func:`default_workers`).
    scheduler : str or None
        Address of a running scheduler, e.g. ``tcp://10.0.0.5:8786``; excludes ``workers``.
    n_tasks : int
        Tasks to run, for the default worker count.
    connect_timeout : float or None
        Seconds to wait for the scheduler (None: :data:`CONNECT_TIMEOUT`).

    Raises
    ------
    ValueError
        A negative ``workers``, both options given, a malformed address or an unreachable
        scheduler, with the fix.
    """
    if scheduler is not None and workers is not None:
        raise ValueError("give --workers N (a local cluster) or --scheduler ADDRESS (an existing one), not both")
    if workers is not None and workers < 0:
        raise ValueError(f"--workers {workers} must be >= 0 (0 runs in this process)")
    from distributed import Client, LocalCluster

    if scheduler is not None:
        if not _ADDRESS.match(scheduler):
            raise ValueError(f"--scheduler {scheduler!r} is not a scheduler address; pass tcp://HOST:PORT (the "
                             "address `dask scheduler` prints, or cluster.scheduler_address of dask-jobqueue)")
        connect_timeout = CONNECT_TIMEOUT if connect_timeout is None else connect_timeout
        try:
            client = Client(scheduler, timeout=connect_timeout)
        except (OSError, TimeoutError) as e:
            raise ValueError(f"cannot reach the Dask scheduler at {scheduler!r} within {connect_timeout:g} s "
                             f"({type(e).__name__}); check the address and that the scheduler is running") from None
        try:
            yield client
        finally:
            client.close()
        return
    import dask

    n = default_workers(n_tasks) if workers is None else int(workers)
    kw = dict(n_workers=1, processes=False) if n == 0 else dict(n_workers=n, processes=True)
    # the workers' statistical profiler samples every thread's stack every 10 ms; JAX's tracing is
    # Python-heavy: a worker's first fit (its compilation) took ~1.45x as long with it on (87 vs 60 s, 71 vs 48 s)
    with dask.config.set(WORKER_CONFIG), \
            LocalCluster(threads_per_worker=1, dashboard_address=":0", **kw) as cluster, Client(cluster) as client:
        client.wait_for_workers(kw["n_workers"], timeout=600)
        yield client
