"""Where the evaluation's flights run: one interface, a local process pool and Ray.

A flight is ``fn(job) -> dict`` with ``fn`` a module-level function
(:func:`sanm_companion.eval.runner.execute`) and ``job`` a small frozen dataclass of plain
data (:class:`~sanm_companion.eval.runner.Job`): both pickle, so any engine that can call
a function on a pickled argument in another process can fly a suite. A backend is::

    with backend:                                  # start(): pool, cluster connection
        for index, result in backend.run(fn, jobs):  # in completion order, each index once
            ...

:class:`LocalBackend` is today's ``concurrent.futures`` process pool (``spawn``);
:class:`RayBackend` submits each flight as a Ray task. Another engine (Dask:
``client.submit(fn, job)`` and ``distributed.as_completed``) is a subclass of
:class:`Backend` with the same three methods.

Lost workers: flights are deterministic (lockstep simulation, seeded), so a flight whose
worker died is simply flown again and gives the same numbers. The local pool is rebuilt
and its unfinished flights resubmitted (at most ``retries`` times per suite); on Ray, a
task whose worker process or node died is retried by Ray (``max_retries``) and, should
that give up, resubmitted by the backend (``retries`` more times per flight). A flight
that still cannot be flown is reported as ``status = "error"``; the others are kept.
"""

from __future__ import annotations

import abc
import logging
import multiprocessing
import os
import platform
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING

import numpy

import sanm_companion
from sanm_companion.eval.ray_head import LOOPBACK_ENV
from sanm_companion.eval.runner import failure

if TYPE_CHECKING:
    from sanm_companion.eval.ray_head import LocalRayHead

__all__ = ["Backend", "BackendError", "LocalBackend", "RayBackend", "BACKENDS", "make_backend",
           "worker_versions"]

BACKENDS = ("local", "ray")
DEFAULT_RETRIES = 3


class BackendError(RuntimeError):
    """A backend could not start (not installed, cluster unreachable, mismatched workers)."""


class Backend(abc.ABC):
    """Runs ``fn(job)`` for every job, somewhere, and yields the results as they finish.

    Attributes:
        name: ``"local"``, ``"ray"``, ...
        resubmitted: flights flown again after their worker was lost (this backend's count;
            Ray's own task retries are not seen here).
    """

    name = "?"

    def __init__(self) -> None:
        self.resubmitted = 0

    def start(self) -> None:  # noqa: B027  an optional hook: a backend with nothing to acquire keeps it
        """Acquire what :meth:`run` needs (pool, connection). Raises BackendError."""

    def stop(self) -> None:  # noqa: B027  an optional hook, as start
        """Release it; safe to call twice and after a failed start."""

    def __enter__(self) -> Backend:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @abc.abstractmethod
    def run(self, fn: Callable, jobs: Sequence) -> Iterator[tuple[int, dict]]:
        """Yield ``(index into jobs, fn(jobs[index]))`` in completion order, every index once.

        A job that cannot be flown yields a failure record (``status = "error"``) instead.
        """

    def describe(self) -> dict:
        """What ran the flights, for ``results.json``'s ``meta``."""
        return {"backend": self.name, "resubmitted": self.resubmitted}


def _failure(job, message: str) -> dict:
    return failure(job, message)


class LocalBackend(Backend):
    """Worker processes on this machine (``spawn``: a worker inherits nothing but the job).

    Args:
        jobs: worker processes; 1 runs the flights in this process, one after the other.
        retries: how many times a broken pool (a worker killed) is rebuilt in one run.
    """

    name = "local"

    def __init__(self, jobs: int = 1, retries: int = DEFAULT_RETRIES):
        super().__init__()
        self.jobs = int(jobs)
        self.retries = int(retries)

    def describe(self) -> dict:
        return {**super().describe(), "jobs": self.jobs}

    def run(self, fn: Callable, jobs: Sequence) -> Iterator[tuple[int, dict]]:
        if self.jobs <= 1:
            for i, job in enumerate(jobs):
                yield i, fn(job)
            return
        todo = list(range(len(jobs)))
        restarts = 0
        ctx = multiprocessing.get_context("spawn")
        while todo:
            pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=ctx)
            broken: list[int] = []
            try:
                futures = {pool.submit(fn, jobs[i]): i for i in todo}
                pending = set(futures)
                while pending:
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in finished:
                        i = futures[f]
                        try:
                            r = f.result()
                        except BrokenProcessPool:
                            broken.append(i)        # a worker died: every unfinished flight lands here
                            continue
                        except Exception as exc:  # noqa: BLE001 - e.g. the job did not pickle
                            r = _failure(jobs[i], f"worker failed: {type(exc).__name__}: {exc}")
                        yield i, r
            except BaseException:
                pool.shutdown(wait=True, cancel_futures=True)
                raise
            pool.shutdown(wait=True)
            todo = sorted(broken)
            if todo and restarts >= self.retries:
                for i in todo:
                    yield i, _failure(jobs[i], f"worker failed: the process pool broke {restarts + 1} "
                                               "times (a worker process died)")
                return
            if todo:
                restarts += 1
                self.resubmitted += len(todo)


def worker_versions() -> dict:
    """Versions that must agree between the driver and every worker (Python, this
    package, numpy, JSBSim, Ray) and the host name. Runs on a worker as a Ray task."""

    out = {"host": platform.node(), "python": platform.python_version(),
           "sanm_companion": sanm_companion.__version__, "numpy": numpy.__version__}
    try:
        import jsbsim

        out["jsbsim"] = getattr(jsbsim, "__version__", "?")
    except ImportError as exc:
        out["jsbsim"] = f"missing ({exc})"
    try:
        import ray

        out["ray"] = ray.__version__
    except ImportError:
        out["ray"] = "missing"
    return out


def _loopback_mode() -> bool:
    """True if the imported ray keeps 127.0.0.1 as this node's address (see ray_head.LOOPBACK_ENV)."""
    try:
        from ray._private import ray_constants
    except ImportError:
        return False
    return not getattr(ray_constants, "ENABLE_RAY_CLUSTER", True)


class RayBackend(Backend):
    """Each flight a Ray task (one CPU each), results collected as they finish.

    Args:
        address: the cluster: ``HOST:PORT`` of the head's GCS, or ``"auto"`` (the cluster
            started on this machine with ``ray start``); None: ``RAY_ADDRESS`` if set, else
            a private single-machine cluster started for this run on 127.0.0.1
            (:class:`~sanm_companion.eval.ray_head.LocalRayHead`, ``local_cpus`` CPUs) and
            stopped at the end.
        local_cpus: CPUs of that private cluster.
        task_retries: Ray's ``max_retries`` per task (retries after a worker or node died).
        retries: resubmissions of a flight by this backend once Ray gave up on it.
        window: most tasks in flight at once (default: 4 x the cluster's CPUs, at least 8);
            the rest are submitted as results come back.
        check_versions: refuse to start if a node's worker reports other versions of
            Python, this package, numpy, JSBSim or Ray than the driver.
    """

    name = "ray"

    def __init__(self, address: str | None = None, local_cpus: int = 2, task_retries: int = DEFAULT_RETRIES,
                 retries: int = DEFAULT_RETRIES, window: int | None = None, check_versions: bool = True):
        super().__init__()
        self.address = address
        self.local_cpus = int(local_cpus)
        self.task_retries = int(task_retries)
        self.retries = int(retries)
        self.window = window
        self.check_versions = check_versions
        self.head: LocalRayHead | None = None
        self._connected = False
        self.nodes: list[dict] = []
        self.cpus = 0

    def describe(self) -> dict:
        return {**super().describe(), "address": self.address, "private_cluster": self.head is not None,
                "cluster_cpus": self.cpus, "nodes": self.nodes, "task_retries": self.task_retries}

    def start(self) -> None:
        address = self.address or os.environ.get("RAY_ADDRESS") or None
        if address is None:
            # the private cluster listens on 127.0.0.1 only; the driver must know before ray loads
            if sys.modules.get("ray") is not None and not _loopback_mode():
                raise BackendError("ray was imported before the backend started: set "
                                   + " ".join(f"{k}={v}" for k, v in LOOPBACK_ENV.items())
                                   + " for a private cluster on 127.0.0.1, or give --address")
            os.environ.update(LOOPBACK_ENV)
        os.environ.setdefault("RAY_ENABLE_AUTO_CONNECT", "0")   # never start a cluster behind our back
        try:
            import ray
        except ImportError:
            raise BackendError("--backend ray needs Ray: pip install 'sanm-companion[ray]'") from None
        if ray.is_initialized():
            raise BackendError("this process is already connected to Ray; the backend makes its own connection")
        try:
            if address is None:
                from sanm_companion.eval.ray_head import LocalRayHead, RayHeadError

                self.head = LocalRayHead(num_cpus=self.local_cpus)
                try:
                    address = self.head.start()
                except RayHeadError as exc:
                    raise BackendError(f"could not start a local Ray cluster: {exc}") from None
            self.address = address
            try:
                ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False,
                         configure_logging=True)
            except Exception as exc:  # noqa: BLE001 - ConnectionError, ValueError, ...
                raise BackendError(f"cannot connect to the Ray cluster at {address}: "
                                   f"{type(exc).__name__}: {exc}") from None
            self._connected = True
            self.cpus = int(ray.cluster_resources().get("CPU", 0))
            if self.cpus < 1:
                raise BackendError(f"the Ray cluster at {address} offers no CPU")
            if self.check_versions:
                self._check_nodes(ray)
        except BaseException:
            self.stop()
            raise

    def _check_nodes(self, ray) -> None:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        mine = worker_versions()
        probe = ray.remote(num_cpus=0, max_retries=self.task_retries)(worker_versions)
        alive = [n for n in ray.nodes() if n.get("Alive")]
        refs = [probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)).remote()
                for n in alive]
        try:
            got = ray.get(refs, timeout=300)
        except Exception as exc:  # noqa: BLE001 - e.g. the package is missing on a node
            raise BackendError(f"a Ray node could not run this package's code (is sanm-companion "
                               f"installed there?): {type(exc).__name__}: {str(exc).splitlines()[0]}") from None
        self.nodes = []
        for n, v in zip(alive, got, strict=True):
            ip = n.get("NodeManagerAddress", "?")
            self.nodes.append({"ip": ip, "cpus": n.get("Resources", {}).get("CPU", 0), **v})
            bad = [f"{k} {v[k]} (driver {mine[k]})" for k in mine if k != "host" and v.get(k) != mine[k]]
            if bad:
                raise BackendError(f"Ray node {ip} ({v.get('host')}) has other versions than this "
                                   f"machine: {', '.join(bad)}; install the same on every node")

    def stop(self) -> None:
        if self._connected:
            import ray

            try:
                ray.shutdown()
            finally:
                self._connected = False
        if self.head is not None:
            self.head.stop()
            self.head = None

    def run(self, fn: Callable, jobs: Sequence) -> Iterator[tuple[int, dict]]:
        import ray
        from ray import exceptions as rx

        if not self._connected:
            raise BackendError("RayBackend.run before start()")
        lost = tuple(getattr(rx, n) for n in ("WorkerCrashedError", "NodeDiedError", "ObjectLostError",
                                              "OwnerDiedError", "LocalRayletDiedError", "RaySystemError")
                     if hasattr(rx, n))
        task = ray.remote(num_cpus=1, max_retries=self.task_retries, retry_exceptions=False)(fn)
        window = self.window or max(8, 4 * self.cpus)
        queue = list(range(len(jobs)))[::-1]       # pop() from the end: submission in job order
        attempts = [0] * len(jobs)
        refs: dict = {}

        def submit(i: int) -> None:
            attempts[i] += 1
            refs[task.remote(jobs[i])] = i

        try:
            while queue and len(refs) < window:
                submit(queue.pop())
            while refs:
                done, _ = ray.wait(list(refs), num_returns=min(len(refs), 16), timeout=0.5)
                for ref in done:
                    i = refs.pop(ref)
                    try:
                        r = ray.get(ref)
                    except lost as exc:
                        if attempts[i] <= self.retries:
                            self.resubmitted += 1
                            submit(i)
                            continue
                        r = _failure(jobs[i], f"worker lost {attempts[i]} times: {type(exc).__name__}: "
                                              f"{str(exc).splitlines()[0] if str(exc) else ''}")
                    except Exception as exc:  # noqa: BLE001 - e.g. the code would not load on the worker
                        r = _failure(jobs[i], f"worker failed: {type(exc).__name__}: "
                                              f"{str(exc).splitlines()[0] if str(exc) else ''}")
                    yield i, r
                while queue and len(refs) < window:
                    submit(queue.pop())
        except BaseException:
            for ref in list(refs):
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # noqa: BLE001 - best effort on the way out
                    pass
            raise


def make_backend(name: str, *, jobs: int = 1, address: str | None = None,
                 retries: int = DEFAULT_RETRIES) -> Backend:
    """The backend called ``name`` (``"local"`` or ``"ray"``), not started yet.

    Args:
        jobs: local worker processes; for Ray without an address, the CPUs of the private
            cluster (with an address, the cluster's CPUs decide).
        address: Ray cluster address (Ray only).
        retries: see :class:`LocalBackend` and :class:`RayBackend`.
    """
    if name == "local":
        if address is not None:
            raise BackendError("--address is for --backend ray")
        return LocalBackend(jobs, retries=retries)
    if name == "ray":
        return RayBackend(address, local_cpus=jobs, task_retries=retries, retries=retries)
    raise BackendError(f"unknown backend {name!r} (known: {', '.join(BACKENDS)})")
