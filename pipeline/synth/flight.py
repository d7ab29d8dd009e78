"""Drone flights as MMAUD's V1 rooftop flights fly (MMAUD.md, "Real flight dynamics").

A flight is a plan of legs: a take-off from the ground about 12 m from the rig, a vertical climb,
straight back-and-forth passes over the rig along one axis at three height tiers (about 3-4,
8-9 and 17-19 m above the ground), hovers at the ends of passes and in between, a descent and a
landing. A move leg accelerates and brakes smoothly (a cubic speed ramp: no jump in the
acceleration) at the type's acceleration and holds its cruise speed in between. On top, a slow
wander (wind and the pilot's hand) of a few centimetres at periods of seconds. The other plans:
a close hover 2-3 m from the rig (the challenge's val/seq1), and the Carpark releases' longer,
higher passes.

Only exactly rounded arithmetic (`exactmath`): the same plan and positions on every CPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from functools import cached_property

import numpy as np

from pipeline.synth import exactmath as xm


class Pattern(StrEnum):
    rooftop = "rooftop"  # V1: passes over the rig at three tiers, ranges to ~27 m
    close_hover = "close_hover"  # the challenge's val/seq1: 2-3 m from the rig
    carpark = "carpark"  # V2 / V3: longer and higher passes, ranges to ~40 m


@dataclass(frozen=True)
class Dynamics:
    """How a drone type moves (legs drawn from these; MMAUD.md's table is what they give)."""

    cruise_median_mps: float  # a move leg's cruise speed: log-normal around this ...
    cruise_spread: float  # ... with this log-std, clipped to [0.3, max_speed_mps]
    max_speed_mps: float
    climb_mps: float  # vertical legs
    accel_mps2: float  # peak acceleration of a leg's speed ramps
    hover_s: tuple[float, float]  # a hover's length, uniform
    wander_m: float  # amplitude of the slow wander per axis (periods 3-8 s)
    jitter_m: float  # amplitude of the fast wobble per axis (periods 0.4-1.2 s: attitude control)


@dataclass(frozen=True)
class Leg:
    start_s: float
    duration_s: float
    origin_m: np.ndarray  # (3,)
    target_m: np.ndarray  # (3,) the same as origin for a hover
    cruise_mps: float
    ramp_s: float  # each of the two speed ramps

    @property
    def length_m(self) -> float:
        d = self.target_m - self.origin_m
        return float(np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]))


def _move(start_s: float, origin: np.ndarray, target: np.ndarray, speed_mps: float, accel_mps2: float) -> Leg:
    """A straight leg at `speed_mps`, ramped up and down at `accel_mps2` (peak of 1.5 v / ramp)."""
    d = target - origin
    length = float(np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]))
    ramp = 1.5 * speed_mps / accel_mps2
    if length < speed_mps * ramp:  # too short to reach cruise: a lower peak speed
        speed_mps = float(np.sqrt(length * accel_mps2 / 1.5))
        ramp = 1.5 * speed_mps / accel_mps2
    cruise = (length - speed_mps * ramp) / speed_mps if speed_mps > 0 else 0.0
    return Leg(start_s, 2 * ramp + cruise, origin, target, speed_mps, ramp)


def _hover(start_s: float, at: np.ndarray, duration_s: float) -> Leg:
    return Leg(start_s, duration_s, at, at, 0.0, 0.0)


def _progress(leg_t: np.ndarray, duration: np.ndarray, speed: np.ndarray, ramp: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Distance along the leg and its rate at time `leg_t` into it (cubic speed ramps)."""
    safe_ramp = np.where(ramp > 0, ramp, 1.0)

    def ramp_part(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = np.clip(tau / safe_ramp, 0.0, 1.0)
        u2 = u * u
        return speed * ramp * (u2 * u - 0.5 * u2 * u2), speed * (3.0 * u2 - 2.0 * u2 * u)

    up_s, up_v = ramp_part(leg_t)
    down_s, down_v = ramp_part(duration - leg_t)
    length = speed * (duration - ramp)  # both ramps cover v * ramp / 2
    cruise_s = speed * ramp * 0.5 + speed * (leg_t - ramp)
    s = np.where(leg_t < ramp, up_s, np.where(leg_t > duration - ramp, length - down_s, cruise_s))
    v = np.where(leg_t < ramp, up_v, np.where(leg_t > duration - ramp, down_v, speed))
    return np.where(speed > 0, s, 0.0), np.where(speed > 0, v, 0.0)


@dataclass(frozen=True)
class _LegTable:
    """The legs as arrays, one row per leg: what `FlightPlan.state` looks its times up in (built
    once per plan, not per call: the synth asks for states several times a frame)."""

    start_s: np.ndarray  # (L,)
    duration_s: np.ndarray  # (L,)
    cruise_mps: np.ndarray  # (L,)
    ramp_s: np.ndarray  # (L,)
    origin_m: np.ndarray  # (L, 3)
    direction: np.ndarray  # (L, 3) unit vector origin -> target; zeros for a hover

    @classmethod
    def of(cls, legs: tuple[Leg, ...]) -> _LegTable:
        origin = np.stack([leg.origin_m for leg in legs])
        delta = np.stack([leg.target_m for leg in legs]) - origin
        length = xm.norm3(delta)
        return cls(np.array([leg.start_s for leg in legs]), np.array([leg.duration_s for leg in legs]),
                   np.array([leg.cruise_mps for leg in legs]), np.array([leg.ramp_s for leg in legs]),
                   origin, delta / np.where(length > 0, length, 1.0)[:, None])


@dataclass(frozen=True)
class FlightPlan:
    """A whole flight: its legs in time order, the slow wander, and the airframe's heading."""

    legs: tuple[Leg, ...]
    wander_amplitude_m: np.ndarray  # (K, 3)
    wander_omega_rad_s: np.ndarray  # (K, 3)
    wander_phase_rad: np.ndarray  # (K, 3)
    heading: np.ndarray  # (2,) unit vector of the nose in the horizontal plane
    ground_z_m: float

    @property
    def duration_s(self) -> float:
        last = self.legs[-1]
        return last.start_s + last.duration_s

    @cached_property
    def _table(self) -> _LegTable:
        return _LegTable.of(self.legs)

    def state(self, t_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(position (n, 3), velocity (n, 3)) of the body centre at flight times `t_s`."""
        t = np.atleast_1d(np.asarray(t_s, np.float64))
        table = self._table
        k = np.clip(np.searchsorted(table.start_s, t, side="right") - 1, 0, len(self.legs) - 1)
        duration = table.duration_s[k]
        leg_t = np.clip(t - table.start_s[k], 0.0, duration)
        s, v = _progress(leg_t, duration, table.cruise_mps[k], table.ramp_s[k])
        direction = table.direction[k]
        position = table.origin_m[k] + s[:, None] * direction
        velocity = v[:, None] * direction
        sin, cos = xm.sin_cos(self.wander_omega_rad_s[None] * t[:, None, None] + self.wander_phase_rad[None])
        terms = self.wander_amplitude_m[None] * sin
        rates = self.wander_amplitude_m[None] * self.wander_omega_rad_s[None] * cos
        wander = terms[:, 0] + terms[:, 1] + terms[:, 2]  # written out: no reduction order to vary
        wander_v = rates[:, 0] + rates[:, 1] + rates[:, 2]
        # the wander fades in after take-off and out before landing: on the ground it holds still
        airborne = np.clip((position[:, 2] - (self.ground_z_m + 0.1)) / 0.5, 0.0, 1.0)[:, None]
        return position + airborne * wander, velocity + airborne * wander_v

    def position(self, t_s: np.ndarray | float) -> np.ndarray:
        return self.state(t_s)[0]

    def velocity(self, t_s: np.ndarray | float) -> np.ndarray:
        return self.state(t_s)[1]


def _unit(x: float, y: float) -> np.ndarray:
    n = float(np.sqrt(x * x + y * y))
    return np.array([x / n, y / n])


def _horizontal_direction(rng: np.random.Generator, centre_rad: float, half_width_rad: float) -> np.ndarray:
    """A horizontal unit vector at an angle uniform in centre +- half_width (exact sin / cos)."""
    s, c = xm.sin_cos(centre_rad + rng.uniform(-half_width_rad, half_width_rad))
    return np.array([float(c), float(s)])


def make_plan(pattern: Pattern, dynamics: Dynamics, ground_z_m: float, rng: np.random.Generator,
              duration_s: float) -> FlightPlan:
    """A flight of `pattern`, at least `duration_s` long, drawn from `rng`."""
    heading = _horizontal_direction(rng, 0.0, np.pi)
    amplitude = rng.uniform(0.5, 1.0, (3, 3)) * np.array([[dynamics.wander_m], [dynamics.jitter_m],
                                                          [dynamics.jitter_m]])
    period = np.concatenate([rng.uniform(3.0, 8.0, (1, 3)), rng.uniform(0.4, 1.2, (2, 3))])
    wander = (amplitude, 2 * np.pi / period, rng.uniform(0, 2 * np.pi, (3, 3)))
    if pattern == Pattern.close_hover:
        legs = _close_hover(dynamics, rng, duration_s)
    else:
        legs = _passes(pattern, dynamics, ground_z_m, rng, duration_s)
    return FlightPlan(tuple(legs), *wander, heading, ground_z_m)


def _cruise(dynamics: Dynamics, rng: np.random.Generator) -> float:
    speed = dynamics.cruise_median_mps * float(xm.exp(rng.normal(0.0, dynamics.cruise_spread)))
    return min(max(speed, 0.3), dynamics.max_speed_mps)


def _passes(pattern: Pattern, dynamics: Dynamics, ground_z_m: float, rng: np.random.Generator,
            duration_s: float) -> list[Leg]:
    """Take-off, climb, passes over the rig at three tiers, descent, landing."""
    carpark = pattern == Pattern.carpark
    # the pass axis, mostly in front of the rig (where the radar looks), and how close it passes
    axis = _horizontal_direction(rng, 0.0, 0.6)
    across = np.array([-axis[1], axis[0]])
    offset_m = rng.uniform(2.5, 5.0) * (1 if rng.random() < 0.5 else -1)
    half_m = rng.uniform(25.0, 35.0) if carpark else rng.uniform(13.0, 20.0)
    tiers = rng.permutation([rng.uniform(3.0, 4.0), rng.uniform(8.0, 9.5), rng.uniform(17.5, 19.5)])
    if carpark:
        tiers = tiers * 1.6
    near = 1 if rng.random() < 0.5 else -1  # the end of the passes the take-off is beside
    # take-off at about 12 m, beside the near end of the passes
    side = 1 if rng.random() < 0.5 else -1
    takeoff_xy = axis * near * rng.uniform(8.0, 11.0) + across * side * rng.uniform(4.0, 7.0)
    ground = np.array([*takeoff_xy, ground_z_m + 0.05])

    def at(along_m: float, height_m: float) -> np.ndarray:
        xy = axis * along_m + across * offset_m
        return np.array([xy[0], xy[1], ground_z_m + height_m])

    legs: list[Leg] = []
    t, here = 0.0, ground

    def add(leg: Leg) -> None:
        nonlocal t, here
        legs.append(leg)
        t, here = leg.start_s + leg.duration_s, leg.target_m

    add(_hover(t, here, rng.uniform(1.0, 3.0)))  # on the ground, motors starting
    first = tiers[0]
    add(_move(t, here, here + [0, 0, first], dynamics.climb_mps, dynamics.accel_mps2))
    add(_hover(t, here, rng.uniform(*dynamics.hover_s)))
    end = near
    for k, height in enumerate(tiers):
        if k:
            add(_move(t, here, np.array([here[0], here[1], ground_z_m + height]), dynamics.climb_mps,
                      dynamics.accel_mps2))
            add(_hover(t, here, rng.uniform(*dynamics.hover_s)))
        passes = int(rng.integers(2, 4))
        for _ in range(passes):
            end = -end
            target = at(end * half_m * rng.uniform(0.8, 1.0), height)
            if rng.random() < 0.4:  # a stop part of the way
                mid = here + (target - here) * rng.uniform(0.3, 0.7)
                add(_move(t, here, mid, _cruise(dynamics, rng), dynamics.accel_mps2))
                add(_hover(t, here, rng.uniform(*dynamics.hover_s)))
            add(_move(t, here, target, _cruise(dynamics, rng), dynamics.accel_mps2))
            add(_hover(t, here, rng.uniform(*dynamics.hover_s)))
    above = np.array([ground[0], ground[1], here[2]])
    add(_move(t, here, above, _cruise(dynamics, rng), dynamics.accel_mps2))
    add(_hover(t, here, rng.uniform(*dynamics.hover_s)))
    add(_move(t, here, ground, dynamics.climb_mps * 0.7, dynamics.accel_mps2))
    add(_hover(t, here, max(duration_s - t, 2.0)))  # landed
    return legs


def _close_hover(dynamics: Dynamics, rng: np.random.Generator, duration_s: float) -> list[Leg]:
    """Hovering 2-3 m from the rig, drifting a little between spots (the challenge's val/seq1)."""
    legs: list[Leg] = []
    direction = _horizontal_direction(rng, 0.0, 0.8)
    t = 0.0
    here = np.zeros(3)
    while t < duration_s:
        r = rng.uniform(2.0, 3.0)
        elevation = rng.uniform(0.25, 0.7)  # 14-40 degrees: inside the Mid-360's band and the radar's
        s, c = xm.sin_cos(elevation)
        spot = np.array([direction[0] * r * float(c), direction[1] * r * float(c), r * float(s)])
        if legs:
            legs.append(_move(t, here, spot, 0.3, dynamics.accel_mps2))
            t = legs[-1].start_s + legs[-1].duration_s
        here = spot
        legs.append(_hover(t, here, rng.uniform(3.0, 8.0)))
        t = legs[-1].start_s + legs[-1].duration_s
    return legs
