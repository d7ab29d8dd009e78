"""One simulated flight: a drone flying a real-looking plan and what each MMAUD sensor records.

Every frame draws from its own generator seeded by (seed, flight, sensor, frame), so a frame's
content does not depend on which other frames were made (or in which process). Exactly rounded
arithmetic only (`exactmath`), so the same seed gives the same frames on every CPU. The Python
API returns what the bags do not carry: per-row source labels (which rows are drone hits), the
body's and the prism's true trajectories.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterator
from dataclasses import dataclass
from enum import IntEnum
from functools import cached_property, lru_cache

import numpy as np

from pipeline.synth import exactmath as xm
from pipeline.synth.airframe import Airframe, Box, directions_to_body, intersect, rotate_heading, to_body
from pipeline.synth.config import DRONE_TYPES, FlightConfig, WorldConfig
from pipeline.synth.flight import FlightPlan, make_plan
from pipeline.synth.scene import Reach, Scene, box_reach, build_scene, mover_boxes, raycast, sphere_reach, unit_vectors

NS = 1_000_000_000
MODALITIES = ("mid360", "avia", "radar", "gt")
_SENSOR_IDS = {name: i for i, name in enumerate(MODALITIES)}
_DEG = xm.PI / 180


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
    stationary = 12  # the radar's stationary cluster near the rig


@dataclass(frozen=True)
class Frame:
    modality: str
    index: int
    stamp_ns: int  # header.stamp, the sensor's own clock (a LiDAR frame's first row)
    receive_ns: int  # bag time, later than the stamp
    xyz: np.ndarray  # (R, 3) float32; lidar rows include (0,0,0) "no return" rows; gt (1, 3)
    intensity: np.ndarray  # (R,) float32 (lidar intensity / reflectivity, radar power)
    doppler: np.ndarray  # (R,) float32 m/s (radar; zeros elsewhere)
    source: np.ndarray  # (R,) int8 Source codes
    drone_range_m: float  # true sensor-to-body range at the stamp
    time_offset_ns: np.ndarray | None = None  # (R,) int64 per LiDAR row: its time in the scan


_BIRD = Airframe((Box((0.0, 0.0, 0.0), (0.15, 0.15, 0.075)),), (), (0.0, 0.0, 0.0), ((0.0, 0.0, 0.0),))


@dataclass(frozen=True)
class StationaryEpisode:
    start_s: float
    end_s: float
    centre_m: np.ndarray  # (3,)
    spread_m: float
    points: tuple[int, int]


class FlightSim:
    """A flight in the world: its scene, plan, birds, the radar's stationary episodes and the
    four sensor streams. Times `t_s` are seconds since the recording's start."""

    def __init__(self, world: WorldConfig, flight_index: int) -> None:
        self.world = world
        self.flight_index = flight_index
        self.flight: FlightConfig = world.flights[flight_index]
        self.drone = DRONE_TYPES[self.flight.drone]
        setup = np.random.default_rng([world.seed, flight_index, 99])
        self.scene: Scene = build_scene(world.scene, setup)
        self.plan: FlightPlan = make_plan(self.flight.pattern, self.drone.dynamics, world.scene.ground_z_m,
                                          np.random.default_rng([world.seed, flight_index, 98]), self.flight.duration_s)
        self.plan_offset_s = self.flight.window * max(self.plan.duration_s - self.flight.duration_s, 0.0)
        self._birds = []
        for _ in range(world.scene.n_birds):
            visit_s = setup.uniform(*world.scene.bird_visit_s)
            arrive_s = setup.uniform(0, max(self.flight.duration_s - visit_s, 0.0))
            self._birds.append((setup.uniform(8, 30), setup.uniform(-np.pi, np.pi), setup.uniform(3, 20),
                                setup.uniform(5, 10) / setup.uniform(8, 30), setup.uniform(0, 2 * np.pi),
                                arrive_s, arrive_s + visit_s))
        self.stationary = self._stationary_episodes(np.random.default_rng([world.seed, flight_index, 97]))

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
    def body_state(self, t_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) (n, 3) of the body centre at recording times `t_s`."""
        return self.plan.state(np.asarray(t_s, np.float64) + self.plan_offset_s)

    def prism_position(self, t_s: np.ndarray | float) -> np.ndarray:
        """(n, 3) the Leica prism: what the ground truth measures."""
        return self.body_state(t_s)[0] + rotate_heading(np.asarray(self.drone.airframe.prism_m), self.plan.heading)

    def truth_at(self, stamp_ns: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) (n, 3) of the prism at sensor stamps: the world's exact truth."""
        t = (np.atleast_1d(np.asarray(stamp_ns, np.int64)) - self.flight.start_ns) / NS
        return self.prism_position(t), self.body_state(t)[1]  # the prism rides the body: same velocity

    def bird_positions(self, t_s: float) -> np.ndarray:
        out = []
        for radius, az0, height, omega, phase, arrive_s, leave_s in self._birds:
            if not arrive_s <= t_s < leave_s:
                continue  # the odd bird: around for a stretch of the flight, then gone
            s_az, c_az = xm.sin_cos(az0 + omega * t_s)
            s_w = xm.sin(phase + 0.3 * t_s)
            s_h = xm.sin(0.5 * t_s + phase)
            out.append([radius * float(c_az) + 3 * float(s_w), radius * float(s_az), height + 1.5 * float(s_h)])
        return np.asarray(out, float).reshape(-1, 3)

    # --- LiDARs --------------------------------------------------------------------------
    @cached_property
    def _static_reach(self) -> tuple[list[Reach], list[Reach]]:
        """The static boxes' and the crowns' `Reach`: the same every frame."""
        return [box_reach(lo, hi) for lo, hi in self.scene.boxes], [sphere_reach(s) for s in self.scene.spheres]

    @cached_property
    def _hit_sources(self) -> np.ndarray:
        """Source code of each raycast hit index (static boxes, car, person, crowns), then
        Source.none for hit -1."""
        n_buildings, n_boxes = self.world.scene.n_buildings, len(self.scene.boxes) + 2  # + the car, the person
        codes = np.full(1 + n_boxes + len(self.scene.spheres) + 1, Source.none, np.int8)
        codes[0] = Source.ground
        codes[1 : 1 + n_buildings] = Source.building
        codes[1 + n_buildings : n_boxes - 1] = Source.tree  # trunks
        codes[n_boxes - 1], codes[n_boxes] = Source.car, Source.person
        codes[1 + n_boxes : -1] = Source.tree  # crowns
        return codes

    def _cast(self, dirs: np.ndarray, t_s: float, max_range_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Ranges (inf = no return) and Source codes of the scene for rays from the sensor origin."""
        movers = mover_boxes(self.scene, self.world.scene, t_s)
        static_boxes, crowns = self._static_reach
        reach = [*static_boxes, *(box_reach(lo, hi) for lo, hi in movers), *crowns]
        rng_m, hit = raycast(dirs, np.concatenate([self.scene.boxes, movers]), self.scene.spheres,
                             self.scene.ground_z_m, reach)
        source = self._hit_sources[hit]  # hit -1 maps to the trailing Source.none
        far = rng_m > max_range_m
        return np.where(far, np.inf, rng_m), np.where(far, Source.none, source).astype(np.int8)

    def _target_hits(self, airframe: Airframe, centre_at, mid: np.ndarray, heading: np.ndarray, dirs: np.ndarray,
                     t_s: float, row_offset_s: np.ndarray, scene_m: np.ndarray, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Rows whose beam meets the target first, and their ranges: each beam cast against the
        airframe where it is at that row's time t_s + row_offset_s (the target moves during the
        scan); `mid` (3,) is its centre at the middle row's time."""
        distance = float(xm.norm3(mid))
        reach = airframe.bounding_radius_m + 0.5  # the body's size and how far it moves in a scan
        if distance > reach:
            cos_cone = float(np.sqrt(1.0 - (reach / distance) ** 2))
            near = np.flatnonzero(xm.dot3(dirs, mid / distance) >= cos_cone)
        else:
            near = np.arange(len(dirs))
        if not len(near):
            return near, np.zeros(0)
        centres = centre_at(t_s + row_offset_s[near])
        d = dirs[near]
        t = intersect(airframe, to_body(np.zeros_like(d), centres, heading), directions_to_body(d, heading), rng)
        first = np.isfinite(t) & (t < scene_m[near])
        return near[first], t[first]

    def _lidar_frame(self, modality: str, k: int, t_s: float, stamp_ns: int, receive_ns: int,
                     dirs: np.ndarray, max_range_m: float, rng: np.random.Generator) -> Frame:
        lid = self.world.lidar
        rows = len(dirs)
        row_offset_ns, row_offset_s = _row_offsets(rows, round(lid.scan_s * NS))
        ranges, source = self._cast(dirs, t_s, max_range_m)
        # the body at the middle row's time and at the stamp, in one call
        body_mid, body = self.body_state(np.array([t_s + row_offset_s[rows // 2], t_s]))[0]
        hits, along = self._target_hits(self.drone.airframe, lambda t: self.body_state(t)[0], body_mid,
                                        self.plan.heading, dirs, t_s, row_offset_s, ranges, rng)
        keep = along <= max_range_m
        ranges[hits[keep]], source[hits[keep]] = along[keep], Source.drone
        for centre in self.bird_positions(t_s):
            birds, along = self._target_hits(_BIRD, lambda t, c=centre: np.tile(c, (len(t), 1)), centre,
                                             np.array([1.0, 0.0]), dirs, t_s, row_offset_s, ranges, rng)
            keep = along <= max_range_m
            ranges[birds[keep]], source[birds[keep]] = along[keep], Source.bird
        lost = rng.random(rows) < lid.mid360_dropout
        ranges[lost], source[lost] = np.inf, Source.none
        finite = np.isfinite(ranges)
        ranges = np.where(finite, ranges + rng.normal(0, lid.range_noise_m, rows), 0.0)
        xyz = dirs * ranges[:, None]
        intensity = np.where(finite, rng.uniform(5, 60, rows), 0.0)
        targets = (source == Source.drone) | (source == Source.bird)
        intensity[targets] = rng.uniform(20, 90, int(targets.sum()))
        if modality == "mid360":
            n_sky = rng.poisson(self.world.scene.sky_noise_per_frame)
            slots = rng.choice(rows, size=n_sky, replace=False)
            xyz[slots] = dirs[slots] * rng.uniform(100, 430, (n_sky, 1))
            intensity[slots] = rng.uniform(0, 5, n_sky)
            source[slots] = Source.sky_noise
        nothing = np.flatnonzero(source == Source.none)  # indices: ~2x faster to assign than a mask
        xyz[nothing] = 0.0  # +0.0, where dirs * 0 may have left -0.0
        intensity[nothing] = 0.0
        return Frame(modality, k, stamp_ns, receive_ns, _as_driver_floats(xyz, lid.point_resolution_m),
                     np.round(intensity).astype(np.float32), np.zeros(rows, np.float32), source,
                     float(xm.norm3(body)), row_offset_ns)

    def _mid360(self, k: int, t_s: float, stamp_ns: int, receive_ns: int, rng: np.random.Generator) -> Frame:
        lid = self.world.lidar
        lo, hi = lid.mid360_elevation_deg
        rows = lid.mid360_rows
        # Non-repetitive scan: uniform over the sphere band (uniform in sin(elevation)); the
        # azimuth's direction from a normalised Gaussian pair (uniform on the circle, no trig).
        sin_el = rng.uniform(float(xm.sin(lo * _DEG)), float(xm.sin(hi * _DEG)), rows)
        cos_el = np.sqrt(1.0 - sin_el * sin_el)
        g = rng.normal(size=(rows, 2))
        radius = np.sqrt(g[:, 0] * g[:, 0] + g[:, 1] * g[:, 1])
        dirs = np.stack([cos_el * g[:, 0] / radius, cos_el * g[:, 1] / radius, sin_el], axis=1)
        return self._lidar_frame("mid360", k, t_s, stamp_ns, receive_ns, dirs, lid.mid360_max_range_m, rng)

    def _avia(self, k: int, t_s: float, stamp_ns: int, receive_ns: int, rng: np.random.Generator) -> Frame:
        lid = self.world.lidar
        half = lid.avia_half_angle_deg * _DEG
        rows = lid.avia_rows
        # Rosette: petals of a rose curve around the zenith, rotating frame to frame.
        s = np.linspace(0, 1, rows, endpoint=False) + rng.uniform(0, 1)
        petal = np.abs(xm.sin(7 * xm.PI * s))
        theta = half * np.sqrt(petal * rng.uniform(0.9, 1.0, rows))
        phi = 2 * xm.PI * s * 1.618 + 0.3 * k
        dirs = unit_vectors(phi, xm.PI / 2 - theta)
        return self._lidar_frame("avia", k, t_s, stamp_ns, receive_ns, dirs, lid.avia_max_range_m, rng)

    def _gt(self, k: int, t_s: float, stamp_ns: int, receive_ns: int, rng: np.random.Generator) -> Frame:
        pos = self.prism_position(t_s) + rng.normal(0, self.world.gt.noise_m, (1, 3))
        return Frame("gt", k, stamp_ns, receive_ns, pos.astype(np.float32), np.zeros(1, np.float32),
                     np.zeros(1, np.float32), np.full(1, Source.drone, np.int8), float(xm.norm3(pos[0])))

    # --- radar ---------------------------------------------------------------------------
    def radar_in_fov(self, p: np.ndarray) -> np.ndarray:
        r = self.world.radar
        s_az, c_az = xm.sin_cos(r.azimuth_half_fov_deg * _DEG)
        s_lo, c_lo = xm.sin_cos(r.elevation_fov_deg[0] * _DEG)
        s_hi, c_hi = xm.sin_cos(r.elevation_fov_deg[1] * _DEG)
        horizontal = np.sqrt(p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1])
        azimuth_ok = (p[:, 0] > 0) & (np.abs(p[:, 1]) * c_az <= p[:, 0] * s_az)
        elevation_ok = (p[:, 2] * c_lo >= horizontal * s_lo) & (p[:, 2] * c_hi <= horizontal * s_hi)
        return azimuth_ok & elevation_ok & (xm.norm3(p) <= r.max_range_m)

    def _reflector_returns(self, t_s: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Points and Doppler of one detection: a few reflectors of the airframe, measured with
        the radar's noise (range accurate, angles poor)."""
        r = self.world.radar
        body, velocity = (a[0] for a in self.body_state(t_s))
        reflectors = np.asarray(self.drone.airframe.scatterers_m)
        n = int(rng.integers(r.points_per_detection[0], r.points_per_detection[1] + 1))
        picked = reflectors[rng.choice(len(reflectors), size=min(n, len(reflectors)), replace=False)]
        points = body + rotate_heading(picked, self.plan.heading)
        distance = xm.norm3(points)
        u = points / distance[:, None]
        across = np.sqrt(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1])
        e1 = np.stack([-u[:, 1], u[:, 0], np.zeros(len(u))], axis=1) / np.maximum(across, 1e-9)[:, None]
        e2 = np.stack([u[:, 1] * e1[:, 2] - u[:, 2] * e1[:, 1], u[:, 2] * e1[:, 0] - u[:, 0] * e1[:, 2],
                       u[:, 0] * e1[:, 1] - u[:, 1] * e1[:, 0]], axis=1)
        noisy = (points + u * rng.normal(0, r.range_noise_m, (len(u), 1))
                 + e1 * (distance * rng.normal(0, r.azimuth_noise_deg * _DEG, len(u)))[:, None]
                 + e2 * (distance * rng.normal(0, r.elevation_noise_deg * _DEG, len(u)))[:, None])
        doppler = xm.dot3(u, velocity[None]) + rng.normal(0, r.doppler_noise_mps, len(u))
        return noisy, doppler

    def _stationary_episodes(self, rng: np.random.Generator) -> list[StationaryEpisode]:
        r = self.world.radar
        episodes, t = [], 0.0
        s_lo, c_lo = xm.sin_cos((r.elevation_fov_deg[0] + 2.0) * _DEG)
        s_hi, c_hi = xm.sin_cos((r.elevation_fov_deg[1] - 2.0) * _DEG)
        while r.stationary_per_s > 0:
            t += float(rng.exponential(1.0 / r.stationary_per_s))
            if t >= self.flight.duration_s:
                break
            s_az, c_az = xm.sin_cos(rng.uniform(-0.8, 0.8) * r.azimuth_half_fov_deg * _DEG)
            horizontal = rng.uniform(*r.stationary_range_m)
            height = float(self.body_state(t)[0][0, 2])  # at the drone's height, inside the FOV
            height = min(max(height, horizontal * float(s_lo / c_lo)), horizontal * float(s_hi / c_hi))
            centre = np.array([horizontal * float(c_az), horizontal * float(s_az), height])
            episodes.append(StationaryEpisode(t, t + rng.uniform(*r.stationary_duration_s), centre,
                                              rng.uniform(*r.stationary_spread_m), r.stationary_points))
        return episodes

    def _radar_frames(self, t: np.ndarray, stamp: np.ndarray, receive: np.ndarray) -> Iterator[Frame]:
        """Raw scans, then the vendor's accumulation: past points reappear, jittered, for ~1 s."""
        r = self.world.radar
        history: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        static_points = self._radar_static_points()
        for k in range(len(t)):
            rng = np.random.default_rng([self.world.seed, self.flight_index, _SENSOR_IDS["radar"], k])
            t_s = float(t[k])
            pts, dop, src = [], [], []
            body = self.body_state(t_s)[0][0]
            distance = float(xm.norm3(body))
            detect = r.detection_probability / (1.0 + (distance / r.detection_half_range_m) ** 4)
            if self.radar_in_fov(body[None])[0] and rng.random() < detect:
                points, doppler = self._reflector_returns(t_s, rng)
                pts.append(points)
                dop.append(doppler)
                src.append(np.full(len(points), Source.drone))
                if rng.random() < r.multipath_probability:
                    mirror = body * [1, 1, -1] + [0, 0, 2 * self.scene.ground_z_m]
                    pts.append(mirror[None] + rng.normal(0, 0.3, (1, 3)))
                    dop.append(doppler[:1])
                    src.append(np.full(1, Source.multipath))
            for episode in self.stationary:
                if episode.start_s <= t_s < episode.end_s and rng.random() < r.stationary_presence:
                    n = int(rng.integers(episode.points[0], episode.points[1] + 1))
                    pts.append(episode.centre_m + rng.normal(0, episode.spread_m, (n, 3)))
                    dop.append(rng.normal(0, 0.05, n))
                    src.append(np.full(n, Source.stationary))
            n_clutter = rng.poisson(r.clutter_per_scan) if len(static_points) else 0
            if n_clutter:
                pick = static_points[rng.integers(0, len(static_points), n_clutter)]
                pts.append(pick + rng.normal(0, 0.25, pick.shape))
                dop.append(rng.normal(0, r.doppler_noise_mps / 3, n_clutter))
                src.append(np.full(n_clutter, Source.clutter))
            n_ghost = rng.poisson(r.ghost_per_scan)
            if n_ghost:
                az = rng.uniform(-r.azimuth_half_fov_deg, r.azimuth_half_fov_deg, n_ghost) * _DEG
                el = rng.uniform(*r.elevation_fov_deg, n_ghost) * _DEG
                pts.append(unit_vectors(az, el) * rng.uniform(100, 400, (n_ghost, 1)))
                dop.append(rng.uniform(-8, 8, n_ghost))
                src.append(np.full(n_ghost, Source.ghost))
            fresh = (np.concatenate(pts) if pts else np.empty((0, 3)), np.concatenate(dop) if dop else np.empty(0),
                     np.concatenate(src) if src else np.empty(0))
            history = [h for h in history if t_s - h[0] <= r.accumulation_s]
            repeats = []
            for _, h_pts, h_dop, h_src in history:
                m = rng.random(len(h_pts)) < r.repeat_probability
                if m.any():
                    jitter = rng.normal(0, r.repeat_jitter_m, (int(m.sum()), 3))
                    repeats.append((h_pts[m] + jitter, h_dop[m] + rng.normal(0, 0.05, int(m.sum())), h_src[m]))
            history.append((t_s, *fresh))
            parts = [fresh, *repeats]
            xyz = np.concatenate([p[0] for p in parts]).astype(np.float32).reshape(-1, 3)
            doppler = np.concatenate([p[1] for p in parts]).astype(np.float32)
            source = np.concatenate([p[2] for p in parts]).astype(np.int8)
            power = (40 - 20 * xm.log10(np.maximum(xm.norm3(xyz.astype(np.float64)), 1.0))
                     + rng.normal(0, 2, len(xyz))).astype(np.float32)
            yield Frame("radar", k, int(stamp[k]), int(receive[k]), xyz, power, doppler, source, distance)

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


def _as_driver_floats(xyz_m: np.ndarray, resolution_m: float) -> np.ndarray:
    """float32 metres as a Livox ROS driver writes them: integer quanta times the resolution."""
    if resolution_m <= 0:
        return xyz_m.astype(np.float32)
    quanta = np.divide(xyz_m, resolution_m)
    np.round(quanta, out=quanta)
    quanta *= resolution_m  # in place: the same roundings as new arrays, one array instead of three
    return quanta.astype(np.float32)


@lru_cache(maxsize=8)
def _row_offsets(rows: int, scan_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """(R,) int64 ns and float64 s: when in the scan each of a LiDAR frame's rows is taken (the
    same every frame; read-only, as frames share them)."""
    offset_ns = (np.arange(rows, dtype=np.int64) * scan_ns) // max(rows, 1)
    offset_s = offset_ns / NS
    offset_ns.flags.writeable = offset_s.flags.writeable = False
    return offset_ns, offset_s
