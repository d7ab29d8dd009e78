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
class Airframe:
    boxes: tuple[Box, ...]
    discs: tuple[Disc, ...]
    prism_m: tuple[float, float, float]  # the Leica prism in the body frame (the ground truth's point)
    scatterers_m: tuple[tuple[float, float, float], ...]  # strong radar reflectors: motors, body corners

    @property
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
    first surface it meets, inf where it meets none. A disc stops a ray with its hit probability."""
    best = np.full(len(origin_m), np.inf)
    for box in airframe.boxes:
        c, s = box.yaw
        o = origin_m - np.asarray(box.centre_m)
        # into the box's frame: turn by -yaw about z
        ox, oy = c * o[:, 0] + s * o[:, 1], -s * o[:, 0] + c * o[:, 1]
        dx, dy = c * direction[:, 0] + s * direction[:, 1], -s * direction[:, 0] + c * direction[:, 1]
        t = _slab(np.stack([ox, oy, o[:, 2]], 1), np.stack([dx, dy, direction[:, 2]], 1), np.asarray(box.half_m))
        if box.hit_probability < 1.0:
            t = np.where(rng.random(len(t)) < box.hit_probability, t, np.inf)
        best = np.minimum(best, t)
    for disc in airframe.discs:
        cx, cy, cz = disc.centre_m
        dz = direction[:, 2]
        safe = np.where(np.abs(dz) > 1e-9, dz, 1e-9)
        t = (cz - origin_m[:, 2]) / safe
        x = origin_m[:, 0] + t * direction[:, 0] - cx
        y = origin_m[:, 1] + t * direction[:, 1] - cy
        inside = (t > 0) & (np.abs(dz) > 1e-9) & (x * x + y * y <= disc.radius_m * disc.radius_m)
        hit = inside & (rng.random(len(t)) < disc.hit_probability)
        best = np.minimum(best, np.where(hit, t, np.inf))
    return best


def _slab(origin: np.ndarray, direction: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Range to an axis-aligned box [-half, half] from outside it (inf: missed, or inside)."""
    safe = np.where(np.abs(direction) > 1e-12, direction, 1e-12)
    t0, t1 = (-half - origin) / safe, (half - origin) / safe
    lo, hi = np.minimum(t0, t1), np.maximum(t0, t1)
    near = np.maximum(np.maximum(lo[:, 0], lo[:, 1]), lo[:, 2])
    far = np.minimum(np.minimum(hi[:, 0], hi[:, 1]), hi[:, 2])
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


