"""Numerical kernels that do not depend on the CPU's instruction set, set before numpy or torch load.

numpy's SIMD loops and sorts, OpenBLAS, torch's ATen, MKL and oneDNN each pick code for the CPU
they start on (AVX2, AVX-512, ...), and that code rounds, or orders ties, differently: on
another x86-64 machine the same stage would write other clusters, weights and scores (the
demo's test flights gave 983 Mid-360 tracklets with numpy's AVX-512 loops, 978 without).
Every stage therefore runs on code that every x86-64 CPU numpy supports has (x86-64-v2), one
variable per library, each below (tests/test_dvc.py reruns the pipeline with the CPU's features
hidden). An exported value wins, and `MMAUD_NATIVE_KERNELS=1` sets none (faster; other last
bits on another CPU). The synthetic world needs none of this: its arithmetic is exact by
construction (`pipeline/synth/exactmath.py`).

What this does not reach: MKL's SGEMM (the only MKL routine the networks call; MKL_VERBOSE=1)
gives other last bits on an Intel Xeon (AVX-512) and an AMD EPYC (AVX2) under the same settings,
so training, and every stage from `cluster` on (its LSTM filter), writes other bytes on the two
vendors, each the same run after run. Measured on the EPYC with the pinned training loop
(`python tests/pinned_training.py SETTING ...`):
- COMPATIBLE is the one branch MKL honours on a CPU that is not Intel's: every other value
  (SSE2, SSE4_2, AVX, AVX2, AVX512, AUTO, with or without STRICT) runs as AUTO there (MKL_VERBOSE
  reports CNR:AUTO; one digest for all of them, c36f921f2aea36e9), i.e. its own dispatch, which
  no Intel CPU need share; COMPATIBLE is e4df34f470d2d458 on the EPYC, 1f54c52145d4bed3 on the Xeon.
- MKL told the EPYC is Intel's (a preloaded mkl_serv_intel_cpu_true returning 1) then honours
  SSE2 and AVX2 (AVX2 gives d43c90439b8d8718) but still gives e4df34f470d2d458 under COMPATIBLE
  and SSE2: MKL's vendor check is not where the two part, and no MKL setting found here brings
  them together. glibc's AVX/FMA libm hidden changes nothing.
So COMPATIBLE stays (reproducible on each vendor, and the branch a non-Intel CPU cannot leave)
and the committed bytes name the CPU that wrote them (README, "The same bytes").
"""

from __future__ import annotations

import os
import platform

NATIVE_SWITCH = "MMAUD_NATIVE_KERNELS"
PORTABLE_KERNELS = {  # x86-64 only; elsewhere only ATen's scalar code is asked for
    "NPY_ENABLE_CPU_FEATURES": "X86_V2",  # numpy's baseline: no dispatched AVX2 / AVX-512 loops
    "ATEN_CPU_CAPABILITY": "default",  # ATen's scalar kernels: no AVX2 / AVX-512 reductions of other order
    "MKL_CBWR": "COMPATIBLE",  # SSE2 without rcpps/rsqrtps, fixed cache sizes and reductions; see above
    "DNNL_MAX_CPU_ISA": "SSE41",  # oneDNN (not called by today's networks) below its AVX JIT kernels
    "OPENBLAS_CORETYPE": "Nehalem",  # numpy's OpenBLAS on one fixed SSE4.2 kernel set, not the CPU's
}


# Scheduling, not arithmetic: an OpenMP thread (torch's intra-op pool) that spins while it waits
# takes the core from the thread it waits for whenever a machine runs more threads than cores
# (two cluster workers of two threads each, two pytest workers, a neighbour's job). On the EPYC,
# 2 cores under load: `train --variant radar_only --epochs 5` 120-173 s spinning, 25-34 s with
# PASSIVE; the same weights to the byte (BENCHMARKS.md, "Threads that wait").
THREAD_WAITS = {"OMP_WAIT_POLICY": "PASSIVE"}


def use_passive_thread_waits() -> None:
    """Let idle OpenMP threads sleep instead of spin, unless the environment says otherwise
    (before torch loads its OpenMP runtime, which reads the setting once)."""
    for key, value in THREAD_WAITS.items():
        os.environ.setdefault(key, value)


def use_portable_kernels() -> None:
    """Set every portable-kernel variable not already in the environment (before numpy and torch load)."""
    if os.environ.get(NATIVE_SWITCH) == "1":
        return
    x86 = platform.machine().lower() in ("x86_64", "amd64")
    for key, value in PORTABLE_KERNELS.items():
        if not x86 and key != "ATEN_CPU_CAPABILITY":
            continue
        if key == "NPY_ENABLE_CPU_FEATURES" and "NPY_DISABLE_CPU_FEATURES" in os.environ:
            continue  # numpy refuses both at once; a given restriction already holds it below its dispatch
        os.environ.setdefault(key, value)


def cpu_vendor() -> str:
    """The CPU's vendor as the kernel reports it (GenuineIntel, AuthenticAMD, ...); '' where unknown."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as info:
            for line in info:
                if line.startswith("vendor_id"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""
