"""Write to a temporary sibling, then rename: readers never see a partial file.

Also the two guards every stage takes on its output directory: an exclusive lock
(`output_lock`, so two runs never mix their files) and a full disk turned into one line
(`disk_full_as_error`, also applied by `atomic_path` to the file being written).
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import os
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from pipeline.errors import BusyError, DiskFullError, PipelineError
from pipeline.records import Record

TMP_PREFIX = ".tmp-"
LOCK_SUFFIX = ".lock"
_FULL = (errno.ENOSPC, errno.EDQUOT)
LOCK_WAIT_S = 0.5  # a run killed a moment ago may still have workers exiting


def tmp_sibling(path: Path) -> Path:
    return path.with_name(f"{TMP_PREFIX}{path.name}.{os.getpid()}")


@contextmanager
def atomic_path(path: Path, before_replace: Callable[[], None] | None = None) -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success rename it over `path`.

    Works for files and directories. On any error the temporary is removed and an older
    `path` stays as it was; a full disk is a DiskFullError naming `path`. Temporaries of
    `path` that dead processes left are removed first. `before_replace` runs once the new
    content is complete, just before the rename.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_dead_temporaries(path)
    tmp = tmp_sibling(path)
    remove(tmp)
    try:
        with disk_full_as_error(path):
            yield tmp
            if before_replace is not None:
                before_replace()
            if tmp.is_dir() and path.exists():
                remove(path)
            os.replace(tmp, path)
    except BaseException:
        remove(tmp)
        raise


@contextmanager
def scratch_beside(path: Path) -> Iterator[Path]:
    """A scratch directory next to `path`, removed afterwards: on the same file system (its files
    can be renamed into `path`) but not inside it, so a run killed midway leaves an earlier
    `path` exactly as it was. A killed run's scratch goes with the next run's."""
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_dead_temporaries(path)
    scratch = tmp_sibling(path)
    remove(scratch)
    scratch.mkdir()
    try:
        yield scratch
    finally:
        remove(scratch)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json(path: Path, record: Record) -> None:
    """A record's JSON text (sorted keys: the same content gives the same bytes), atomically."""
    write_bytes_atomic(path, record.to_json().encode())


def remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def clean_stale_temporaries(directory: Path) -> int:
    """Remove temporaries a killed run left behind; returns how many. Only for a directory
    the caller holds the `output_lock` of (no other run can be writing there)."""
    if not directory.is_dir():
        return 0
    stale = [p for p in directory.iterdir() if p.name.startswith(TMP_PREFIX)]
    for p in stale:
        remove(p)
    return len(stale)


def _remove_dead_temporaries(path: Path) -> None:
    """`.tmp-<name>.<pid>` siblings of `path` whose process is gone (a killed writer's)."""
    prefix = f"{TMP_PREFIX}{path.name}."
    if not path.parent.is_dir():
        return
    for p in path.parent.iterdir():
        pid = p.name[len(prefix):] if p.name.startswith(prefix) else ""
        if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
            remove(p)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def sha256_file(path: Path, chunk_bytes: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        while chunk := fh.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()


# --- the guards a stage takes on its output -----------------------------------------------------


def is_disk_full(err: BaseException) -> bool:
    """ENOSPC / EDQUOT, also when a library (pyarrow, safetensors) wrapped it in its own type."""
    if isinstance(err, OSError) and err.errno in _FULL:
        return True
    text = str(err)
    return "No space left on device" in text or "Disk quota exceeded" in text or "(os error 28)" in text


@contextmanager
def disk_full_as_error(where: Path) -> Iterator[None]:
    """A full disk while writing `where` (a file, or an output directory) becomes a one-line
    DiskFullError; whatever the writer was doing has removed its temporaries by then."""
    try:
        yield
    except PipelineError:
        raise
    except Exception as err:
        if not is_disk_full(err):
            raise
        raise DiskFullError(f"{where}: the disk is full (no space left on device) while writing it; nothing "
                            "partial was kept: free space (or write elsewhere) and rerun") from err


def lock_file(directory: Path) -> Path:
    """`<parent>/.<name>.lock`: beside the output, so it survives a directory replaced whole and
    never lands inside a DVC-tracked output."""
    resolved = directory.resolve()
    return resolved.parent / f".{resolved.name}{LOCK_SUFFIX}"


@contextmanager
def output_lock(directory: Path, stage: str) -> Iterator[None]:
    """Hold `directory` for one run of `stage`: a second run at the same time gets a one-line
    BusyError (after LOCK_WAIT_S) and touches nothing. The lock is `flock` on `lock_file(directory)`,
    released by the kernel once the holder and its worker processes have exited, however they
    exit (the file itself stays)."""
    path = lock_file(directory)
    with disk_full_as_error(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        deadline = time.monotonic() + LOCK_WAIT_S
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
                    raise BusyError(f"{directory}: another run is writing here ({holder}); wait for it to finish, "
                                    f"or give `mmaud-pipe {stage}` another output directory") from None
                time.sleep(0.05)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"mmaud-pipe {stage}, pid {os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)
