"""One simulated flight: a drone trajectory and what each MMAUD sensor records of it.

Every frame draws from its own generator seeded by (seed, flight, sensor, frame), so a
frame's content does not depend on which other frames were made (or in which process).
The Python API returns what the bags do not carry: per-row source labels (which rows are
drone hits) and the true trajectory.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterator
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from pipeline.synth.config import DRONE_TYPES, DroneType, FlightConfig, WorldConfig
from pipeline.synth.scene import Scene, build_scene, mover_boxes, raycast, unit_vectors

NS = 1_000_000_000
MODALITIES = ("mid360", "avia", "radar", "gt")
_SENSOR_IDS = {name: i for i, name in enumerate(MODALITIES)}


class Source(IntEnum):
    """What produced a row (truth for tests; not written to the bags)."""

    none = 0
    ground = 1
    building = 2
    tree = 3
    car = 4
    person = 5
    bird = 6
    drone = 7
    sky_noise = 8
    clutter = 9
    ghost = 10
    multipath = 11


@dataclass(frozen=True)
class Frame:
    modality: str
    index: int
    stamp_ns: int  # header.stamp, the sensor's own clock
    receive_ns: int  # bag time, later than the stamp
    xyz: np.ndarray  # (R, 3) float32; lidar rows include (0,0,0) "no return" rows; gt (1, 3)
    intensity: np.ndarray  # (R,) float32 (lidar intensity / reflectivity, radar power)
    doppler: np.ndarray  # (R,) float32 m/s (radar; zeros elsewhere)
    source: np.ndarray  # (R,) int8 Source codes
    drone_range_m: float  # true sensor-to-drone range at the stamp


@dataclass(frozen=True)
class Trajectory:
    """Smooth random flight: a centre plus K sinusoids per axis, speed capped."""

    centre_m: np.ndarray  # (3,)
    amplitude_m: np.ndarray  # (K, 3)
    omega_rad_s: np.ndarray  # (K, 3)
    phase_rad: np.ndarray  # (K, 3)
    ground_z_m: float

    def position(self, t_s: np.ndarray | float) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, float))[:, None, None]
        offset = (self.amplitude_m * np.sin(self.omega_rad_s * t + self.phase_rad)).sum(axis=1)
        pos = self.centre_m + offset
        pos[:, 2] = np.maximum(pos[:, 2], self.ground_z_m + 2.0)
        return pos

    def velocity(self, t_s: np.ndarray | float) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, float))[:, None, None]
        return (self.amplitude_m * self.omega_rad_s * np.cos(self.omega_rad_s * t + self.phase_rad)).sum(axis=1)


def make_trajectory(flight: FlightConfig, drone: DroneType, ground_z_m: float,
                    rng: np.random.Generator) -> Trajectory:
    distance = rng.uniform(*flight.distance_m)
    azimuth = rng.uniform(-0.6, 0.6)  # mostly in front of the radar
    centre = np.array([distance * np.cos(azimuth), distance * np.sin(azimuth), rng.uniform(*flight.height_m)])
    # Two slow sweeps plus a quicker manoeuvre (6-12 s period): turns a constant-velocity
    # tracker cannot coast through when the LiDAR loses the drone.
    amplitude = np.stack([rng.uniform(0.25, 0.5, 3), rng.uniform(0.1, 0.25, 3), rng.uniform(0.08, 0.16, 3)])
    amplitude *= [distance, distance, 4.0]
    amplitude[:, 2] = np.minimum(amplitude[:, 2], max(centre[2] - ground_z_m - 2.5, 0.5) / 3)
    omega = drone.typical_speed_mps / np.maximum(amplitude, 0.5) * rng.uniform(0.5, 1.0, (3, 3))
    omega[2] = 2 * np.pi / rng.uniform(6.0, 12.0, 3)
    phase = rng.uniform(0, 2 * np.pi, (3, 3))
    traj = Trajectory(centre, amplitude, omega, phase, ground_z_m)
    probe = np.linspace(0, flight.duration_s, 2000)
    top_speed = float(np.linalg.norm(traj.velocity(probe), axis=1).max())
    if top_speed > drone.max_speed_mps:
        traj = Trajectory(centre, amplitude, omega * drone.max_speed_mps / top_speed, phase, ground_z_m)
    return traj


def _as_driver_floats(xyz_m: np.ndarray, resolution_m: float) -> np.ndarray:
    """float32 metres as a Livox ROS driver writes them: integer quanta times the resolution."""
    if resolution_m <= 0:
        return xyz_m.astype(np.float32)
    return (np.round(xyz_m / resolution_m) * resolution_m).astype(np.float32)


class FlightSim:
    """A flight in the world: its scene, trajectory, birds and the four sensor streams."""

    def __init__(self, world: WorldConfig, flight_index: int) -> None:
        self.world = world
        self.flight_index = flight_index
        self.flight = world.flights[flight_index]
        self.drone = DRONE_TYPES[self.flight.drone]
        setup = np.random.default_rng([world.seed, flight_index, 99])
        self.scene: Scene = build_scene(world.scene, setup)
        self.trajectory = make_trajectory(self.flight, self.drone, world.scene.ground_z_m, setup)
        self._birds = []
        for _ in range(world.scene.n_birds):
            visit_s = setup.uniform(*world.scene.bird_visit_s)
            arrive_s = setup.uniform(0, max(self.flight.duration_s - visit_s, 0.0))
            self._birds.append((setup.uniform(8, 30), setup.uniform(-np.pi, np.pi), setup.uniform(3, 20),
                                setup.uniform(5, 10) / setup.uniform(8, 30), setup.uniform(0, 2 * np.pi),
                                arrive_s, arrive_s + visit_s))

    # --- time base ----------------------------------------------------------------------
    def schedule(self, modality: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_s, stamp_ns, receive_ns) of every frame of one sensor."""
        clock = self.world.clocks[modality]
        rng = np.random.default_rng([self.world.seed, self.flight_index, _SENSOR_IDS[modality], 10**6])
        period = 1.0 / clock.rate_hz
        t_first = rng.uniform(0, period)
        t_end = self.flight.duration_s
        if modality == "gt":
            t_first += self.world.gt.start_delay_s
            t_end -= self.world.gt.end_early_s
        t = np.arange(t_first, t_end, period)
        t = np.sort(t + rng.normal(0, clock.jitter_s, len(t)))
        if modality == "gt":
            gap_start = self.gt_gap_start_s()
            t = t[(t < gap_start) | (t >= gap_start + self.world.gt.gap_s)]
        stamp = self.flight.start_ns + np.round(t * NS).astype(np.int64)
        receive = stamp + np.round(rng.uniform(*clock.latency_s, len(t)) * NS).astype(np.int64)
        return t, stamp, receive

    def gt_gap_start_s(self) -> float:
        rng = np.random.default_rng([self.world.seed, self.flight_index, 77])
        return float(rng.uniform(0.35, 0.6) * self.flight.duration_s)

    def frames(self, modality: str) -> Iterator[Frame]:
        t, stamp, receive = self.schedule(modality)
        if modality == "radar":
            yield from self._radar_frames(t, stamp, receive)
            return
        make = {"mid360": self._mid360, "avia": self._avia, "gt": self._gt}[modality]
        for k in range(len(t)):
            rng = np.random.default_rng([self.world.seed, self.flight_index, _SENSOR_IDS[modality], k])
            yield make(k, float(t[k]), int(stamp[k]), int(receive[k]), rng)

    def messages(self, modalities: tuple[str, ...] = MODALITIES) -> Iterator[Frame]:
        """The frames of the given sensors in bag (receive) time order."""
        streams = [self.frames(m) for m in modalities]
        yield from heapq.merge(*streams, key=lambda f: (f.receive_ns, _SENSOR_IDS[f.modality]))

    # --- truth ---------------------------------------------------------------------------
    def drone_position(self, stamp_ns: np.ndarray | int) -> np.ndarray:
        t = (np.asarray(stamp_ns, np.int64) - self.flight.start_ns) / NS
        return self.trajectory.position(t)

    def bird_positions(self, t_s: float) -> np.ndarray:
        out = []
        for radius, az0, height, omega, phase, arrive_s, leave_s in self._birds:
            if not arrive_s <= t_s < leave_s:
                continue  # the odd bird: around for a stretch of the flight, then gone
            az = az0 + omega * t_s
            out.append([radius * np.cos(az) + 3 * np.sin(phase + 0.3 * t_s), radius * np.sin(az),
                        height + 1.5 * np.sin(0.5 * t_s + phase)])
        return np.asarray(out, float).reshape(-1, 3)

    # --- sensors -------------------------------------------------------------------------
    def _static_and_movers(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        movers = mover_boxes(self.scene, self.world.scene, t_s)
        return np.concatenate([self.scene.boxes, movers]), movers

    def _cast(self, dirs: np.ndarray, t_s: float, max_range_m: float,
              rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
        """Ranges (inf = no return) and Source codes for rays from the sensor origin."""
        boxes, _ = self._static_and_movers(t_s)
        rng_m, hit = raycast(dirs, boxes, self.scene.spheres, self.scene.ground_z_m)
        n_buildings, n_boxes = self.world.scene.n_buildings, len(boxes)
        codes = np.full(1 + n_boxes + len(self.scene.spheres) + 1, Source.none, np.int8)
        codes[0] = Source.ground
        codes[1 : 1 + n_buildings] = Source.building
        codes[1 + n_buildings : n_boxes - 1] = Source.tree  # trunks
        codes[n_boxes - 1], codes[n_boxes] = Source.car, Source.person
        codes[1 + n_boxes : -1] = Source.tree  # crowns
        source = codes[hit]  # hit -1 maps to the trailing Source.none
        lost = rng_m > max_range_m
        if rng is not None:
            lost |= rng.random(len(dirs)) < self.world.lidar.mid360_dropout
        rng_m = np.where(lost, np.inf, rng_m)
        source[lost] = Source.none
        return rng_m, source

    def _small_target_hits(self, centre: np.ndarray, size_m: np.ndarray, cross_section_m2: float,
                           points_per_sr: float, static_range_along: float,
                           rng: np.random.Generator) -> np.ndarray:
        """Hits on a drone or bird: Poisson(beam density x cross-section / range^2), unless occluded."""
        distance = float(np.linalg.norm(centre))
        if static_range_along < distance:
            return np.empty((0, 3))
        n = rng.poisson(points_per_sr * cross_section_m2 / max(distance, 0.5) ** 2)
        return centre + rng.uniform(-0.5, 0.5, (n, 3)) * size_m

    def _lidar_frame(self, modality: str, k: int, t_s: float, stamp_ns: int, receive_ns: int,
                     dirs: np.ndarray, fov_sr: float, in_fov, max_range_m: float,
                     rng: np.random.Generator) -> Frame:
        lid = self.world.lidar
        rows = len(dirs)
        points_per_sr = rows / fov_sr
        ranges, source = self._cast(dirs, t_s, max_range_m, rng)
        finite = np.isfinite(ranges)
        ranges = np.where(finite, ranges + rng.normal(0, lid.range_noise_m, rows), 0.0)
        xyz = dirs * ranges[:, None]
        intensity = np.where(finite, rng.uniform(5, 60, rows), 0.0)
        drone_pos = self.drone_position(stamp_ns)[0]
        targets = [(drone_pos, np.asarray(self.drone.size_m), self.drone.cross_section_m2, Source.drone)]
        targets += [(b, np.array([0.3, 0.3, 0.15]), self.world.scene.bird_cross_section_m2, Source.bird)
                    for b in self.bird_positions(t_s)]
        for centre, size, sigma, code in targets:
            if not in_fov(centre[None, :])[0]:
                continue
            direction = centre / np.linalg.norm(centre)
            along, _ = self._cast(direction[None, :], t_s, np.inf, None)
            hits = self._small_target_hits(centre, size, sigma, points_per_sr, float(along[0]), rng)
            if len(hits):
                slots = rng.choice(rows, size=min(len(hits), rows), replace=False)
                xyz[slots] = hits[: len(slots)]
                intensity[slots] = rng.uniform(20, 90, len(slots))
                source[slots] = code
        if modality == "mid360":
            n_sky = rng.poisson(self.world.scene.sky_noise_per_frame)
            slots = rng.choice(rows, size=n_sky, replace=False)
            xyz[slots] = dirs[slots] * rng.uniform(100, 430, (n_sky, 1))
            intensity[slots] = rng.uniform(0, 5, n_sky)
            source[slots] = Source.sky_noise
        xyz[source == Source.none] = 0.0
        intensity[source == Source.none] = 0.0
        return Frame(modality, k, stamp_ns, receive_ns, _as_driver_floats(xyz, lid.point_resolution_m),
                     np.round(intensity).astype(np.float32),
                     np.zeros(rows, np.float32), source, float(np.linalg.norm(drone_pos)))

    def _mid360(self, k: int, t_s: float, stamp_ns: int, receive_ns: int, rng: np.random.Generator) -> Frame:
        lid = self.world.lidar
        lo, hi = np.radians(lid.mid360_elevation_deg)
        rows = lid.mid360_rows
        # Non-repetitive scan: uniform over the sphere band (uniform in sin(elevation)).
        az = rng.uniform(-np.pi, np.pi, rows)
        el = np.arcsin(rng.uniform(np.sin(lo), np.sin(hi), rows))
        fov_sr = 2 * np.pi * (np.sin(hi) - np.sin(lo))

        def in_fov(p: np.ndarray) -> np.ndarray:
            e = np.arctan2(p[:, 2], np.linalg.norm(p[:, :2], axis=1))
            return (e >= lo) & (e <= hi)

        return self._lidar_frame("mid360", k, t_s, stamp_ns, receive_ns, unit_vectors(az, el), fov_sr,
                                 in_fov, lid.mid360_max_range_m, rng)

    def _avia(self, k: int, t_s: float, stamp_ns: int, receive_ns: int, rng: np.random.Generator) -> Frame:
        lid = self.world.lidar
        half = np.radians(lid.avia_half_angle_deg)
        rows = lid.avia_rows
        # Rosette: petals of a rose curve around the zenith, rotating frame to frame.
        s = np.linspace(0, 1, rows, endpoint=False) + rng.uniform(0, 1)
        petal = np.abs(np.sin(7 * np.pi * s))
        theta = half * np.sqrt(petal * rng.uniform(0.9, 1.0, rows))
        phi = 2 * np.pi * s * 1.618 + 0.3 * k
        dirs = unit_vectors(phi, np.pi / 2 - theta)
        fov_sr = 2 * np.pi * (1 - np.cos(half))

        def in_fov(p: np.ndarray) -> np.ndarray:
            return np.arccos(p[:, 2] / np.linalg.norm(p, axis=1)) <= half

        return self._lidar_frame("avia", k, t_s, stamp_ns, receive_ns, dirs, fov_sr, in_fov,
                                 lid.avia_max_range_m, rng)

    def _gt(self, k: int, t_s: float, stamp_ns: int, receive_ns: int, rng: np.random.Generator) -> Frame:
        pos = self.trajectory.position(t_s) + rng.normal(0, self.world.gt.noise_m, (1, 3))
        return Frame("gt", k, stamp_ns, receive_ns, pos.astype(np.float32), np.zeros(1, np.float32),
                     np.zeros(1, np.float32), np.full(1, Source.drone, np.int8), float(np.linalg.norm(pos)))

    def radar_in_fov(self, p: np.ndarray) -> np.ndarray:
        r = self.world.radar
        az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
        el = np.degrees(np.arctan2(p[:, 2], np.linalg.norm(p[:, :2], axis=1)))
        rng_m = np.linalg.norm(p, axis=1)
        return (np.abs(az) <= r.azimuth_half_fov_deg) & (el >= r.elevation_fov_deg[0]) & (
            el <= r.elevation_fov_deg[1]) & (rng_m <= r.max_range_m)

    def _radar_frames(self, t: np.ndarray, stamp: np.ndarray, receive: np.ndarray) -> Iterator[Frame]:
        """Raw scans, then the vendor's accumulation: past points reappear for ~1 s (lag)."""
        r = self.world.radar
        history: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        static_points = self._radar_static_points()
        for k in range(len(t)):
            rng = np.random.default_rng([self.world.seed, self.flight_index, _SENSOR_IDS["radar"], k])
            t_s = float(t[k])
            pts, dop, src = [], [], []
            drone = self.trajectory.position(t_s)[0]
            vel = self.trajectory.velocity(t_s)[0]
            if self.radar_in_fov(drone[None])[0] and rng.random() < r.detection_probability:
                n = rng.integers(r.points_per_detection[0], r.points_per_detection[1] + 1)
                radial = float(vel @ drone / np.linalg.norm(drone))
                pts.append(drone + rng.normal(0, r.position_noise_m, (n, 3)))
                dop.append(radial + rng.normal(0, r.doppler_noise_mps, n))
                src.append(np.full(n, Source.drone))
                if rng.random() < r.multipath_probability:
                    mirror = drone * [1, 1, -1] + [0, 0, 2 * self.scene.ground_z_m]
                    pts.append(mirror[None] + rng.normal(0, r.position_noise_m, (1, 3)))
                    dop.append(np.array([radial]))
                    src.append(np.full(1, Source.multipath))
            n_clutter = rng.poisson(r.clutter_per_scan) if len(static_points) else 0
            if n_clutter:
                pick = static_points[rng.integers(0, len(static_points), n_clutter)]
                pts.append(pick + rng.normal(0, r.position_noise_m / 2, pick.shape))
                dop.append(rng.normal(0, r.doppler_noise_mps / 3, n_clutter))
                src.append(np.full(n_clutter, Source.clutter))
            n_ghost = rng.poisson(r.ghost_per_scan)
            if n_ghost:
                az = np.radians(rng.uniform(-r.azimuth_half_fov_deg, r.azimuth_half_fov_deg, n_ghost))
                el = np.radians(rng.uniform(*r.elevation_fov_deg, n_ghost))
                pts.append(unit_vectors(az, el) * rng.uniform(100, 400, (n_ghost, 1)))
                dop.append(rng.uniform(-8, 8, n_ghost))
                src.append(np.full(n_ghost, Source.ghost))
            fresh = (np.concatenate(pts) if pts else np.empty((0, 3)), np.concatenate(dop) if dop else np.empty(0),
                     np.concatenate(src) if src else np.empty(0))
            history = [h for h in history if t_s - h[0] <= r.accumulation_s]
            repeats = [(h[1][m], h[2][m], h[3][m]) for h in history
                       if (m := rng.random(len(h[1])) < r.repeat_probability).any()]
            history.append((t_s, *fresh))
            parts = [fresh, *repeats]
            xyz = np.concatenate([p[0] for p in parts]).astype(np.float32).reshape(-1, 3)
            doppler = np.concatenate([p[1] for p in parts]).astype(np.float32)
            source = np.concatenate([p[2] for p in parts]).astype(np.int8)
            power = (40 - 20 * np.log10(np.maximum(np.linalg.norm(xyz, axis=1), 1.0))
                     + rng.normal(0, 2, len(xyz))).astype(np.float32)
            yield Frame("radar", k, int(stamp[k]), int(receive[k]), xyz, power, doppler, source,
                        float(np.linalg.norm(drone)))

    def _radar_static_points(self) -> np.ndarray:
        """Surface points of the static scene inside the radar's field of view (clutter sources)."""
        rng = np.random.default_rng([self.world.seed, self.flight_index, 55])
        az = rng.uniform(-np.pi, np.pi, 20000)
        el = rng.uniform(-0.2, 1.4, 20000)
        dirs = unit_vectors(az, el)
        ranges, hit = raycast(dirs, self.scene.boxes, self.scene.spheres, self.scene.ground_z_m)
        solid = np.isfinite(ranges) & (hit > 0)
        pts = dirs[solid] * ranges[solid, None]
        return pts[self.radar_in_fov(pts)] if len(pts) else pts
