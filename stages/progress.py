"""Rich progress for long work, also across worker processes (`stages.executors` runs the work)."""

from __future__ import annotations

import queue
from collections.abc import Callable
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


_CHANNEL: Any = None  # a worker process's queue to the parent's progress bar


def set_channel(channel: Any) -> None:
    """A worker process's initializer: where its tickers send. A worker never waits at exit
    for its unsent ticks (a parent that stopped reading after another job failed would
    otherwise leave it blocked on a full pipe, and itself waiting for that worker)."""
    global _CHANNEL
    _CHANNEL = channel
    if channel is not None:
        channel.cancel_join_thread()


def worker_channel() -> Any:
    """This worker process's channel (None outside a worker)."""
    return _CHANNEL


class LocalTicker(Ticker):
    """Ticks straight into a progress bar of this process."""

    def __init__(self, progress: Progress, task: Any, key: str) -> None:
        super().__init__(None, key)
        self._progress, self._task = progress, task

    def flush(self) -> None:
        if self._pending:
            self._progress.advance(self._task, self._pending)
        self._pending = 0


def drain(channel: Any, advance: Callable[[str, int], None]) -> None:
    """Everything the workers have ticked so far: `advance(key, n)` for each report."""
    while True:
        try:
            key, n = channel.get_nowait()
        except queue.Empty:
            return
        advance(key, n)
