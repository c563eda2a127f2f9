"""Run independent trials in parallel: a local process pool, or a Dask cluster.

By default trials run on a :class:`concurrent.futures.ProcessPoolExecutor` over the
local cores (no setup). ``scheduler`` runs them on an existing Dask ``distributed``
cluster given by its address (``tcp://host:port``); ``scheduler="local"`` starts a
throw-away :class:`distributed.LocalCluster` on loopback. Trial functions must be
importable module-level functions taking one picklable task.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from typing import Any, TypeVar

from tqdm import tqdm
from typing_extensions import Self

from ..exceptions import InvalidInputError

T = TypeVar("T")
R = TypeVar("R")
SelfRunner = TypeVar("SelfRunner", bound="TrialRunner")


def local_cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


class TrialRunner:
    """Maps a trial function over tasks with a progress bar; a context manager.

    Args:
        scheduler: Dask scheduler address, ``"local"`` for a loopback LocalCluster, or
            None for a local process pool.
        workers: Local worker processes (default: the local cores); 1 runs serially
            in this process. Ignored with a scheduler address.
        progress: Show a tqdm progress bar over trials (on stderr).
    """

    def __init__(
        self, scheduler: str | None = None, workers: int | None = None, progress: bool = True
    ) -> None:
        if workers is not None and workers < 1:
            raise InvalidInputError(f"workers must be >= 1, got {workers}")
        self.scheduler = scheduler
        self.workers = workers or local_cores()
        self.progress = progress
        self._client: Any = None
        self._cluster: Any = None
        self._pool: Executor | None = None

    @property
    def description(self) -> str:
        """Where the trials ran, for reports."""
        if self.scheduler == "local":
            return "Dask LocalCluster (loopback)"
        if self.scheduler:
            return f"Dask cluster at {self.scheduler}"
        return "serial" if self.workers == 1 else f"local process pool ({self.workers} workers)"

    def __enter__(self) -> Self:
        if self.scheduler:
            from distributed import Client, LocalCluster

            if self.scheduler == "local":
                self._cluster = LocalCluster(
                    host="127.0.0.1",
                    n_workers=self.workers,
                    threads_per_worker=1,
                    dashboard_address=None,
                )
                self._client = Client(self._cluster)
            else:
                self._client = Client(self.scheduler)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Shut down whatever this runner started (never an external cluster)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def _local_pool(self) -> Executor:
        if self._pool is None:
            # forkserver: workers start clean, whatever threads this process holds.
            ctx = multiprocessing.get_context("forkserver")
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx)
        return self._pool

    def map(self, fn: Callable[[T], R], tasks: Sequence[T], desc: str = "trials") -> list[R]:
        """``[fn(t) for t in tasks]``, in order, run where this runner runs things."""
        bar = tqdm(
            total=len(tasks), desc=desc, unit="trial", disable=not self.progress, dynamic_ncols=True
        )
        try:
            if self._client is not None:
                from distributed import as_completed as dask_completed

                futures = self._client.map(fn, list(tasks), pure=False)
                for _ in dask_completed(futures):
                    bar.update()
                return list(self._client.gather(futures))
            if self.workers == 1 or len(tasks) <= 1:
                out = []
                for t in tasks:
                    out.append(fn(t))
                    bar.update()
                return out
            pool = self._local_pool()
            futs = {pool.submit(fn, t): i for i, t in enumerate(tasks)}
            results: list[Any] = [None] * len(tasks)
            for f in as_completed(futs):
                results[futs[f]] = f.result()
                bar.update()
            return results
        finally:
            bar.close()
