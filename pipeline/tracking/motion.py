"""The one motion model of every tracker here: a constant derivative per axis, driven by white
noise on the highest derivative, the three axes independent and alike.

Order 2 is constant velocity ([p, v] per axis, white acceleration: the Kalman baseline, and
the robust smoother by default); order 3 constant acceleration ([p, v, a], white jerk: drones
manoeuvre). `transition` and `process_noise` are the (order, order) blocks of one axis; a
tracker whose state stacks the axes takes `np.kron(block, np.eye(3))` (`pipeline.tracking.smoother`),
one that keeps them apart applies the block to each (`pipeline.tracking.kalman`).

Every integer power is written as multiplications: libm's pow() rounds differently with and
without FMA, so on another CPU it would move the last bit of every output.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def taylor_term(dt_s: float | np.ndarray, k: int) -> float | np.ndarray:
    """dt^k / k!, multiplied up (elementwise for an array of dt; 1.0 for k = 0)."""
    term: float | np.ndarray = 1.0
    for i in range(1, k + 1):
        term = term * dt_s / i
    return term


@dataclass(frozen=True)
class MotionModel:
    """A constant-derivative model of each axis (see the module docstring)."""

    order: int  # 2: constant velocity; 3: constant acceleration
    noise: float  # std of the white highest derivative: m/s^2 (order 2) or m/s^3 (order 3)

    def transition(self, dt_s: float) -> np.ndarray:
        """(order, order) state transition of one axis over dt."""
        phi = np.eye(self.order)
        for i in range(self.order):
            for j in range(i + 1, self.order):
                phi[i, j] = taylor_term(dt_s, j - i)
        return phi

    def process_noise(self, dt_s: float) -> np.ndarray:
        """(order, order) discrete white noise of one axis on the highest derivative, constant over dt."""
        g = np.array([taylor_term(dt_s, self.order - i) for i in range(self.order)])
        return self.noise * self.noise * np.outer(g, g)

    def age_variance(self, age_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Variance the motion adds to a position / a velocity seen `age_s` ago (continuous-time
        integrals of the white noise over the age)."""
        q2 = self.noise * self.noise
        age3 = age_s * age_s * age_s
        if self.order == 2:  # white acceleration: velocity random walk
            return q2 * age3 / 3, q2 * age_s
        return q2 * age3 * age_s * age_s / 20, q2 * age3 / 3
