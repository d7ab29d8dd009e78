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


def raycast(dirs: np.ndarray, boxes: np.ndarray, spheres: np.ndarray, ground_z_m: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Range to the first hit along unit rays from the origin, and which primitive was hit.

    Returns (range_m (N,), hit (N,) int16: -1 none, 0 ground, 1..B box, B+1.. sphere).
    Each primitive is only tested against the rays inside its azimuth sector (rays sorted by
    their pseudo-angle once) and its elevation band, and only rays below the highest band are
    sorted at all (the zenith-facing Avia's meet nothing but sky), which makes a 20k-ray frame
    a few milliseconds. A ray outside a primitive's band cannot meet it, so leaving it out
    changes no range: the bands are conservative by a margin far above rounding.
    """
    n = len(dirs)
    dirs = np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
    best = np.full(n, np.inf)
    hit = np.full(n, -1, np.int16)
    down = dirs[:, 2] < -1e-6
    best[down] = ground_z_m / dirs[down, 2]
    hit[down] = GROUND
    tangent = dirs[:, 2] / np.sqrt(dirs[:, 0] * dirs[:, 0] + dirs[:, 1] * dirs[:, 1])  # tan(elevation)
    box_bands = [_box_band(lo, hi) for lo, hi in boxes]
    sphere_bands = [_sphere_band(sphere) for sphere in spheres]
    highest = max((band[1] for band in box_bands + sphere_bands), default=-np.inf)
    reachable = np.flatnonzero(tangent <= highest)
    if not len(reachable):
        return best, hit
    angle = xm.pseudo_angle(dirs[reachable, 0], dirs[reachable, 1])
    order = reachable[np.argsort(angle, kind="stable")]
    sorted_angle = np.sort(angle, kind="stable")
    for b, (lo, hi) in enumerate(boxes):
        corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
        rays = _in_band(_sector(order, sorted_angle, xm.pseudo_angle(corners[:, 0], corners[:, 1])), tangent,
                        box_bands[b])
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
        centre = np.array([cx, cy, cz])
        dist2 = cx * cx + cy * cy + cz * cz
        horizontal2 = cx * cx + cy * cy
        if dist2 <= radius * radius:
            continue
        if horizontal2 > radius * radius:
            # the crown's azimuth sector: its centre's direction turned both ways by the half angle
            h = float(np.sqrt(horizontal2))
            sin_half = radius / h
            cos_half = float(np.sqrt(1.0 - sin_half * sin_half))
            ux, uy = cx / h, cy / h
            edges = np.array([[ux * cos_half - uy * sin_half, uy * cos_half + ux * sin_half],
                              [ux * cos_half + uy * sin_half, uy * cos_half - ux * sin_half]])
            rays = _sector(order, sorted_angle, xm.pseudo_angle(edges[:, 0], edges[:, 1]))
        else:
            rays = order
        rays = _in_band(rays, tangent, sphere_bands[s])
        if not len(rays):
            continue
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


def _sector(order: np.ndarray, sorted_angle: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Indices of rays whose pseudo-angle lies in the smallest arc spanning `angles` (period 4)."""
    angles = np.sort(np.mod(angles, 4.0))
    gaps = np.diff(np.concatenate([angles, angles[:1] + 4.0]))
    widest = int(np.argmax(gaps))  # the arc is the complement of the widest gap
    start = angles[(widest + 1) % len(angles)]
    width = 4.0 - gaps[widest]
    if width >= 2.0:  # a primitive around the sensor: test every ray
        return order
    stop = start + width
    if stop <= 4.0:
        i, j = np.searchsorted(sorted_angle, [start, stop])
        return order[i:j]
    i = np.searchsorted(sorted_angle, start)
    j = np.searchsorted(sorted_angle, stop - 4.0)
    return np.concatenate([order[i:], order[:j]])


def unit_vectors(azimuth_rad: np.ndarray, elevation_rad: np.ndarray) -> np.ndarray:
    sin_el, cos_el = xm.sin_cos(elevation_rad)
    sin_az, cos_az = xm.sin_cos(azimuth_rad)
    return np.stack([cos_el * cos_az, cos_el * sin_az, sin_el], axis=1)
