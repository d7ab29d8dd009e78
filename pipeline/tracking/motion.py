"""The one motion model of every tracker here: a constant derivative per axis, driven by white
noise on the highest derivative, the three axes independent and alike.

Order 2 is constant velocity ([p, v] per axis, white acceleration: the Kalman baseline, and
the robust smoother by default); order 3 constant acceleration ([p, v, a], white jerk: drones
manoeuvre). `transition` and `process_noise` are the (order, order) blocks of one axis; a
tracker whose state stacks the axes takes `np.kron(block, np.eye(3))` (`pipeline.tracking.smoother`),
one that keeps them apart applies the block to each (`pipeline.tracking.kalman`).

With `velocity_decay_s` (order 2 only) the velocity is a first-order Gauss-Markov process (an
Ornstein-Uhlenbeck velocity, the Singer model one derivative down): it decays towards zero with
that time constant, so a track coasting without updates comes to rest near where it was last seen
instead of flying on at its last velocity (MMAUD's flights hover 13-47 % of the time; MMAUD.md).
Its process noise stays the white-acceleration block.

Every integer power is written as multiplications, and the decay's exponential as a series of
them (`decay`): libm's pow() and exp() round differently with and without FMA, so on another CPU
they would move the last bit of every output.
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


def decay(x: float) -> float:
    """exp(-x) for x >= 0 by multiplications only (halved until below 1/2, a 20-term Taylor
    series, squared back): the same bits on every CPU."""
    halvings = 0
    while x > 0.5:
        x, halvings = x / 2, halvings + 1
    value, term = 1.0, 1.0
    for k in range(1, 21):
        term = term * -x / k
        value = value + term
    for _ in range(halvings):
        value = value * value
    return value


@dataclass(frozen=True)
class MotionModel:
    """A constant-derivative model of each axis (see the module docstring)."""

    order: int  # 2: constant velocity; 3: constant acceleration
    noise: float  # std of the white highest derivative: m/s^2 (order 2) or m/s^3 (order 3)
    velocity_decay_s: float = 0.0  # order 2: the velocity's time constant (0: constant velocity)

    def __post_init__(self) -> None:
        if self.velocity_decay_s < 0 or (self.velocity_decay_s and self.order != 2):
            raise ValueError("velocity_decay_s: a time constant >= 0, for the order-2 model only")

    def transition(self, dt_s: float) -> np.ndarray:
        """(order, order) state transition of one axis over dt."""
        phi = np.eye(self.order)
        if self.velocity_decay_s:
            kept = decay(dt_s / self.velocity_decay_s)  # of the velocity over dt
            phi[0, 1], phi[1, 1] = self.velocity_decay_s * (1.0 - kept), kept
            return phi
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
