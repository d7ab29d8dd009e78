"""Elementary functions from exactly rounded arithmetic only (+, -, *, /, sqrt, floor), so the
synthetic world is the same bytes on every x86-64 CPU.

numpy's sin, cos, arctan2, log and friends dispatch to SIMD code chosen by the CPU (and glibc's
libm to FMA variants), whose last bits differ between machines; one such bit in a trajectory,
a ray or a Poisson draw changes a bag. Matrix products go through BLAS kernels chosen the same
way. The world therefore uses these polynomials (accurate to ~1e-15, far below any sensor
noise) and writes dot products and norms out as sums of three products.
"""

from __future__ import annotations

import numpy as np

PI = 3.141592653589793
_PIO2_HI = 1.5707963267341256  # pi/2 = _PIO2_HI + _PIO2_LO, the high part with 33 bits
_PIO2_LO = 6.077100506506192e-11
_TWO_OVER_PI = 0.6366197723675814
# Taylor coefficients of sin and cos on [-pi/4, pi/4] (the error of the truncation is < 1e-16)
_SIN = (1.0, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880, -1 / 39916800, 1 / 6227020800, -1 / 1307674368000)
_COS = (1.0, -1 / 2, 1 / 24, -1 / 720, 1 / 40320, -1 / 3628800, 1 / 479001600, -1 / 87178291200,
        1 / 20922789888000)
_LN2 = 0.6931471805599453
_LN10 = 2.302585092994046


def _horner(z: np.ndarray, coefficients: tuple[float, ...]) -> np.ndarray:
    """sum c_i z^i, as ((c_n z + c_n-1) z + ...) + c_0: each step one product, then one sum,
    written in place (the same roundings as fresh arrays, without their allocations)."""
    out = np.multiply(z, coefficients[-1])
    out += coefficients[-2]
    for c in coefficients[-3::-1]:
        out *= z
        out += c
    return out


def sin_cos(x: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """(sin x, cos x) elementwise, for |x| below ~1e6 (Cody-Waite reduction by pi/2)."""
    x = np.asarray(x, np.float64)
    k = np.floor(x * _TWO_OVER_PI + 0.5)
    r = (x - k * _PIO2_HI) - k * _PIO2_LO
    r2 = r * r
    s = r * _horner(r2, _SIN)
    c = _horner(r2, _COS)
    quadrant = k.astype(np.int64) & 3
    # quadrant q: sin x = s, c, -s, -c and cos x = c, -s, -c, s: an odd q swaps the two, and
    # the sign flips (exactly) for sin in q 2, 3 and for cos in q 1, 2
    odd = (quadrant & 1).astype(bool)
    sin, cos = np.where(odd, c, s), np.where(odd, s, c)
    np.negative(sin, out=sin, where=quadrant >= 2)
    np.negative(cos, out=cos, where=(quadrant == 1) | (quadrant == 2))
    return sin, cos


def sin(x: np.ndarray | float) -> np.ndarray:
    return sin_cos(x)[0]


def cos(x: np.ndarray | float) -> np.ndarray:
    return sin_cos(x)[1]


def log(x: np.ndarray | float) -> np.ndarray:
    """Natural logarithm of positive x: x = m 2^e with m in [sqrt(1/2), sqrt(2)) (frexp is exact),
    log m = 2 atanh((m - 1) / (m + 1)) as its odd series."""
    x = np.asarray(x, np.float64)
    m, e = np.frexp(x)  # m in [0.5, 1)
    small = m < 0.7071067811865476
    m = np.where(small, m * 2.0, m)
    e = np.where(small, e - 1, e).astype(np.float64)
    z = (m - 1.0) / (m + 1.0)  # |z| < 0.1716
    z2 = z * z
    series = _horner(z2, tuple(1.0 / (2 * n + 1) for n in range(12)))
    return 2.0 * z * series + e * _LN2


def log10(x: np.ndarray | float) -> np.ndarray:
    return log(x) / _LN10


def exp(x: np.ndarray | float) -> np.ndarray:
    """e^x for |x| < 700: x = k ln2 + r, |r| <= ln2 / 2, Taylor series of e^r, times 2^k (ldexp is exact)."""
    x = np.asarray(x, np.float64)
    k = np.floor(x / _LN2 + 0.5)
    r = x - k * _LN2
    return np.ldexp(_horner(r, tuple(1.0 / _factorial(n) for n in range(18))), k.astype(np.int64))


def _factorial(n: int) -> float:
    out = 1.0
    for i in range(2, n + 1):
        out *= i
    return out


def dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a . b of (..., 3) arrays, as a sum of three products (no BLAS, no reduction)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def norm3(a: np.ndarray) -> np.ndarray:
    return np.sqrt(dot3(a, a))


def pseudo_angle(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A value in [0, 4) that increases with the angle atan2(y, x) measured from +x (the
    "diamond angle"): the same order as the angle, from one division."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    s = np.abs(x) + np.abs(y)
    p = np.where(s > 0, x / np.where(s > 0, s, 1.0), 1.0)
    return np.where(y >= 0, 1.0 - p, 3.0 + p)
