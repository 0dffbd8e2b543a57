"""Where the map build's tasks run: one interface (``Executor.map``), two engines.

- ``LocalExecutor`` (the default): the tasks run in this process one after the other (``workers=1``), or in a pool
  of ``workers`` fresh ("spawn") worker processes on this machine.
- ``RayExecutor``: every task is a Ray task, on a local Ray instance or on a cluster (``address``). A task whose
  worker process dies (killed, out of memory, node lost) is retried up to ``max_retries`` times.

A task is a top-level function of one small, picklable argument (paths, poses, settings) that returns a small
result; the bulky data (images, feature maps, Gaussians, features) goes through files in the build folder, which
every worker must see (one machine, or a shared file system on a cluster). So a task carries no giant pickled
argument, a retried task starts from the files its inputs are in, and the two executors run the same functions on
the same inputs: they build the same map. Tasks write their outputs atomically (temporary name, then rename), so
a killed attempt never leaves a file that looks complete.

``map`` shows one progress bar over the tasks of a stage and returns the results in the order of the items.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from typing import Any

log = logging.getLogger(__name__)

EXECUTORS = ("local", "ray")


class ExecutorError(RuntimeError):
    """The executor cannot start, or a task failed for good (after its retries); the message names the task."""


def _run_task(fn: Callable[[Any], Any], item: Any, threads: int) -> Any:
    """The body of every task in a worker process: torch gets the task's share of the cores, then ``fn(item)``."""
    import torch

    torch.set_num_threads(max(1, int(threads)))
    return fn(item)


class Executor:
    """Runs ``fn(item)`` for each item of a stage; ``close`` releases what the executor started."""

    name = "executor"
    threads_per_task = 1  # torch threads a task gets (what a task that sets its own threads should use)

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any], *, desc: str, unit: str = "task",
            progress: bool = True) -> list:
        raise NotImplementedError

    def info(self) -> dict:
        """What ran the build, for the manifest's built_by."""
        return {"name": self.name}

    def close(self) -> None:
        pass

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _bar(total: int, enabled: bool, desc: str, unit: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit)


class LocalExecutor(Executor):
    """workers = 1: in this process, with this process's torch threads. workers > 1: a pool of that many
    spawned processes ("spawn": torch and fork do not mix), each with cpu_count // workers torch threads."""

    name = "local"

    def __init__(self, workers: int = 1) -> None:
        if int(workers) < 1:
            raise ExecutorError(f"the local executor needs workers >= 1, got {workers}")
        self.workers = int(workers)
        if self.workers == 1:
            import torch

            self.threads_per_task = torch.get_num_threads()  # in this process: leave its setting as it is
        else:
            self.threads_per_task = max(1, (os.cpu_count() or 1) // self.workers)

    def info(self) -> dict:
        return {"name": self.name, "workers": self.workers}

    def map(self, fn, items, *, desc, unit="task", progress=True) -> list:
        items = list(items)
        bar = _bar(len(items), progress, desc, unit)
        try:
            if self.workers == 1 or len(items) <= 1:
                results = []
                for item in items:
                    results.append(fn(item))
                    if bar is not None:
                        bar.update()
                return results
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            threads = self.threads_per_task
            with ProcessPoolExecutor(max_workers=min(self.workers, len(items)),
                                     mp_context=mp.get_context("spawn")) as pool:
                futures = {pool.submit(_run_task, fn, item, threads): k for k, item in enumerate(items)}
                out: list = [None] * len(items)
                for f in as_completed(futures):
                    out[futures[f]] = f.result()
                    if bar is not None:
                        bar.update()
                return out
        finally:
            if bar is not None:
                bar.close()


class RayExecutor(Executor):
    """Ray tasks of ``cpus_per_task`` CPUs each (the task's torch threads).

    address None: a local Ray instance with ``num_cpus`` CPUs (all of this machine's when None), on loopback only
    and without the dashboard; "auto" or "HOST:PORT": an existing cluster (the package and the build folder must
    be reachable from every node). If Ray is already initialised in this process that instance is used and left
    running. ``max_retries``: how often a task whose worker died is run again. ``init_kwargs``: further
    ``ray.init`` arguments (e.g. ``_temp_dir``).
    """

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, cpus_per_task: int = 1,
                 max_retries: int = 3, init_kwargs: dict | None = None) -> None:
        if address is None:
            # A private instance on this machine stays on loopback: Ray otherwise binds its services to the
            # machine's address on every interface. Ray reads this when it is first imported.
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        try:
            import ray
        except ImportError:
            raise ExecutorError("--executor ray needs the ray package (pip install 'hi2gsloc_ros[ray]')") from None
        if cpus_per_task < 1 or max_retries < 0:
            raise ExecutorError(f"need cpus_per_task >= 1 and max_retries >= 0, got {cpus_per_task}, {max_retries}")
        self.cpus_per_task = self.threads_per_task = int(cpus_per_task)
        self.max_retries = int(max_retries)
        self._started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"log_to_driver": False, **(init_kwargs or {})}
            if address is None:
                kwargs.setdefault("include_dashboard", False)
                kwargs.setdefault("num_cpus", num_cpus)
            try:
                ray.init(address=address, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise ExecutorError(f"cannot start or reach Ray at {address or 'a local instance'}: "
                                    f"{' '.join(str(e).split())}") from e
            self._started = True
            if address is None and not ray.util.get_node_ip_address().startswith("127."):
                log.warning("the local Ray instance listens on %s, not only on loopback (ray was imported before "
                            "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 could be set)", ray.util.get_node_ip_address())
        self._ray = ray
        self.address = address

    def info(self) -> dict:
        res = self._ray.cluster_resources()
        return {"name": self.name, "address": self.address or "local", "cluster_cpus": float(res.get("CPU", 0)),
                "cpus_per_task": self.cpus_per_task, "max_retries": self.max_retries}

    def map(self, fn, items, *, desc, unit="task", progress=True) -> list:
        ray = self._ray
        items = list(items)
        # Retried: a worker that died (system failure) and an OSError (a shared file system's hiccup); a task's
        # own errors (bad input) are not retried, they would fail the same way again.
        remote = ray.remote(num_cpus=self.cpus_per_task, max_retries=self.max_retries,
                            retry_exceptions=[OSError])(_run_task)
        fn_ref = ray.put(fn)
        refs = [remote.remote(fn_ref, item, self.cpus_per_task) for item in items]
        index = {r: k for k, r in enumerate(refs)}
        bar = _bar(len(items), progress, desc, unit)
        out: list = [None] * len(items)
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for r in done:
                    k = index[r]
                    try:
                        out[k] = ray.get(r)
                    except ray.exceptions.RayTaskError as e:
                        raise e.as_instanceof_cause() from None  # the task's own exception type (BuildError, ...)
                    except ray.exceptions.RayError as e:
                        raise ExecutorError(f"{desc}: task {k} of {len(items)} failed after {self.max_retries} "
                                            f"retries: {type(e).__name__}: {' '.join(str(e).split())[:300]}") from e
                    if bar is not None:
                        bar.update()
        except BaseException:
            for r in pending:
                ray.cancel(r, force=True)
            raise
        finally:
            if bar is not None:
                bar.close()
        return out

    def close(self) -> None:
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()
        self._started = False


def create_executor(name: str = "local", workers: int = 1, address: str | None = None, **ray_kwargs) -> Executor:
    """``--executor`` / ``--ray-address`` / ``--workers`` of the CLI -> an Executor. For Ray, workers (when > 0) is
    the number of CPUs of a local instance (one task per CPU); with an address the cluster decides."""
    if name == "local":
        return LocalExecutor(workers)
    if name == "ray":
        num_cpus = None if address is not None else workers
        return RayExecutor(address=address, num_cpus=num_cpus, **ray_kwargs)
    raise ExecutorError(f"--executor must be one of {EXECUTORS}, got {name!r}")


__all__ = ["EXECUTORS", "Executor", "ExecutorError", "LocalExecutor", "RayExecutor", "create_executor"]
