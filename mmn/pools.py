"""Where independent work units run: in this process, in a local pool of single-threaded
processes, or on an existing Dask cluster.

The kit's per-unit work (a traversal's sensor data, a submap's mining, a submap's query images)
goes through :func:`process_pool`, which yields a ``concurrent.futures`` executor: a local
``ProcessPoolExecutor`` (spawned, one thread each), or, when a scheduler address is given (the
``scheduler`` argument, ``--scheduler`` or ``$MMN_SCHEDULER``), the executor of a Dask
``distributed`` client. Dask rather than Ray: its client hands out a ``concurrent.futures``
executor, so the kit's pool code is the same for both; it installs as pure-Python wheels; and it
needs no object store or cluster runtime beyond ``dask scheduler`` / ``dask worker`` processes.
The cluster's workers must import the same ``mmn`` and see the same files at the same paths (a
shared file system), and run one thread each (``dask worker --nthreads 1``): a work unit keeps
per-process caches.

Example:
    >>> from mmn.pools import process_pool
    >>> with process_pool(2) as pool:                                   # doctest: +SKIP
    ...     squares = [f.result() for f in [pool.submit(pow, k, 2) for k in range(4)]]
"""

from __future__ import annotations

import contextlib
import os
import warnings
from typing import Callable, Iterator

from .errors import ConfigError, DependencyError, MMNWarning
from .utils import SINGLE_THREAD_ENV, temporary_environ

#: The environment variable that points every stage at a Dask scheduler (``tcp://host:8786``).
SCHEDULER_ENV = "MMN_SCHEDULER"


def scheduler_address(scheduler: str | None = None) -> str | None:
    """The Dask scheduler to use: ``scheduler``, else ``$MMN_SCHEDULER``, else None (local)."""
    address = scheduler or os.environ.get(SCHEDULER_ENV) or None
    return None if address in (None, "", "local") else address


def local_workers(workers: int | None, units: int, default: int = 2) -> int:
    """Local worker processes: ``workers`` (None: ``default``), at most the machine's cores and
    the number of work units; 1 means this process.

    Raises:
        ConfigError: ``workers`` < 1.
    """
    n = default if workers is None else int(workers)
    if n < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    return max(1, min(n, os.cpu_count() or 1, max(int(units), 1)))


@contextlib.contextmanager
def process_pool(workers: int, initializer: Callable | None = None, initargs: tuple = (),
                 scheduler: str | None = None) -> Iterator:
    """An executor for independent work units, or None: run them in this process.

    Args:
        workers: local processes (1: None is yielded, unless a scheduler is given).
        initializer: run once in every worker process before its first unit (with ``initargs``).
        scheduler: a Dask scheduler address (default ``$MMN_SCHEDULER``; see :func:`scheduler_address`).

    Yields:
        A ``concurrent.futures.Executor`` (``submit`` returns a ``concurrent.futures.Future``), or None.

    Raises:
        DependencyError: a scheduler is named and ``distributed`` is not installed.
    """
    address = scheduler_address(scheduler)
    if address is not None:
        with _dask_executor(address, initializer, initargs) as pool:
            yield pool
        return
    if workers <= 1:
        yield None
        return
    import concurrent.futures as cf
    import multiprocessing as mp

    with temporary_environ(SINGLE_THREAD_ENV), cf.ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=initializer, initargs=initargs) as pool:
        yield pool


@contextlib.contextmanager
def _dask_executor(address: str, initializer: Callable | None, initargs: tuple) -> Iterator:
    try:
        from distributed import Client
    except ImportError as e:
        raise DependencyError(f"{SCHEDULER_ENV}/--scheduler {address!r} needs Dask: pip install distributed") from e
    with Client(address, set_as_default=False) as client:
        threads = client.nthreads()
        if not threads:
            raise ConfigError(f"the Dask scheduler at {address} has no workers")
        many = {w: n for w, n in threads.items() if n > 1}
        if many:
            warnings.warn(f"Dask workers with more than one thread ({len(many)} of {len(threads)}): the kit's "
                          "work units keep per-process caches; start them with --nthreads 1", MMNWarning,
                          stacklevel=3)
        if initializer is not None:
            client.run(initializer, *initargs)
        yield client.get_executor(pure=False)


def add_scheduler_argument(parser) -> None:
    """``--scheduler ADDRESS``: run the stage's work units on a Dask cluster (see :mod:`mmn.pools`)."""
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help=f"a Dask scheduler (tcp://host:8786) whose workers run the work units "
                             f"(default ${SCHEDULER_ENV}, else local processes)")
