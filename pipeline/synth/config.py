"""Settings of the synthetic world. Every fact MMAUD.md tags [I] or [U] is a field here."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from pipeline.config import DEFAULT_CLASS_IDS, DEFAULT_TOPICS, Preset


@dataclass(frozen=True)
class DroneType:
    name: str
    cross_section_m2: float  # what the beam-density hit model sees
    size_m: tuple[float, float, float]  # body box (x, y, z) the hits are drawn in
    typical_speed_mps: float
    max_speed_mps: float


DRONE_TYPES: dict[str, DroneType] = {
    "mavic2": DroneType("mavic2", 0.08, (0.32, 0.24, 0.10), 3.0, 9.0),
    "mavic3": DroneType("mavic3", 0.10, (0.35, 0.29, 0.11), 3.5, 10.0),
    "phantom4": DroneType("phantom4", 0.12, (0.35, 0.35, 0.20), 3.0, 8.0),
    "avata": DroneType("avata", 0.06, (0.18, 0.18, 0.08), 4.0, 10.0),
    "m300": DroneType("m300", 0.45, (0.81, 0.67, 0.43), 2.5, 5.0),
}

@dataclass(frozen=True)
class Topics:
    mid360: str = DEFAULT_TOPICS["mid360"]
    avia: str = DEFAULT_TOPICS["avia"]
    radar: str = DEFAULT_TOPICS["radar"]
    gt: str = DEFAULT_TOPICS["gt"]


@dataclass(frozen=True)
class MessageTypes:
    mid360: str = "sensor_msgs/msg/PointCloud2"  # livox_ros_driver2 layout, point_step 26
    avia: str = "livox_ros_driver/msg/CustomMsg"
    radar: str = "sensor_msgs/msg/PointCloud"
    gt: str = "geometry_msgs/msg/PointStamped"


@dataclass(frozen=True)
class Clock:
    rate_hz: float
    jitter_s: float  # std of header.stamp around the nominal period
    latency_s: tuple[float, float]  # bag receive time - header.stamp, uniform range


@dataclass(frozen=True)
class SceneConfig:
    ground_z_m: float = -1.5
    n_buildings: int = 7
    building_distance_m: tuple[float, float] = (14.0, 55.0)
    n_trees: int = 12
    tree_distance_m: tuple[float, float] = (5.0, 40.0)
    # In front of the rig (|azimuth| below this) the field is open up to the given depth,
    # as on the MMAUD rooftop: trees and buildings there stand farther out.
    open_sector_rad: float = 0.75
    open_sector_depth_m: float = 35.0
    n_birds: int = 2
    bird_cross_section_m2: float = 0.04
    bird_visit_s: tuple[float, float] = (8.0, 20.0)  # each bird is around for one such stretch
    person_speed_mps: float = 1.4
    car_speed_mps: float = 5.0
    sky_noise_per_frame: float = 3.0  # far returns (100-430 m) per Mid-360 frame


@dataclass(frozen=True)
class LidarConfig:
    """Beam density (points per steradian per frame) follows from rows / field of view:
    19,968 rows over the Mid-360's 5.7 sr give ~3.5k/sr, 24,000 Avia rows over 1.37 sr ~17.5k/sr."""

    mid360_rows: int = 19968  # 208 packets of 96 rows
    mid360_elevation_deg: tuple[float, float] = (-7.0, 52.0)
    mid360_max_range_m: float = 70.0
    mid360_dropout: float = 0.05
    avia_rows: int = 24000
    avia_half_angle_deg: float = 38.6
    avia_max_range_m: float = 190.0
    range_noise_m: float = 0.02
    # The Livox SDK reports points as integer millimetres and reflectivity as an integer
    # 0-255; the ROS drivers turn them into floats, so real frames hold these quanta (MMAUD.md).
    point_resolution_m: float = 0.001  # 0: full precision


@dataclass(frozen=True)
class RadarConfig:
    azimuth_half_fov_deg: float = 60.0
    elevation_fov_deg: tuple[float, float] = (10.0, 80.0)  # looks up
    max_range_m: float = 120.0
    detection_probability: float = 0.3  # per scan, drone inside the FOV
    points_per_detection: tuple[int, int] = (1, 3)
    position_noise_m: float = 0.5
    doppler_noise_mps: float = 0.15
    clutter_per_scan: float = 0.12  # static-scene returns, Doppler ~ 0
    ghost_per_scan: float = 0.05  # far phantoms, 100-400 m
    multipath_probability: float = 0.08  # a mirror image of the drone below the ground
    accumulation_s: float = 1.0  # the vendor's "enhanced" cloud repeats past points
    repeat_probability: float = 0.06  # each past point reappears with this chance


@dataclass(frozen=True)
class GroundTruthConfig:
    start_delay_s: float = 2.0
    end_early_s: float = 1.5
    gap_s: float = 2.0
    noise_m: float = 0.005


@dataclass(frozen=True)
class FlightConfig:
    name: str  # also the sequence name, e.g. 2023-08-24-11-14-40_mavic3
    drone: str
    split: str
    duration_s: float
    start_ns: int
    distance_m: tuple[float, float] = (6.0, 24.0)  # horizontal distance of the flight centre
    height_m: tuple[float, float] = (4.0, 14.0)  # above the sensor


@dataclass(frozen=True)
class WorldConfig:
    flights: tuple[FlightConfig, ...]
    seed: int = 0
    scene: SceneConfig = field(default_factory=SceneConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    radar: RadarConfig = field(default_factory=RadarConfig)
    gt: GroundTruthConfig = field(default_factory=GroundTruthConfig)
    topics: Topics = field(default_factory=Topics)
    types: MessageTypes = field(default_factory=MessageTypes)
    class_ids: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_CLASS_IDS))
    clocks: dict[str, Clock] = field(default_factory=lambda: {
        "mid360": Clock(10.0, 0.0005, (0.015, 0.030)),
        "avia": Clock(10.0, 0.0005, (0.012, 0.025)),
        "radar": Clock(15.0, 0.004, (0.030, 0.080)),
        "gt": Clock(10.0, 0.003, (0.005, 0.020)),
    })


_DAY0_NS = 1_692_846_880 * 1_000_000_000  # 2023-08-24, the MMAUD V1 recording day


def _flights(duration_s: float, distance_m: tuple[float, float], height_m: tuple[float, float]
             ) -> tuple[FlightConfig, ...]:
    """One flight per drone type, all in the same range band (the `full` benchmark preset)."""
    plan = [("11-14-40", "mavic2", "train"), ("11-31-05", "mavic3", "train"),
            ("11-52-17", "phantom4", "train"), ("12-20-44", "m300", "test")]
    return tuple(
        FlightConfig(name=f"2023-08-24-{clock}_{drone}", drone=drone, split=split,
                     duration_s=duration_s, start_ns=_DAY0_NS + i * 3_600_000_000_000,
                     distance_m=distance_m, height_m=height_m)
        for i, (clock, drone, split) in enumerate(plan)
    )


# Range bands (horizontal distance of the flight centre, height above the sensor), after
# MMAUD.md: drones 2 m to ~100 m away, V1 flights mostly below 30 m, challenge labels 5-19 m
# out and 8-16 m up. The near band puts the drone above the Mid-360's 52 deg ceiling at
# times (only the upward-looking Avia and radar see it there).
NEAR = ((3.0, 8.0), (2.0, 8.0))
MID = ((8.0, 20.0), (4.0, 12.0))
FAR = ((14.0, 30.0), (6.0, 16.0))

# The demo: every training type flown near and far, one held-out validation flight, and
# three held-out M300 test flights (near, mid, far). The first four keep their names.
DEMO_PLAN = (
    ("11-14-40", "mavic2", "train", FAR), ("11-31-05", "mavic3", "train", NEAR),
    ("11-52-17", "phantom4", "train", NEAR), ("12-20-44", "m300", "test", MID),
    ("13-05-12", "mavic2", "train", NEAR), ("13-26-37", "mavic3", "val", MID),
    ("13-48-03", "phantom4", "train", FAR), ("14-10-55", "m300", "test", NEAR),
    ("14-33-21", "m300", "test", FAR),
)


def demo_flights(duration_s: float) -> tuple[FlightConfig, ...]:
    return tuple(
        FlightConfig(name=f"2023-08-24-{clock}_{drone}", drone=drone, split=split, duration_s=duration_s,
                     start_ns=_DAY0_NS + i * 3_600_000_000_000, distance_m=distance, height_m=height)
        for i, (clock, drone, split, (distance, height)) in enumerate(DEMO_PLAN)
    )


# Short sequences as the UG2+ challenge release has them (MMAUD.md: 102 training sequences of
# about 20 s over four drone types, validation ones of 5-9 s): every type flown near, mid and
# far on a second day, so that a drone-type classifier meets each type at every range. They
# sit in a split of their own (`types`), outside the trajectories' held-out-type split.
SHORT_FLIGHT_S = 12.0
SHORT_PLAN = tuple((drone, band) for drone in ("mavic2", "mavic3", "phantom4", "m300") for band in (NEAR, MID, FAR))
_DAY1_NS = _DAY0_NS + 86_400 * 1_000_000_000


def short_flights(duration_s: float) -> tuple[FlightConfig, ...]:
    """`SHORT_PLAN` as 2023-08-25 flights ten minutes apart from 09:00, each `duration_s` long."""
    return tuple(
        FlightConfig(name=f"2023-08-25-{9 + i // 6:02d}-{i % 6 * 10:02d}-00_{drone}", drone=drone, split="types",
                     duration_s=duration_s, start_ns=_DAY1_NS + i * 600_000_000_000, distance_m=distance,
                     height_m=height)
        for i, (drone, (distance, height)) in enumerate(SHORT_PLAN)
    )


def preset_config(preset: Preset, seed: int = 0, duration_s: float | None = None) -> WorldConfig:
    """`demo`: nine 40 s flights (`DEMO_PLAN`), then twelve 12 s ones (`SHORT_PLAN`, no longer
    than `duration_s`), at half Mid-360 / quarter Avia row density, so the whole demo pipeline
    runs in minutes. `full`: real density (19,968 / 24,000 rows), four
    180 s flights, for benchmarks.

    At half density the Mid-360 forms a drone cluster only in the near part (hits ~ density x
    area / range^2) and mostly misses it farther out, as in MMAUD, so the radar has to carry
    the far part.
    """
    if preset == Preset.demo:
        lidar = replace(LidarConfig(), mid360_rows=96 * 104, avia_rows=6000)
        long_s = duration_s or 40.0
        flights = demo_flights(long_s) + short_flights(min(SHORT_FLIGHT_S, long_s))
        return WorldConfig(flights=flights, seed=seed, lidar=lidar)
    return WorldConfig(flights=_flights(duration_s or 180.0, (4.0, 24.0), (3.0, 14.0)), seed=seed)
