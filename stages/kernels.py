"""Numerical kernels that do not depend on the CPU, set before numpy or torch loads them.

numpy's OpenBLAS, torch's ATen, MKL and oneDNN each pick code for the CPU they start on (AVX2,
AVX-512, ...), and those kernels round differently: on another x86-64 machine the same stage
would write other weights and other scores. Every stage therefore runs on kernels every x86-64
CPU since 2008 has (x86-64-v2, numpy's own floor): ATen's scalar code, MKL's conditional
numerical reproducibility, oneDNN's SSE4.1 code and OpenBLAS's Nehalem kernels, so a fresh clone's
`dvc repro` writes the committed bytes anywhere (tests/test_portable.py reruns a pipeline with the
CPU's features hidden). An exported value wins (e.g. `ATEN_CPU_CAPABILITY=avx512` for speed): the
numbers may then differ in the last bits on another CPU. The synthetic world needs none of this:
its arithmetic is exact by construction (`pipeline/synth/exactmath.py`).
"""

from __future__ import annotations

import os

PORTABLE_KERNELS = {
    "ATEN_CPU_CAPABILITY": "default",
    "MKL_CBWR": "COMPATIBLE",
    "DNNL_MAX_CPU_ISA": "SSE41",
    "OPENBLAS_CORETYPE": "Nehalem",
}


def use_portable_kernels() -> None:
    """Set every portable-kernel variable not already in the environment (before numpy and torch load)."""
    for key, value in PORTABLE_KERNELS.items():
        os.environ.setdefault(key, value)
