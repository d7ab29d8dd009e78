"""Numerical kernels that do not depend on the CPU, set before numpy or torch loads them.

numpy's SIMD loops and sorts, OpenBLAS, torch's ATen, MKL and oneDNN each pick code for the CPU
they start on (AVX2, AVX-512, ...), and that code rounds, or orders ties, differently: on
another x86-64 machine the same stage would write other clusters, weights and scores (the
demo's test flights gave 983 Mid-360 tracks with numpy's AVX-512 loops, 978 without).
Every stage therefore runs on code every x86-64 CPU numpy supports has (x86-64-v2): numpy's
baseline loops, ATen's scalar code, MKL's conditional numerical reproducibility, oneDNN's
SSE4.1 code and OpenBLAS's Nehalem kernels, so a fresh clone's `dvc repro` writes the committed
bytes anywhere (tests/test_dvc.py reruns the pipeline with the CPU's features hidden). An
exported value wins, and `MMAUD_NATIVE_KERNELS=1` sets none (faster; other last bits on another
CPU). The synthetic world needs none of this: its arithmetic is exact by construction
(`pipeline/synth/exactmath.py`).
"""

from __future__ import annotations

import os
import platform

NATIVE_SWITCH = "MMAUD_NATIVE_KERNELS"
PORTABLE_KERNELS = {  # x86-64 only; elsewhere only ATen's scalar code is asked for
    "NPY_ENABLE_CPU_FEATURES": "X86_V2",  # numpy's baseline: no dispatched AVX2 / AVX-512 loops
    "ATEN_CPU_CAPABILITY": "default",
    "MKL_CBWR": "COMPATIBLE",
    "DNNL_MAX_CPU_ISA": "SSE41",
    "OPENBLAS_CORETYPE": "Nehalem",
}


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
