"""Rich progress for long work, also across worker processes."""

from __future__ import annotations

import multiprocessing as mp
import queue
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

T = TypeVar("T")
J = TypeVar("J")
STDERR = Console(stderr=True)


@dataclass(frozen=True)
class Task(Generic[J]):
    """One unit of parallel work: a typed job, its name for errors, its size for progress."""

    key: str
    units: int  # how many progress units (messages, frames) the job will tick
    job: J


class RateColumn(TextColumn):
    """Items per second, in the unit the task names."""

    def __init__(self) -> None:
        super().__init__("")

    def render(self, task: Any) -> Any:
        from rich.text import Text

        speed = task.finished_speed or task.speed
        unit = task.fields.get("unit", "it")
        return Text(f"{speed:,.0f} {unit}/s" if speed else f"- {unit}/s", style="progress.data.speed")


def make_progress(disable: bool = False) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TaskProgressColumn(),
        RateColumn(), TimeElapsedColumn(), TimeRemainingColumn(), console=STDERR, disable=disable,
        transient=False,
    )


class Ticker:
    """What a worker gets to report progress: `tick(n)` sends n more done units."""

    def __init__(self, channel: Any, key: str) -> None:
        self._channel, self._key, self._pending = channel, key, 0

    def tick(self, n: int = 1) -> None:
        self._pending += n
        if self._pending >= 25:
            self.flush()

    def flush(self) -> None:
        if self._pending and self._channel is not None:
            self._channel.put((self._key, self._pending))
        self._pending = 0


_CHANNEL: Any = None


def _set_channel(channel: Any) -> None:
    global _CHANNEL
    _CHANNEL = channel


def _call(fn: Callable[[J, Ticker], T], key: str, job: J) -> T:
    return fn(job, Ticker(_CHANNEL, key))


def run_tasks(fn: Callable[[J, Ticker], T], tasks: Sequence[Task[J]], *, workers: int, description: str,
              unit: str, quiet: bool = False, start_method: str = "spawn") -> list[T]:
    """Run `fn(task.job, ticker)` for every task; results in task order.

    With workers > 1 the jobs run in separate processes (`start_method`: "fork" starts in
    milliseconds and suits numpy/pyarrow work; "spawn" is safe after torch has started its
    threads); progress arrives over a queue handed to each worker at start. The first failing
    job's exception is re-raised after the others are cancelled.
    """
    with make_progress(disable=quiet) as progress:
        overall = progress.add_task(description, total=sum(t.units for t in tasks), unit=unit)
        if workers <= 1 or len(tasks) <= 1:
            return [fn(t.job, _LocalTicker(progress, overall, t.key)) for t in tasks]
        ctx = mp.get_context(start_method)
        channel = ctx.Queue()
        with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=ctx, initializer=_set_channel,
                                 initargs=(channel,)) as pool:
            futures = {pool.submit(_call, fn, t.key, t.job): i for i, t in enumerate(tasks)}
            pending = set(futures)
            results_by_index: dict[int, T] = {}
            try:
                while pending:
                    done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                    _drain(channel, progress, overall)
                    for fut in done:
                        err = fut.exception()
                        if err is not None:
                            raise err
                        results_by_index[futures[fut]] = fut.result()
            finally:
                for other in pending:
                    other.cancel()
            _drain(channel, progress, overall)
        channel.close()
        return [results_by_index[i] for i in range(len(tasks))]


class _LocalTicker(Ticker):
    def __init__(self, progress: Progress, task: Any, key: str) -> None:
        super().__init__(None, key)
        self._progress, self._task = progress, task

    def flush(self) -> None:
        if self._pending:
            self._progress.advance(self._task, self._pending)
        self._pending = 0


def _drain(channel: Any, progress: Progress, task: Any) -> None:
    while True:
        try:
            _key, n = channel.get_nowait()
        except queue.Empty:
            return
        progress.advance(task, n)
