"""Where parallel work runs: processes on this machine, or Ray core tasks on a cluster.

`TaskPool` takes `Task`s of any kind, submitted as the caller's plan allows, and hands back
each outcome as it finishes; `run_tasks` is the common case (one list, results in task
order). Every task writes its own files under fixed, content-derived names, so the outputs
are byte-identical whichever executor ran them, with how many workers, in which order.

Local: processes from an explicit start method ("workers" of them; one worker runs the tasks
in this process, in submission order). "fork" starts in milliseconds and suits the
numpy/pyarrow decode work; it becomes "forkserver" once torch is imported in this process
(forking a process whose torch has started its thread pools can hang: pytorch#17199). Ray:
one task per job (`num_cpus=1`), retried on another worker when its worker or node dies
(`RAY_SYSTEM_RETRIES`), never on the job's own error; progress advances as tasks complete.
Ray is optional (`pip install 'mmaud-pipe[ray]'`); every node of a cluster needs this
package and the same versions of ray and pyarrow, and the inputs and outputs on a shared
filesystem at the same path.

Every task's own CPU seconds (its process's, threads included) come back with its result
(`TaskPool.task_cpu_s`), so a stage can report how much of its work its driver did.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import socket
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any, TypeVar

from rich.progress import Progress, TaskID

from pipeline.config import Executor
from pipeline.errors import ConfigError
from stages.progress import LocalTicker, Task, Ticker, drain, make_progress, set_channel, worker_channel

T = TypeVar("T")
J = TypeVar("J")

RAY_CANCEL_WAIT_S = 10.0  # how long cancelled tasks get to stop
RAY_SYSTEM_RETRIES = 2  # a task whose worker process or node died runs again, up to this often
RAY_HINT = "pip install 'mmaud-pipe[ray]' (the same ray and pyarrow versions on every node)"
POLL_S = 0.2


def run_tasks(fn: Callable[[J, Ticker], T], tasks: Sequence[Task[J]], *, workers: int, description: str,
              unit: str, quiet: bool = False, start_method: str = "spawn", executor: Executor = Executor.local,
              ray_address: str | None = None) -> list[T]:
    """Run `fn(task.job, ticker)` for every task; results in task order. The first failing
    job's exception is re-raised after the others are cancelled."""
    with make_progress(disable=quiet) as progress:
        bar = progress.add_task(description, total=sum(t.units for t in tasks), unit=unit)
        workers = min(workers, max(len(tasks), 1))
        with TaskPool(progress, workers=workers, start_method=start_method, executor=executor,
                      ray_address=ray_address) as pool:
            handles = [pool.submit(fn, t, bar) for t in tasks]
            results: dict[int, T] = {}
            while pool.pending:
                done = pool.next_done()
                results[done.handle] = done.result()
        return [results[h] for h in handles]


@dataclass(frozen=True)
class Done:
    """A finished task: its handle (from `submit`), and its result or its error."""

    handle: int
    value: Any = None
    error: BaseException | None = None

    def result(self) -> Any:
        if self.error is not None:
            raise self.error
        return self.value


def measured_call(fn: Callable[[J, Ticker], T], job: J, ticker: Ticker) -> tuple[T, float]:
    """The job's result and the CPU seconds its process spent on it."""
    cpu0 = time.process_time()
    result = fn(job, ticker)
    return result, time.process_time() - cpu0


def _worker_call(fn: Callable[[J, Ticker], T], key: str, job: J) -> tuple[T, float]:
    """What a local worker process runs: the job, ticking on the process's channel."""
    return measured_call(fn, job, Ticker(worker_channel(), key))


class TaskPool:
    """Workers for tasks of any kind: `submit` one, `next_done` blocks for the next finished
    one (in finishing order). Leaving the block cancels what is still queued and waits for
    what is running, so no task outlives the caller's temporary files."""

    def __init__(self, progress: Progress, *, workers: int, start_method: str = "spawn",
                 executor: Executor = Executor.local, ray_address: str | None = None) -> None:
        self.progress = progress
        self.task_cpu_s = 0.0  # every finished task's own CPU seconds
        self.inline_cpu_s = 0.0  # the part of it spent in this process (one local worker)
        self._next_handle = 0
        self._bars: dict[str, TaskID] = {}  # task key -> its progress bar
        self._units: dict[int, tuple[TaskID, int]] = {}
        self._inline: deque[tuple[int, Task[Any], Callable[..., Any]]] = deque()
        self._local: dict[Future[Any], int] = {}  # -> handle
        self._ray_refs: dict[Any, tuple[int, str]] = {}  # -> handle, task key (for its errors)
        self._pool: ProcessPoolExecutor | None = None
        self._ray: Any = None
        if executor == Executor.ray:
            self._ray = ray_session(ray_address)
            self._remote = self._ray.remote(num_cpus=1, max_retries=RAY_SYSTEM_RETRIES)(_ray_job)
            self._workspace = os.getcwd()
        elif workers > 1:
            ctx = mp.get_context(start_method_for(start_method))
            self._channel = ctx.Queue()
            self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=set_channel,
                                             initargs=(self._channel,))

    @property
    def pending(self) -> int:
        return len(self._inline) + len(self._local) + len(self._ray_refs)

    def submit(self, fn: Callable[[J, Ticker], Any], task: Task[J], bar: TaskID) -> int:
        """Queue `fn(task.job, ticker)`; its ticks advance `bar`. Keys are unique while pending."""
        handle, self._next_handle = self._next_handle, self._next_handle + 1
        self._bars[task.key] = bar
        self._units[handle] = (bar, task.units)
        if self._ray is not None:
            self._ray_refs[self._remote.remote(fn, task.job, self._workspace)] = (handle, task.key)
        elif self._pool is not None:
            self._local[self._pool.submit(_worker_call, fn, task.key, task.job)] = handle
        else:
            self._inline.append((handle, task, fn))
        return handle

    def next_done(self) -> Done:
        if not self.pending:
            raise RuntimeError("next_done with nothing pending")
        if self._inline:
            return self._run_inline()
        if self._ray is not None:
            return self._next_ray()
        return self._next_local()

    def _finished(self, handle: int, outcome: tuple[Any, float] | None, error: BaseException | None,
                  ticked: bool) -> Done:
        bar, units = self._units.pop(handle)
        if error is not None:
            return Done(handle, error=error)
        assert outcome is not None
        value, cpu_s = outcome
        self.task_cpu_s += cpu_s
        if not ticked:  # a Ray task's ticks go nowhere: its units count when it completes
            self.progress.advance(bar, units)
        return Done(handle, value)

    def _run_inline(self) -> Done:
        handle, task, fn = self._inline.popleft()
        ticker = LocalTicker(self.progress, self._bars[task.key], task.key)
        try:
            outcome = measured_call(fn, task.job, ticker)
        except Exception as err:  # handed to the caller as the job's outcome
            return self._finished(handle, None, err, ticked=True)
        ticker.flush()
        self.inline_cpu_s += outcome[1]
        return self._finished(handle, outcome, None, ticked=True)

    def _next_local(self) -> Done:
        while True:
            done, _ = wait(self._local, timeout=POLL_S, return_when=FIRST_COMPLETED)
            self._drain()
            if done:
                future = min(done, key=lambda f: self._local[f])  # the oldest, so order is stable
                handle = self._local.pop(future)
                error = future.exception()
                return self._finished(handle, None if error else future.result(), error, ticked=True)

    def _next_ray(self) -> Done:
        ray = self._ray
        while True:
            done, _ = ray.wait(list(self._ray_refs), num_returns=1, timeout=0.5)
            if done:
                handle, key = self._ray_refs.pop(done[0])
                try:
                    outcome, error = _ray_result(ray, done[0], key), None
                except Exception as err:  # handed to the caller as the job's outcome
                    outcome, error = None, err
                return self._finished(handle, outcome, error, ticked=False)

    def _drain(self) -> None:
        drain(self._channel, lambda key, n: self.progress.advance(self._bars[key], n))

    def __enter__(self) -> TaskPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self._inline.clear()
        if self._pool is not None:
            for future in self._local:
                future.cancel()
            pending = set(self._local)
            while pending:  # jobs already running finish; keep reading their ticks meanwhile
                _, pending = wait(pending, timeout=POLL_S)
                self._drain()
            self._drain()
            self._pool.shutdown()
            self._channel.close()
        if self._ray is not None and self._ray_refs:
            refs = list(self._ray_refs)
            for ref in refs:
                self._ray.cancel(ref, force=True)
            # cancel returns at once: let the killed tasks go before the caller removes their spill
            self._ray.wait(refs, num_returns=len(refs), timeout=RAY_CANCEL_WAIT_S)
        self._local.clear()
        self._ray_refs.clear()


def start_method_for(requested: str) -> str:
    """`requested`, except that nothing forks once torch is imported here."""
    return "forkserver" if requested == "fork" and "torch" in sys.modules else requested


# --- Ray --------------------------------------------------------------------------------------


def _ray_job(fn: Callable[[J, Ticker], T], job: J, workspace: str) -> tuple[T, float]:
    """What a Ray worker runs: the job, in the driver's working directory (jobs carry paths as
    the user gave them, often relative; the workspace is on a shared filesystem at the same
    path on every node), its ticks going nowhere (progress is per finished task)."""
    try:
        os.chdir(workspace)
    except OSError as err:
        raise ConfigError(f"a Ray node has no {workspace} ({err.strerror}): mount the workspace at the same path "
                          "on every node") from err
    return measured_call(fn, job, Ticker(None, ""))


def ray_session(address: str | None) -> Any:
    """The `ray` module, connected: to the cluster at `address` (else at RAY_ADDRESS), or to a
    new local one (all local cores) when neither is set. A session this process already has
    is reused (tests share one)."""
    try:
        import ray
    except ImportError as err:
        raise ConfigError(f"executor ray needs Ray, which is not installed: {RAY_HINT}") from err
    if ray.is_initialized():
        return ray
    # "local" always starts a new Ray: None would first attach to whatever cluster this
    # machine ran last (/tmp/ray/ray_current_cluster), even a stale one
    address = address or os.environ.get("RAY_ADDRESS") or "local"
    check_reachable(address)
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    except (ConnectionError, TimeoutError, RuntimeError, ValueError) as err:
        where = "a new local Ray" if address == "local" else f"the Ray cluster at {address!r}"
        raise ConfigError(f"cannot reach {where} ({type(err).__name__}: {err}); start it with `ray start --head` "
                          "or fix ray_address (params or --ray-address)") from err
    return ray


def check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """Fail in seconds, not minutes, on a HOST:PORT nothing listens at (Ray itself retries
    for over a minute); "auto", "local" and None are Ray's to resolve."""
    if not address or address in ("auto", "local"):
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        raise ConfigError(f"ray_address {address!r}: expected HOST:PORT, ray://HOST:PORT or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as err:
        raise ConfigError(f"cannot reach the Ray cluster at {address!r} ({err.strerror or err}); start it with "
                          "`ray start --head` there, or fix ray_address (params or --ray-address)") from err


def _ray_result(ray: Any, ref: Any, key: str) -> Any:
    """A task's result; its own error as itself; a node that lacks this package named."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as err:
        cause = getattr(err, "cause", None)
        if isinstance(cause, ModuleNotFoundError):
            raise ConfigError(f"{key}: a Ray node cannot import {cause.name!r}: {RAY_HINT}, and mmaud-pipe "
                              "installed there") from None
        if isinstance(cause, BaseException):
            raise cause from None
        raise ConfigError(f"{key}: the Ray task failed ({_first_line(err)})") from err
    except ray.exceptions.RayError as err:  # a lost worker or node, a cancelled task
        raise ConfigError(f"{key}: the Ray task failed ({_first_line(err)})") from err


def _first_line(err: BaseException) -> str:
    return f"{type(err).__name__}: {(str(err).splitlines() or [''])[0]}"
