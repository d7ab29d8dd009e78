"""Static scene, movers and ray casting for the synthetic LiDARs (rig frame, z up, metres).

Exactly rounded arithmetic only (`exactmath`): the same ranges on every CPU."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.synth import exactmath as xm
from pipeline.synth.config import SceneConfig


@dataclass(frozen=True)
class Scene:
    ground_z_m: float
    boxes: np.ndarray  # (B, 2, 3) lo/hi corners: buildings, tree trunks
    spheres: np.ndarray  # (S, 4) centre xyz + radius: tree crowns
    car_path: np.ndarray  # (2, 3) end points of the car's back-and-forth drive
    person_path: np.ndarray  # (2, 3)
    car_size_m: tuple[float, float, float] = (4.5, 1.8, 1.5)
    person_size_m: tuple[float, float, float] = (0.5, 0.5, 1.8)


def build_scene(config: SceneConfig, rng: np.random.Generator) -> Scene:
    g = config.ground_z_m
    boxes = []
    for _ in range(config.n_buildings):
        distance = rng.uniform(*config.building_distance_m)
        azimuth = rng.uniform(-np.pi, np.pi)
        if abs(azimuth) < config.open_sector_rad:  # the open field the drones fly over
            distance = max(distance, config.open_sector_depth_m + 12.0)
        half = rng.uniform(2.5, 10.0, size=2)
        # Roofs stay below ~40 degrees elevation: the zenith-pointing Avia sees open sky.
        height = min(rng.uniform(5.0, 25.0), 0.8 * (distance - half.max()) + g)
        sin, cos = xm.sin_cos(azimuth)
        centre = distance * np.array([float(cos), float(sin)])
        boxes.append([[*(centre - half), g], [*(centre + half), g + height]])
    spheres = []
    for _ in range(config.n_trees):
        distance = rng.uniform(*config.tree_distance_m)
        azimuth = rng.uniform(-np.pi, np.pi)
        if abs(azimuth) < config.open_sector_rad:
            distance = max(distance, config.open_sector_depth_m)
        sin, cos = xm.sin_cos(azimuth)
        xy = distance * np.array([float(cos), float(sin)])
        trunk_m = rng.uniform(1.5, 4.0)
        crown_m = rng.uniform(1.2, 3.0)
        # Crown tops stay below ~40 degrees elevation too (the Avia's cone starts at 51).
        trunk_m = max(0.5, min(trunk_m, 0.8 * (distance - crown_m) - g - 1.8 * crown_m))
        boxes.append([[*(xy - 0.15), g], [*(xy + 0.15), g + trunk_m]])
        spheres.append([*xy, g + trunk_m + crown_m * 0.8, crown_m])
    road_y = rng.choice([-1.0, 1.0]) * rng.uniform(9.0, 16.0)
    car_path = np.array([[-35.0, road_y, g], [35.0, road_y, g]])
    sin, cos = xm.sin_cos(rng.uniform(-np.pi, np.pi))
    start = rng.uniform(5.0, 9.0) * np.array([float(cos), float(sin), 0.0])
    person_path = np.array([start + np.array([0, 0, g]), start + np.array([6.0, 4.0, g])])
    return Scene(g, np.asarray(boxes, float).reshape(-1, 2, 3),
                 np.asarray(spheres, float).reshape(-1, 4), car_path, person_path)


def mover_boxes(scene: Scene, config: SceneConfig, t_s: float) -> np.ndarray:
    """(2, 2, 3) boxes of the car and the person at time t (back-and-forth along their paths)."""
    out = []
    for path, speed, size in ((scene.car_path, config.car_speed_mps, scene.car_size_m),
                              (scene.person_path, config.person_speed_mps, scene.person_size_m)):
        length = float(xm.norm3(path[1] - path[0]))
        phase = (t_s * speed / length) % 2.0
        frac = phase if phase <= 1.0 else 2.0 - phase
        base = path[0] + frac * (path[1] - path[0])
        half = np.array([size[0] / 2, size[1] / 2, 0.0])
        out.append([base - half, base + half + [0, 0, size[2]]])
    return np.asarray(out)


GROUND = 0  # raycast hit index: 0 ground, 1..B boxes, B+1..B+S spheres, -1 none


@dataclass(frozen=True)
class Reach:
    """The rays from the sensor that may meet a primitive: tan(elevation) in `band` and, unless
    `arc` is None (a primitive around the sensor), pseudo-angle in the arc [start, start + width)
    (period 4). It depends on the primitive only, so a static scene's are worked out once."""

    band: tuple[float, float]
    arc: tuple[float, float] | None
    blind: bool = False  # the sensor inside a crown: its rays are not tested against it


def box_reach(lo: np.ndarray, hi: np.ndarray) -> Reach:
    corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    return Reach(_box_band(lo, hi), _arc(xm.pseudo_angle(corners[:, 0], corners[:, 1])))


def sphere_reach(sphere: np.ndarray) -> Reach:
    cx, cy, cz, radius = (float(v) for v in sphere)
    band = _sphere_band(sphere)
    horizontal2 = cx * cx + cy * cy
    if cx * cx + cy * cy + cz * cz <= radius * radius:
        return Reach(band, None, blind=True)
    if horizontal2 <= radius * radius:
        return Reach(band, None)
    # the crown's azimuth sector: its centre's direction turned both ways by the half angle
    h = float(np.sqrt(horizontal2))
    sin_half = radius / h
    cos_half = float(np.sqrt(1.0 - sin_half * sin_half))
    ux, uy = cx / h, cy / h
    edges = np.array([[ux * cos_half - uy * sin_half, uy * cos_half + ux * sin_half],
                      [ux * cos_half + uy * sin_half, uy * cos_half - ux * sin_half]])
    return Reach(band, _arc(xm.pseudo_angle(edges[:, 0], edges[:, 1])))


def reaches(boxes: np.ndarray, spheres: np.ndarray) -> list[Reach]:
    """One `Reach` per box, then one per sphere: raycast's `reach`."""
    return [box_reach(lo, hi) for lo, hi in boxes] + [sphere_reach(sphere) for sphere in spheres]


def raycast(dirs: np.ndarray, boxes: np.ndarray, spheres: np.ndarray, ground_z_m: float,
            reach: list[Reach] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Range to the first hit along unit rays from the origin, and which primitive was hit.

    Returns (range_m (N,), hit (N,) int16: -1 none, 0 ground, 1..B box, B+1.. sphere).
    Each primitive is only tested against the rays of its `Reach` (`reaches(boxes, spheres)`
    unless given): those inside its azimuth sector (rays bucketed by their pseudo-angle once) and
    its elevation band, and only rays below the highest band are bucketed at all (the
    zenith-facing Avia's meet nothing but sky), which makes a 20k-ray frame a few milliseconds.
    A ray outside a primitive's band cannot meet it, so leaving it out changes no range: the
    bands are conservative by a margin far above rounding.
    """
    reach = reaches(boxes, spheres) if reach is None else reach
    n = len(dirs)
    dirs = np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
    best = np.full(n, np.inf)
    hit = np.full(n, -1, np.int16)
    down = dirs[:, 2] < -1e-6
    best[down] = ground_z_m / dirs[down, 2]
    hit[down] = GROUND
    tangent = dirs[:, 2] / np.sqrt(dirs[:, 0] * dirs[:, 0] + dirs[:, 1] * dirs[:, 1])  # tan(elevation)
    highest = max((r.band[1] for r in reach), default=-np.inf)
    reachable = np.flatnonzero(tangent <= highest)
    if not len(reachable):
        return best, hit
    by_angle = _RaysByAngle(reachable, xm.pseudo_angle(dirs[reachable, 0], dirs[reachable, 1]))
    for b, (lo, hi) in enumerate(boxes):
        rays = _in_band(by_angle.arc(reach[b].arc), tangent, reach[b].band)
        if not len(rays):
            continue
        d = dirs[rays]
        t0, t1 = lo / d, hi / d
        near, far = np.minimum(t0, t1), np.maximum(t0, t1)
        t_near = np.maximum(np.maximum(near[:, 0], near[:, 1]), near[:, 2])
        t_far = np.minimum(np.minimum(far[:, 0], far[:, 1]), far[:, 2])
        t = np.where((t_far >= t_near) & (t_near > 0), t_near, np.inf)
        closer = t < best[rays]
        best[rays[closer]] = t[closer]
        hit[rays[closer]] = 1 + b
    for s, (cx, cy, cz, radius) in enumerate(spheres):
        sphere = reach[len(boxes) + s]
        if sphere.blind:
            continue
        rays = _in_band(by_angle.arc(sphere.arc), tangent, sphere.band)
        if not len(rays):
            continue
        centre = np.array([cx, cy, cz])
        dist2 = cx * cx + cy * cy + cz * cz
        proj = xm.dot3(dirs[rays], centre)
        inside = radius * radius - (dist2 - proj * proj)
        t = np.where((inside >= 0) & (proj > 0), proj - np.sqrt(np.maximum(inside, 0)), np.inf)
        closer = t < best[rays]
        best[rays[closer]] = t[closer]
        hit[rays[closer]] = 1 + len(boxes) + s
    return best, hit


_BAND_MARGIN = 1e-9  # relative: rounding in the slab and sphere tests is ~1e-15


def _band(z_lo: float, z_hi: float, near_m: float, far_m: float) -> tuple[float, float]:
    """(lowest, highest) tan(elevation) of the points with height in [z_lo, z_hi] and horizontal
    distance in [near_m, far_m] from the sensor, widened by the margin; unbounded where the
    primitive stands over the sensor (near_m <= 0)."""
    if near_m <= 0:
        return -np.inf, np.inf
    lowest = z_lo / near_m if z_lo < 0 else z_lo / far_m
    highest = z_hi / near_m if z_hi >= 0 else z_hi / far_m
    return lowest - _BAND_MARGIN * (1 + abs(lowest)), highest + _BAND_MARGIN * (1 + abs(highest))


def _box_band(lo: np.ndarray, hi: np.ndarray) -> tuple[float, float]:
    dx = max(lo[0], -hi[0], 0.0)  # the footprint's nearest point to the sensor's vertical line
    dy = max(lo[1], -hi[1], 0.0)
    far_m = float(np.sqrt(max(lo[0] * lo[0], hi[0] * hi[0]) + max(lo[1] * lo[1], hi[1] * hi[1])))
    return _band(float(lo[2]), float(hi[2]), float(np.sqrt(dx * dx + dy * dy)), far_m)


def _sphere_band(sphere: np.ndarray) -> tuple[float, float]:
    cx, cy, cz, radius = (float(v) for v in sphere)
    horizontal_m = float(np.sqrt(cx * cx + cy * cy))
    return _band(cz - radius, cz + radius, horizontal_m - radius, horizontal_m + radius)


def _in_band(rays: np.ndarray, tangent: np.ndarray, band: tuple[float, float]) -> np.ndarray:
    t = tangent[rays]
    return rays[(t >= band[0]) & (t <= band[1])]


def _arc(angles: np.ndarray) -> tuple[float, float] | None:
    """(start, width) of the smallest arc spanning the pseudo-angles `angles` (period 4); None
    where it is half the circle or more (a primitive around the sensor: test every ray)."""
    angles = np.sort(np.mod(angles, 4.0))
    gaps = np.diff(np.concatenate([angles, angles[:1] + 4.0]))
    widest = int(np.argmax(gaps))  # the arc is the complement of the widest gap
    width = 4.0 - gaps[widest]
    if width >= 2.0:
        return None
    return float(angles[(widest + 1) % len(angles)]), float(width)


class _RaysByAngle:
    """Rays bucketed by pseudo-angle in bins of 1/256 (a 16-bit key: numpy's stable sort is a
    radix sort there, ~30x faster than sorting the angles), so the rays of an arc are the slice of
    its bins, less the few at the ends that an exact compare of their angles leaves out."""

    _SCALE = 256.0  # bins per unit of pseudo-angle: a power of two, so angle * scale is exact
    _LAST = 1023  # pseudo-angles lie in [0, 4)

    def __init__(self, rays: np.ndarray, angle: np.ndarray) -> None:
        bins = np.minimum(np.floor(angle * self._SCALE), self._LAST).astype(np.int16)
        order = np.argsort(bins, kind="stable")
        self.rays, self.angle = rays[order], angle[order]
        # first[b]: position of bin b's first ray in the bucketed order; first[LAST + 1]: all
        self.first = np.concatenate([[0], np.cumsum(np.bincount(bins, minlength=self._LAST + 1))])

    def _bin(self, angle: float) -> int:
        return min(int(angle * self._SCALE), self._LAST)  # int() floors: angle >= 0

    def _between(self, lo: float, hi: float | None) -> np.ndarray:
        """Rays with lo <= angle < hi (no upper bound for None)."""
        i = self.first[self._bin(lo)]
        j = self.first[-1] if hi is None else self.first[self._bin(hi) + 1]
        angle = self.angle[i:j]
        inside = angle >= lo if hi is None else (angle >= lo) & (angle < hi)
        return self.rays[i:j][inside]

    def arc(self, arc: tuple[float, float] | None) -> np.ndarray:
        """The rays whose pseudo-angle lies in the arc (start, width): all for None."""
        if arc is None:
            return self.rays
        start, width = arc
        stop = start + width
        if stop <= 4.0:
            return self._between(start, stop)
        return np.concatenate([self._between(start, None), self._between(0.0, stop - 4.0)])


def unit_vectors(azimuth_rad: np.ndarray, elevation_rad: np.ndarray) -> np.ndarray:
    sin_el, cos_el = xm.sin_cos(elevation_rad)
    sin_az, cos_az = xm.sin_cos(azimuth_rad)
    return np.stack([cos_el * cos_az, cos_el * sin_az, sin_el], axis=1)
