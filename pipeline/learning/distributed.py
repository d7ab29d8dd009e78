"""Data-parallel training across processes: which rank this process is, the process group's
lifetime, each rank's share of an epoch, and the few collectives training needs.

A single process (no `RANK` / `WORLD_SIZE` in the environment, or a WORLD_SIZE of 1) starts no
process group and runs no collective, so one process trains exactly as it did before any of
this existed. `torchrun` sets the environment; `spawn` starts the ranks on this machine with
the same environment, so both launches run the same code.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import socket
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
import torch.distributed as dist
from torch import nn
from torch.multiprocessing.spawn import ProcessException, start_processes

from pipeline.errors import ConfigError, PipelineError

T = TypeVar("T")
LOCALHOST = "127.0.0.1"
RANK_VARIABLES = ("RANK", "WORLD_SIZE", "LOCAL_RANK")  # what torchrun sets per process
JOIN_POLL_S = 0.1  # how often `spawn` collects results while the ranks run


@dataclass(frozen=True)
class ProcessRank:
    """This process's place among the processes training one model."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0  # rank on this machine: the GPU it uses

    @property
    def distributed(self) -> bool:
        return self.size > 1

    @property
    def is_main(self) -> bool:
        """The rank that validates, reports progress and writes files."""
        return self.rank == 0


ONE_PROCESS = ProcessRank()


def rank_from_env(env: Mapping[str, str] = os.environ) -> ProcessRank:
    """The process torchrun (or `spawn`) describes in the environment; a single process without it."""
    present = [name for name in RANK_VARIABLES if name in env]
    if not present:
        return ONE_PROCESS
    where = "environment " + ", ".join(f"{name}={env[name]!r}" for name in present)
    if len(present) < len(RANK_VARIABLES):
        raise ConfigError(f"{where}: {', '.join(RANK_VARIABLES)} must be set together; launch with torchrun "
                          "(it sets all three) or `mmaud-pipe train --nproc N`")
    try:
        rank, size, local_rank = (int(env[name]) for name in RANK_VARIABLES)
    except ValueError as err:
        raise ConfigError(f"{where}: expected integers ({err})") from err
    if size < 1 or not 0 <= rank < size or local_rank < 0:
        raise ConfigError(f"{where}: needs WORLD_SIZE >= 1, 0 <= RANK < WORLD_SIZE and LOCAL_RANK >= 0")
    if size > 1 and not {"MASTER_ADDR", "MASTER_PORT"} <= env.keys():
        raise ConfigError(f"{where}: MASTER_ADDR and MASTER_PORT are not set; launch with torchrun, which sets them")
    return ProcessRank(rank, size, local_rank)


def rank_device(device: str, process: ProcessRank) -> torch.device:
    """The device this rank trains on: with CUDA in a process group, the GPU of its local rank."""
    chosen = torch.device(device)
    return torch.device("cuda", process.local_rank) if chosen.type == "cuda" and process.distributed else chosen


@contextmanager
def process_group(process: ProcessRank, device: str) -> Iterator[None]:
    """The default process group for the body (nothing for a single process): NCCL between GPUs,
    gloo on CPU. Rendezvous reads MASTER_ADDR / MASTER_PORT from the environment."""
    if not process.distributed:
        yield
        return
    where = rank_device(device, process)
    backend = "nccl" if where.type == "cuda" else "gloo"
    try:
        if where.type == "cuda":
            torch.cuda.set_device(where)  # before NCCL starts, or every rank talks through GPU 0
        dist.init_process_group(backend, rank=process.rank, world_size=process.size)
    except (RuntimeError, ValueError, AssertionError) as err:  # no such GPU, no CUDA build, rendezvous failed
        first = (str(err).splitlines() or [""])[0]
        raise ConfigError(f"rank {process.rank} of {process.size}: cannot start the {backend} process group on {where} "
                          f"({type(err).__name__}: {first}); check --device, the GPUs and MASTER_ADDR/PORT") from err
    try:
        yield
    finally:
        dist.destroy_process_group()


def data_parallel(module: nn.Module, process: ProcessRank, device: torch.device) -> nn.Module:
    """`module` whose gradients are averaged over the ranks in backward (`module` itself in a
    process of one). Every parameter of the fusion network takes part in every step (empty clouds
    are masked, not skipped: radar-less steps still run the radar branch), so the reducer never
    waits on a parameter without a gradient and `find_unused_parameters` (an extra graph walk
    per step) stays off."""
    if not process.distributed:
        return module
    if device.type == "cuda":  # SyncBatchNorm has no CPU kernels: convert only where it can run
        module = nn.SyncBatchNorm.convert_sync_batchnorm(module)
    return nn.parallel.DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None)


def rank_slice(order: torch.Tensor, process: ProcessRank) -> torch.Tensor:
    """This rank's share of an epoch's sample order, dealt as DistributedSampler(drop_last=False)
    deals it: the order is repeated from its start up to a multiple of the process size (every
    rank takes the same number of steps; uneven step counts hang the collectives), then rank r
    takes positions r, r + size, ... A single process gets the order itself."""
    if not process.distributed or len(order) == 0:
        return order
    per_rank = -(-len(order) // process.size)
    padded = order.repeat(-(-per_rank * process.size // len(order)))[: per_rank * process.size]
    return padded[process.rank :: process.size]


def _collective_device() -> torch.device:
    # NCCL reduces only CUDA tensors; gloo CPU ones
    return torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else torch.device("cpu")


def sum_floats(values: tuple[float, ...], process: ProcessRank) -> tuple[float, ...]:
    """Each value summed over the ranks (float64), the same on every rank."""
    if not process.distributed:
        return values
    summed = torch.tensor(values, dtype=torch.float64, device=_collective_device())
    dist.all_reduce(summed)
    return tuple(summed.tolist())


def broadcast_object(value: T, process: ProcessRank) -> T:
    """Rank 0's picklable `value` on every rank. Every rank waits here until rank 0 sends it."""
    if not process.distributed:
        return value
    box: list[Any] = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def free_port() -> int:
    """A TCP port free on this machine now (the OS picks it; should another program take it
    before rank 0 listens, `init_process_group` says so)."""
    with socket.socket() as s:
        s.bind((LOCALHOST, 0))
        port: int = s.getsockname()[1]
        return port


def spawn(fn: Callable[..., T], nproc: int, device: str, *args: Any) -> list[T]:
    """`fn(*args, process=...)` in `nproc` new processes on this machine, ranks 0..nproc-1 of one
    process group on `device`; their results in rank order. A PipelineError raised by any rank
    is raised here (the lowest rank's), so the caller reports it as one line.

    The processes start with the spawn method: forking a process that has imported torch can
    deadlock (its thread pools do not survive a fork). Results travel pickled by value (torch's
    multiprocessing pickler would share tensors through handles that die with their process).
    """
    if torch.device(device).type == "cuda" and nproc > torch.cuda.device_count():
        raise ConfigError(f"{nproc} processes on {device} need a GPU each; this machine has "
                          f"{torch.cuda.device_count()}")
    outcomes = multiprocessing.get_context("spawn").SimpleQueue()
    ranks = start_processes(_rank_main, args=(nproc, free_port(), device, outcomes, fn, args), nprocs=nproc,
                            join=False, start_method="spawn")
    received: dict[int, tuple[bool, bytes]] = {}
    crash: ProcessException | None = None
    try:
        while not ranks.join(timeout=JOIN_POLL_S):  # raises once a rank has died of an exception
            _collect(outcomes, received)  # drain while they run: a full pipe would block a rank's exit
            if any(failed for failed, _ in received.values()):
                break  # the other ranks may wait for the failed one in a collective: stop them (below)
    except ProcessException as err:
        crash = err
    finally:
        for process in ranks.processes:
            if process.is_alive():
                process.terminate()
            process.join()
    _collect(outcomes, received)
    for rank in sorted(received):
        failed, payload = received[rank]
        if failed:
            raise pickle.loads(payload) from crash
    if crash is not None:
        raise crash
    return [pickle.loads(received[rank][1]) for rank in range(nproc)]


def _collect(outcomes: Any, received: dict[int, tuple[bool, bytes]]) -> None:
    while not outcomes.empty():
        rank, failed, payload = outcomes.get()
        received[rank] = (failed, payload)


def _rank_main(index: int, nproc: int, port: int, device: str, outcomes: Any, fn: Callable[..., Any],
               args: tuple[Any, ...]) -> None:
    """One spawned rank: the environment torchrun would give it, the process group, `fn`."""
    os.environ.update(RANK=str(index), LOCAL_RANK=str(index), WORLD_SIZE=str(nproc), MASTER_ADDR=LOCALHOST,
                      MASTER_PORT=str(port))
    process = rank_from_env()
    try:
        with process_group(process, device):
            try:
                result = fn(*args, process=process)
            except PipelineError as err:
                # sent before the group closes: the other ranks then fail in a collective, and
                # `spawn` must already hold this typed error, not only their crash
                outcomes.put((index, True, pickle.dumps(err)))
                return
    except PipelineError as err:  # the group could not start
        outcomes.put((index, True, pickle.dumps(err)))
        return
    outcomes.put((index, False, pickle.dumps(result)))
