"""One module per stage: the file-system boundary over `pipeline`. The typer CLI sits on top."""

from stages.kernels import use_passive_thread_waits, use_portable_kernels

use_portable_kernels()  # before any stage imports numpy or torch
use_passive_thread_waits()
