"""The airframes: what a LiDAR beam meets on a drone, where the Leica prism sits, where the
radar's returns come from.

An airframe is a handful of primitives in its body frame (x forward, y left, z up; origin at the
body centre): boxes for the fuselage, arms, motors and landing gear, flat discs for the spinning
propellers, which a beam passes through unless it meets a blade (`hit_probability`). A beam
returns from the first surface it meets. Sizes follow the makers' spec sheets (folded /
unfolded size, diagonal wheelbase, propeller diameter); how the mass is spread between them,
and where the prism is mounted, are assumed (MMAUD does not publish either).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

_DIAGONALS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))  # arm directions, before normalising
_R2 = 0.7071067811865476


@dataclass(frozen=True)
class Box:
    centre_m: tuple[float, float, float]
    half_m: tuple[float, float, float]
    yaw: tuple[float, float] = (1.0, 0.0)  # (cos, sin) of its own turn about z in the body frame
    hit_probability: float = 1.0


@dataclass(frozen=True)
class Disc:
    """A horizontal disc (a spinning propeller): a beam through it meets a blade with this chance."""

    centre_m: tuple[float, float, float]
    radius_m: float
    hit_probability: float = 0.15


@dataclass(frozen=True)
class _PrimitiveTable:
    """An airframe's boxes and discs as arrays, one row each, in their order (what `intersect`
    casts against)."""

    box_centre_m: np.ndarray  # (B, 3)
    box_half_m: np.ndarray  # (B, 3)
    box_cos: np.ndarray  # (B,) the yaw's cos, sin
    box_sin: np.ndarray
    box_hit_probability: tuple[float, ...]
    disc_centre_m: np.ndarray  # (D, 3)
    disc_radius2_m2: np.ndarray  # (D,) squared radii
    disc_hit_probability: np.ndarray  # (D,)


@dataclass(frozen=True)
class Airframe:
    boxes: tuple[Box, ...]
    discs: tuple[Disc, ...]
    prism_m: tuple[float, float, float]  # the Leica prism in the body frame (the ground truth's point)
    scatterers_m: tuple[tuple[float, float, float], ...]  # strong radar reflectors: motors, body corners

    @cached_property
    def table(self) -> _PrimitiveTable:
        return _PrimitiveTable(
            np.array([b.centre_m for b in self.boxes], float).reshape(-1, 3),
            np.array([b.half_m for b in self.boxes], float).reshape(-1, 3),
            np.array([b.yaw[0] for b in self.boxes], float), np.array([b.yaw[1] for b in self.boxes], float),
            tuple(b.hit_probability for b in self.boxes),
            np.array([d.centre_m for d in self.discs], float).reshape(-1, 3),
            np.array([d.radius_m * d.radius_m for d in self.discs], float),
            np.array([d.hit_probability for d in self.discs], float))

    @cached_property
    def bounding_radius_m(self) -> float:
        corners = [np.sqrt(sum((abs(c) + h) ** 2 for c, h in zip(b.centre_m, b.half_m, strict=True)))
                   + max(b.half_m) for b in self.boxes]
        discs = [np.sqrt(sum(c * c for c in d.centre_m)) + d.radius_m for d in self.discs]
        return float(max(corners + discs))


def quadcopter(body_m: tuple[float, float, float], diagonal_m: float, arm_m: float, motor_m: float,
               propeller_m: float, prism_m: tuple[float, float, float], legs_m: float = 0.0,
               arm_z_m: float = 0.0) -> Airframe:
    """A fuselage box, four arms on the diagonals to half the wheelbase, motors and propeller
    discs at their tips, and (legs_m > 0) two landing-gear skids that far below the fuselage."""
    bx, by, bz = (v / 2 for v in body_m)
    tip = diagonal_m / 2
    boxes = [Box((0.0, 0.0, 0.0), (bx, by, bz))]
    discs, scatterers = [], [(bx, by, bz), (bx, -by, bz), (-bx, by, -bz), (-bx, -by, -bz)]
    for dx, dy in _DIAGONALS:
        ux, uy = dx * _R2, dy * _R2
        inner = min(bx, by)
        length = tip - inner
        centre = (ux * (inner + length / 2), uy * (inner + length / 2), arm_z_m)
        boxes.append(Box(centre, (length / 2, arm_m / 2, arm_m / 2), (ux, uy)))
        motor = (ux * tip, uy * tip, arm_z_m + motor_m / 2)
        boxes.append(Box(motor, (motor_m / 2, motor_m / 2, motor_m / 2)))
        discs.append(Disc((motor[0], motor[1], arm_z_m + motor_m + 0.01), propeller_m / 2))
        scatterers.append(motor)
    if legs_m > 0:
        for side in (-1.0, 1.0):
            y = side * by * 0.8
            boxes.append(Box((0.0, y, -bz - legs_m / 2), (0.015, 0.015, legs_m / 2)))  # strut
            boxes.append(Box((0.0, y, -bz - legs_m), (bx * 1.4, 0.015, 0.015)))  # skid
    return Airframe(tuple(boxes), tuple(discs), prism_m, tuple(scatterers))


def intersect(airframe: Airframe, origin_m: np.ndarray, direction: np.ndarray, rng: np.random.Generator
              ) -> np.ndarray:
    """(R,) range along each ray (body frame: `origin_m` (R, 3), unit `direction` (R, 3)) to the
    first surface it meets, inf where it meets none. A disc stops a ray with its hit probability.

    Every box at once, then every disc at once ((B, R) arrays: a few hundred rays meet a drone,
    so a loop over its 13-17 primitives was mostly call overhead); the random draws come in the
    same order and sizes as one primitive after another: the partly-hit boxes', then the discs'."""
    table = airframe.table
    o = origin_m[None] - table.box_centre_m[:, None]  # (B, R, 3)
    c, s = table.box_cos[:, None], table.box_sin[:, None]
    # into each box's frame: turn by -yaw about z
    ox, oy = c * o[..., 0] + s * o[..., 1], -s * o[..., 0] + c * o[..., 1]
    dx, dy = c * direction[:, 0] + s * direction[:, 1], -s * direction[:, 0] + c * direction[:, 1]
    dz = np.broadcast_to(direction[:, 2], dx.shape)
    t = _slab(np.stack([ox, oy, o[..., 2]], -1), np.stack([dx, dy, dz], -1), table.box_half_m[:, None])
    for b, probability in enumerate(table.box_hit_probability):
        if probability < 1.0:
            t[b] = np.where(rng.random(t.shape[1]) < probability, t[b], np.inf)
    best = t.min(axis=0, initial=np.inf)  # min is exact: the same as taking the boxes one by one
    if not len(airframe.discs):
        return best
    cx, cy, cz = (table.disc_centre_m[:, i, None] for i in range(3))
    dz = direction[:, 2]
    safe = np.where(np.abs(dz) > 1e-9, dz, 1e-9)
    t = (cz - origin_m[:, 2]) / safe  # (D, R)
    x = origin_m[:, 0] + t * direction[:, 0] - cx
    y = origin_m[:, 1] + t * direction[:, 1] - cy
    inside = (t > 0) & (np.abs(dz) > 1e-9) & (x * x + y * y <= table.disc_radius2_m2[:, None])
    hit = inside & (rng.random(t.shape) < table.disc_hit_probability[:, None])  # row d: disc d's draws
    return np.minimum(best, np.where(hit, t, np.inf).min(axis=0))


def _slab(origin: np.ndarray, direction: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Range to an axis-aligned box [-half, half] from outside it (inf: missed, or inside);
    `origin`, `direction` (..., 3)."""
    safe = np.where(np.abs(direction) > 1e-12, direction, 1e-12)
    t0, t1 = (-half - origin) / safe, (half - origin) / safe
    lo, hi = np.minimum(t0, t1), np.maximum(t0, t1)
    near = np.maximum(np.maximum(lo[..., 0], lo[..., 1]), lo[..., 2])
    far = np.minimum(np.minimum(hi[..., 0], hi[..., 1]), hi[..., 2])
    return np.where((far >= near) & (near > 0), near, np.inf)


def to_body(points_m: np.ndarray, centre_m: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """World points (R, 3) into the body frame of an airframe at `centre_m` (R, 3) with its nose
    along the horizontal unit vector `heading` (2,)."""
    d = points_m - centre_m
    c, s = float(heading[0]), float(heading[1])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def rotate_heading(vectors_m: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Body-frame vectors (..., 3) in the world frame (a turn by the heading about z)."""
    c, s = float(heading[0]), float(heading[1])
    v = np.asarray(vectors_m, np.float64)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], axis=-1)


def directions_to_body(direction: np.ndarray, heading: np.ndarray) -> np.ndarray:
    c, s = float(heading[0]), float(heading[1])
    return np.stack([c * direction[:, 0] + s * direction[:, 1], -s * direction[:, 0] + c * direction[:, 1],
                     direction[:, 2]], axis=1)


