"""The statistics MMAUD.md gives for real V1 flights, computed the same way for any trajectory:
speed and acceleration from central differences after a 5-sample moving average."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.synth.flight import Dynamics, Pattern, make_plan

HOVER_MPS = 0.3


@dataclass(frozen=True)
class FlightStatistics:
    speed_median_mps: float
    speed_p90_mps: float
    speed_max_mps: float
    accel_median_mps2: float
    accel_p90_mps2: float
    accel_p99_mps2: float
    range_min_m: float
    range_median_m: float
    range_p90_m: float
    range_max_m: float
    height_median_m: float
    height_max_m: float
    hover_share: float


def _central(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    return (x[2:] - x[:-2]) / (t[2:] - t[:-2])[:, None]


def flight_statistics(stamps_ns: np.ndarray, xyz_m: np.ndarray, ground_z_m: float = 0.0) -> FlightStatistics:
    """`xyz_m` (n, 3) at `stamps_ns`; heights above `ground_z_m`, ranges to the origin."""
    t = (np.asarray(stamps_ns, np.int64) - int(stamps_ns[0])) / 1e9
    xyz = np.asarray(xyz_m, np.float64)
    kernel = np.ones(5) / 5
    smooth = np.stack([np.convolve(xyz[:, a], kernel, mode="valid") for a in range(3)], axis=1)
    ts = t[2:-2]
    velocity = _central(ts, smooth)
    accel = _central(ts[1:-1], velocity)
    speed = np.linalg.norm(velocity, axis=1)
    acc = np.linalg.norm(accel, axis=1)
    rng = np.linalg.norm(xyz, axis=1)
    height = xyz[:, 2] - ground_z_m

    def q(x: np.ndarray, p: float) -> float:
        return round(float(np.percentile(x, p)), 3)

    return FlightStatistics(
        speed_median_mps=q(speed, 50), speed_p90_mps=q(speed, 90), speed_max_mps=round(float(speed.max()), 3),
        accel_median_mps2=q(acc, 50), accel_p90_mps2=q(acc, 90), accel_p99_mps2=q(acc, 99),
        range_min_m=round(float(rng.min()), 3), range_median_m=q(rng, 50), range_p90_m=q(rng, 90),
        range_max_m=round(float(rng.max()), 3), height_median_m=q(height, 50),
        height_max_m=round(float(height.max()), 3), hover_share=round(float(np.mean(speed < HOVER_MPS)), 3))


def whole_flight_statistics(dynamics: Dynamics, ground_z_m: float, seed: int, flights: int = 5,
                            rate_hz: float = 10.0, noise_m: float = 0.005) -> FlightStatistics:
    """The median over `flights` whole rooftop flights of a type's `dynamics` above the ground at
    `ground_z_m`, sampled as the V1 Leica track was (`rate_hz`, `noise_m` per axis), of each statistic."""
    ground = ground_z_m
    rows = []
    for k in range(flights):
        rng = np.random.default_rng([seed, k, 98])
        plan = make_plan(Pattern.rooftop, dynamics, ground, rng, 60.0)
        t = np.arange(0.0, plan.duration_s, 1.0 / rate_hz)
        xyz = plan.position(t) + rng.normal(0, noise_m, (len(t), 3))
        rows.append(flight_statistics(np.round(t * 1e9).astype(np.int64), xyz, ground))
    fields = list(FlightStatistics.__dataclass_fields__)
    return FlightStatistics(**{f: round(float(np.median([getattr(r, f) for r in rows])), 3) for f in fields})
