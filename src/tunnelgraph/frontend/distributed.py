"""Where the front-end's per-chunk work runs: in-process, a process pool, or Dask.

One abstraction for every parallel stage of the front-end (the registration passes of
`run.py`, the media extraction of `media.py`): `executor(settings, n_jobs)` is a context
manager giving an object whose `map(fn, jobs)` yields `fn(job)` for every job, **in the jobs'
order**, whatever ran them. The callers cut the work into the same fixed chunks in every mode
and merge the results in order, so the output is byte-identical in every mode and for every
worker count (tests/frontend/test_dask.py).

Modes (`ExecutorSettings.mode`):
- ``serial``: in this process, one job after the other;
- ``processes``: a `concurrent.futures.ProcessPoolExecutor` of `workers` processes, each
  worker's BLAS / OpenMP held to one thread (`process_pool`); serial for one worker or one
  job, as before this module;
- ``dask``: a `distributed.Client`, either on a `LocalCluster(n_workers=workers,
  threads_per_worker=1, processes=True)` created and closed around the stage, or on an
  existing scheduler given by its address (``tcp://HOST:PORT``), which we connect to and
  disconnect from but never shut down. The jobs are scattered to the workers first (each chunk
  is megabytes of pixels, too large to travel inside the task graph).

As in gtsfm, a LocalCluster is the default Dask deployment and a real cluster is one address
away; `dask` is imported only when the Dask mode is used.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, Protocol, TypeVar

from ..errors import TunnelgraphError

if TYPE_CHECKING:
    from ..config import FrontendConfig

log = logging.getLogger(__name__)

ExecutorKind = Literal["serial", "processes", "dask"]
J = TypeVar("J")
R = TypeVar("R")


class SchedulerError(TunnelgraphError):
    """A Dask scheduler given by address cannot be reached."""


@dataclass(frozen=True)
class ExecutorSettings:
    """How the per-chunk work is run.

    kind: serial, processes or dask (see the module doc). workers: processes (processes mode)
    or LocalCluster workers (dask mode without a scheduler). scheduler: address of a running
    Dask scheduler (``tcp://HOST:PORT``); when given, the mode is dask whatever `kind` says.
    connect_timeout_s: how long (s) to try reaching that scheduler before giving up.
    """

    kind: ExecutorKind = "processes"
    workers: int = 2
    scheduler: str | None = None
    connect_timeout_s: float = 10.0

    @property
    def mode(self) -> ExecutorKind:
        """The mode that runs: dask when a scheduler address is given, else `kind`."""
        return "dask" if self.scheduler else self.kind


def executor_settings(cfg: FrontendConfig) -> ExecutorSettings:
    """The executor of the `frontend` config section (`executor`, `workers`, `scheduler`)."""
    return ExecutorSettings(cfg.executor, cfg.workers, cfg.scheduler, cfg.scheduler_timeout_s)


class Executor(Protocol):
    """Runs `fn` on every job and yields the results in the jobs' order."""

    def map(self, fn: Callable[[J], R], jobs: Sequence[J]) -> Iterator[R]:
        """`fn(job)` for every job of `jobs`, in order (lazily: a result as soon as it and
        every earlier one are done)."""
        ...


def _one_thread() -> None:
    """A pool worker's initialiser: its BLAS and OpenMP thread pools held to one thread.

    The workers are forked from a process whose BLAS already sized its pool to every core,
    so without this `workers` processes each run that many threads: on 2 cores two workers
    registered 16 frames/s, fewer than one process alone (23), and 39 frames/s with the
    limit (session 37). One thread per worker is also what Dask's workers get (Dask sets
    OMP / MKL / OPENBLAS_NUM_THREADS=1 for the processes it spawns). The results do not
    change: on 2,048 frames of the 30 m survey the pool's registrations are the same bytes as
    those of the serial path, whose BLAS runs a thread per core (tools/bench_dask.py)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)


def process_pool(workers: int) -> ProcessPoolExecutor:
    """A process pool of `workers` processes, each with one BLAS / OpenMP thread (`_one_thread`);
    the pool of the ``processes`` mode, which every parallel stage runs on through
    `executor` / `run_ordered` (front-end chunks, media extraction, simulation, rendering)."""
    return ProcessPoolExecutor(max_workers=workers, initializer=_one_thread)


class _Serial:
    def map(self, fn: Callable[[J], R], jobs: Sequence[J]) -> Iterator[R]:
        return (fn(j) for j in jobs)


class _Pool:
    def __init__(self, pool: ProcessPoolExecutor) -> None:
        self._pool = pool

    def map(self, fn: Callable[[J], R], jobs: Sequence[J]) -> Iterator[R]:
        return self._pool.map(fn, jobs)


class _Dask:
    def __init__(self, client: Any) -> None:
        self._client = client

    def map(self, fn: Callable[[J], R], jobs: Sequence[J]) -> Iterator[R]:
        c = self._client
        data = c.scatter(list(jobs), hash=False)  # to the workers directly, round robin
        futures = c.map(fn, data, pure=False)
        try:
            for fut in futures:
                yield fut.result()
        except BaseException:  # an error or an abandoned generator: drop the pending work
            c.cancel(futures)
            raise


def _connect(address: str, timeout_s: float) -> Any:
    """A `distributed.Client` on the scheduler at `address`, or SchedulerError."""
    from distributed import Client

    try:
        return Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise SchedulerError(
            f"{address}: cannot reach the Dask scheduler within {timeout_s:g} s "
            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else 'no reply'}); "
            "is it running? (--scheduler / frontend.scheduler)"
        ) from None


def check_scheduler(settings: ExecutorSettings) -> None:
    """Fail early (SchedulerError) when `settings` name a scheduler that cannot be reached;
    nothing to check for the other modes."""
    if settings.mode == "dask" and settings.scheduler:
        _connect(settings.scheduler, settings.connect_timeout_s).close()


@contextmanager
def executor(settings: ExecutorSettings, n_jobs: int | None = None) -> Iterator[Executor]:
    """The executor of `settings`, open for the duration of the `with` block.

    n_jobs: how many jobs will be mapped (None: unknown); processes mode with one worker or
    one job runs serially, as a pool would only add start-up time. Dask mode always uses
    Dask (so that a benchmark of one Dask worker measures Dask).
    """
    mode = settings.mode
    if mode == "serial" or (
        mode == "processes" and (settings.workers <= 1 or (n_jobs is not None and n_jobs <= 1))
    ):
        yield _Serial()
    elif mode == "processes":
        with process_pool(settings.workers) as pool:
            yield _Pool(pool)
    elif settings.scheduler:
        with _quiet_dask():
            client = _connect(settings.scheduler, settings.connect_timeout_s)
            log.info("dask: scheduler %s", settings.scheduler)
            try:
                yield _Dask(client)
            finally:
                client.close()  # disconnect only: the cluster is not ours to shut down
    else:
        from distributed import Client, LocalCluster

        with (
            _quiet_dask(),
            LocalCluster(
                n_workers=settings.workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=":0",  # any free port: its HTTP server starts regardless
                silence_logs=logging.WARNING,
            ) as cluster,
            Client(cluster, set_as_default=False) as client,
        ):
            log.info("dask: LocalCluster of %d worker processes", settings.workers)
            yield _Dask(client)


@contextmanager
def _quiet_dask() -> Iterator[None]:
    """The `distributed` loggers at WARNING while our cluster lives (its INFO lines, one per
    worker start and task cancel, would drown the front-end's log)."""
    lg = logging.getLogger("distributed")
    level = lg.level
    lg.setLevel(max(level, logging.WARNING))
    try:
        yield
    finally:
        lg.setLevel(level)


def run_ordered(
    settings: ExecutorSettings,
    fn: Callable[[J], R],
    jobs: Sequence[J],
    progress: Callable[[J], None] | None = None,
    pool: Executor | None = None,
) -> list[R]:
    """`[fn(j) for j in jobs]` on the executor of `settings` (or on the open `pool`), calling
    `progress(job)` as each result arrives in order."""

    def collect(ex: Executor) -> list[R]:
        out: list[R] = []
        for job, res in zip(jobs, ex.map(fn, jobs), strict=True):
            out.append(res)
            if progress:
                progress(job)
        return out

    if pool is not None:
        return collect(pool)
    with executor(settings, len(jobs)) as ex:
        return collect(ex)
