"""Where parallel work runs: processes on this machine, or Ray core tasks on a cluster.

Both take the same `Task`s and a module-level function `fn(job, ticker)` and return the
results in task order, whatever order the work finished in; every task writes its own files
under fixed, content-derived names, so the outputs are byte-identical whichever executor ran
them and with how many workers.

Local: processes from an explicit start method. "fork" starts in milliseconds and suits the
numpy/pyarrow decode work; it becomes "forkserver" once torch is imported in this process
(forking a process whose torch has started its thread pools can hang: pytorch#17199). Ray:
one task per job (`num_cpus=1`); progress advances as tasks complete; a job's own error is
raised here as itself. Ray is optional (`pip install 'mmaud-pipe[ray]'`); every node of a
cluster needs this package and the same versions of ray and pyarrow, and the inputs and
outputs on a shared filesystem at the same path.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import socket
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, TypeVar

from pipeline.config import Executor
from pipeline.errors import ConfigError
from stages.progress import LocalTicker, Task, Ticker, drain, make_progress, set_channel, ticked_call

T = TypeVar("T")
J = TypeVar("J")

RAY_CANCEL_WAIT_S = 10.0  # how long cancelled tasks get to stop
RAY_HINT = "pip install 'mmaud-pipe[ray]' (the same ray and pyarrow versions on every node)"


def run_tasks(fn: Callable[[J, Ticker], T], tasks: Sequence[Task[J]], *, workers: int, description: str,
              unit: str, quiet: bool = False, start_method: str = "spawn", executor: Executor = Executor.local,
              ray_address: str | None = None) -> list[T]:
    """Run `fn(task.job, ticker)` for every task; results in task order. The first failing
    job's exception is re-raised after the others are cancelled."""
    with make_progress(disable=quiet) as progress:
        overall = progress.add_task(description, total=sum(t.units for t in tasks), unit=unit)
        if executor == Executor.ray:
            return _run_ray(fn, tasks, ray_address, lambda n: progress.advance(overall, n))
        if workers <= 1 or len(tasks) <= 1:
            return [fn(t.job, LocalTicker(progress, overall, t.key)) for t in tasks]
        ctx = mp.get_context(start_method_for(start_method))
        channel = ctx.Queue()
        with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=ctx, initializer=set_channel,
                                 initargs=(channel,)) as pool:
            futures = {pool.submit(ticked_call, fn, t.key, t.job): i for i, t in enumerate(tasks)}
            pending = set(futures)
            results_by_index: dict[int, T] = {}
            try:
                while pending:
                    done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                    drain(channel, progress, overall)
                    for fut in done:
                        err = fut.exception()
                        if err is not None:
                            raise err
                        results_by_index[futures[fut]] = fut.result()
            finally:
                for other in pending:
                    other.cancel()
                while pending:  # jobs already running finish; keep reading their ticks meanwhile
                    _, pending = wait(pending, timeout=0.2)
                    drain(channel, progress, overall)
            drain(channel, progress, overall)
        channel.close()
        return [results_by_index[i] for i in range(len(tasks))]


def start_method_for(requested: str) -> str:
    """`requested`, except that nothing forks once torch is imported here."""
    return "forkserver" if requested == "fork" and "torch" in sys.modules else requested


# --- Ray --------------------------------------------------------------------------------------


def _ray_job(fn: Callable[[J, Ticker], T], job: J, workspace: str) -> T:
    """What a Ray worker runs: the job, in the driver's working directory (jobs carry paths as
    the user gave them, often relative; the workspace is on a shared filesystem at the same
    path on every node), its ticks going nowhere (progress is per finished task)."""
    try:
        os.chdir(workspace)
    except OSError as err:
        raise ConfigError(f"a Ray node has no {workspace} ({err.strerror}): mount the workspace at the same path "
                          "on every node") from err
    return fn(job, Ticker(None, ""))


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


def _run_ray(fn: Callable[[J, Ticker], T], tasks: Sequence[Task[J]], address: str | None,
             advance: Callable[[int], None]) -> list[T]:
    ray = ray_session(address)
    remote = ray.remote(num_cpus=1, max_retries=0)(_ray_job)
    workspace = os.getcwd()
    refs = [remote.remote(fn, t.job, workspace) for t in tasks]
    index = {ref: i for i, ref in enumerate(refs)}
    results_by_index: dict[int, T] = {}
    pending = list(refs)
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            for ref in done:
                i = index[ref]
                results_by_index[i] = _ray_result(ray, ref, tasks[i].key)
                advance(tasks[i].units)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if pending:  # cancel returns at once: let the killed tasks go before the caller removes their spill
            ray.wait(pending, num_returns=len(pending), timeout=RAY_CANCEL_WAIT_S)
    return [results_by_index[i] for i in range(len(tasks))]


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
