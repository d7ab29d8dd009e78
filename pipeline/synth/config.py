"""Settings of the synthetic world. Every fact MMAUD.md tags [I] or [U] is a field here; the
real figures the world is built to match sit beside the settings (docs/WORLD.md compares them)."""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.config import CHALLENGE_CLASS_IDS, DEFAULT_CLASS_IDS, DEFAULT_TOPICS, Preset
from pipeline.errors import ConfigError
from pipeline.synth.airframe import Airframe, quadcopter
from pipeline.synth.flight import Dynamics, Pattern
from pipeline.synth.stats import FlightStatistics


@dataclass(frozen=True)
class DroneType:
    name: str
    airframe: Airframe  # what the beams meet, where the prism and the radar reflectors are
    dynamics: Dynamics  # how it flies


# Airframes from the makers' spec sheets (size without propellers, diagonal wheelbase, propeller
# diameter); the fuselage's share of the size and the prism's mount are assumed: a Leica mini
# prism on a short mount on top of the fuselage (MMAUD publishes neither). Dynamics are drawn so
# that whole flights give MMAUD.md's V1 statistics per type (`REAL_V1_DYNAMICS`; docs/WORLD.md).
DRONE_TYPES: dict[str, DroneType] = {
    # Mavic 2 Pro: 322 x 242 x 84 mm, diagonal 354 mm, 8.7" propellers
    "mavic2": DroneType("mavic2", quadcopter((0.21, 0.09, 0.08), 0.354, 0.022, 0.032, 0.221, (-0.02, 0.0, 0.07)),
                        Dynamics(1.00, 0.65, 8.0, 1.5, 2.4, (8.0, 26.0), 0.04, 0.008)),
    # Mavic 3: 347.5 x 283 x 107.7 mm, diagonal 380.1 mm, 9.4" propellers
    "mavic3": DroneType("mavic3", quadcopter((0.22, 0.10, 0.09), 0.380, 0.025, 0.035, 0.239, (-0.02, 0.0, 0.08)),
                        Dynamics(1.00, 0.35, 8.0, 1.5, 2.3, (1.0, 3.5), 0.06, 0.012)),
    # Phantom 4 Pro: diagonal 350 mm, 196 mm tall with its landing gear, 9.45" propellers
    "phantom4": DroneType("phantom4", quadcopter((0.20, 0.20, 0.12), 0.350, 0.040, 0.040, 0.240, (0.0, 0.0, 0.09),
                                                 legs_m=0.10),
                          Dynamics(0.92, 0.40, 7.0, 1.3, 2.1, (2.0, 8.0), 0.06, 0.012)),
    # Avata: 180 x 180 x 80 mm, ducted 2.9" propellers (the ducts as wide arms)
    "avata": DroneType("avata", quadcopter((0.12, 0.10, 0.06), 0.180, 0.040, 0.030, 0.074, (0.0, 0.0, 0.06)),
                       Dynamics(0.80, 0.55, 8.0, 1.2, 2.6, (5.0, 16.0), 0.04, 0.010)),
    # Matrice 300 RTK: 810 x 670 x 430 mm, diagonal 895 mm, 21" propellers, landing gear
    "m300": DroneType("m300", quadcopter((0.42, 0.34, 0.20), 0.895, 0.045, 0.080, 0.533, (0.0, 0.0, 0.14),
                                         legs_m=0.25),
                      Dynamics(0.95, 0.50, 5.0, 1.2, 2.6, (2.0, 9.0), 0.06, 0.012)),
}

# MMAUD.md, "Real flight dynamics": one V1 rooftop flight per type, 10 Hz Leica ground truth,
# speeds and accelerations from central differences after a 5-sample moving average.
REAL_V1_DYNAMICS: dict[str, FlightStatistics] = {
    "m300": FlightStatistics(0.69, 1.50, 2.46, 0.32, 1.07, 1.98, 4.2, 13.8, 21.9, 27.1, 9.2, 18.9, 0.25),
    "mavic2": FlightStatistics(0.35, 1.50, 3.87, 0.17, 0.66, 1.83, 3.7, 15.1, 21.4, 24.7, 8.4, 17.5, 0.47),
    "mavic3": FlightStatistics(0.83, 1.50, 2.07, 0.32, 0.87, 1.76, 4.2, 15.3, 21.6, 25.2, 8.9, 19.2, 0.13),
    "phantom4": FlightStatistics(0.71, 1.38, 2.14, 0.31, 0.93, 1.59, 4.5, 14.4, 19.5, 24.0, 8.0, 18.9, 0.22),
    "avata": FlightStatistics(0.41, 1.14, 2.18, 0.22, 0.58, 2.01, 3.1, 12.1, 18.7, 20.3, 8.2, 18.5, 0.37),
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
    bird_size_m: tuple[float, float, float] = (0.3, 0.3, 0.15)
    bird_visit_s: tuple[float, float] = (8.0, 20.0)  # each bird is around for one such stretch
    person_speed_mps: float = 1.4
    car_speed_mps: float = 5.0
    sky_noise_per_frame: float = 3.0  # far returns (100-430 m) per Mid-360 frame


@dataclass(frozen=True)
class LidarConfig:
    """Beam density (points per steradian per frame) follows from rows / field of view:
    19,968 rows over the Mid-360's 5.7 sr give ~3.5k/sr, 24,000 Avia rows over 1.37 sr ~17.5k/sr.
    Each row has its own time in the 100 ms scan (rows in scan order)."""

    mid360_rows: int = 19968  # 208 packets of 96 rows
    mid360_elevation_deg: tuple[float, float] = (-7.0, 52.0)
    mid360_max_range_m: float = 70.0
    mid360_dropout: float = 0.05
    avia_rows: int = 24000
    avia_half_angle_deg: float = 38.6
    avia_max_range_m: float = 190.0
    range_noise_m: float = 0.02  # every return, drone hits included (<= 2 cm at 10 m, MMAUD.md)
    scan_s: float = 0.1  # one frame's rows are spread over this
    # The Livox SDK reports points as integer millimetres and reflectivity as an integer
    # 0-255; the ROS drivers turn them into floats, so real frames hold these quanta (MMAUD.md).
    point_resolution_m: float = 0.001  # 0: full precision


@dataclass(frozen=True)
class RadarConfig:
    """The Oculii radar's "enhanced" cloud as the challenge files show it (MMAUD.md): sparse
    (most scans empty), drone returns from a few reflectors on the airframe with range-accurate,
    angle-poor noise, static clutter, far ghosts, a stationary cluster near the rig that lasts
    seconds, and past points repeated, jittered, for about a second."""

    azimuth_half_fov_deg: float = 60.0
    elevation_fov_deg: tuple[float, float] = (10.0, 80.0)  # looks up
    max_range_m: float = 120.0
    detection_probability: float = 0.2  # per scan, the drone near and inside the FOV ...
    detection_half_range_m: float = 25.0  # ... halved at this range (falls as 1 / (1 + (r / r50)^4))
    points_per_detection: tuple[int, int] = (1, 3)  # reflectors seen in one scan
    range_noise_m: float = 0.05
    azimuth_noise_deg: float = 1.0
    elevation_noise_deg: float = 2.0
    doppler_noise_mps: float = 0.15
    clutter_per_scan: float = 0.12  # static-scene returns, Doppler ~ 0
    ghost_per_scan: float = 0.05  # far phantoms, 100-400 m
    multipath_probability: float = 0.08  # a mirror image of the drone below the ground
    # a stationary cluster near the rig at the drone's height (val/seq1: ~16 points, 2.2 m out,
    # per-axis spread 0.06-0.10 m, ~3 s, jittering from scan to scan)
    stationary_per_s: float = 1 / 40  # episodes start at this rate
    stationary_duration_s: tuple[float, float] = (2.0, 4.0)
    stationary_range_m: tuple[float, float] = (1.5, 3.0)  # horizontal, from the rig
    stationary_points: tuple[int, int] = (6, 12)  # fresh per scan; with the repeats ~16, as seen
    stationary_spread_m: tuple[float, float] = (0.06, 0.10)
    stationary_presence: float = 0.6  # share of the episode's scans that show it
    accumulation_s: float = 1.0  # the vendor's "enhanced" cloud repeats past points ...
    repeat_probability: float = 0.06  # ... each with this chance per scan ...
    repeat_jitter_m: float = 0.03  # ... jittered, not exact copies


@dataclass(frozen=True)
class GroundTruthConfig:
    start_delay_s: float = 2.0
    end_early_s: float = 1.5
    gap_s: float = 2.0
    noise_m: float = 0.005  # the Leica's, per axis (< 1 cm)


@dataclass(frozen=True)
class FlightConfig:
    name: str  # also the sequence name, e.g. 2023-08-24-11-14-40_mavic3
    drone: str
    split: str
    duration_s: float  # the recording's length
    start_ns: int  # the recording's first instant
    pattern: Pattern = Pattern.rooftop
    window: float = 0.0  # where in the whole flight the recording starts, as a share of what is left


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
        "gt": Clock(10.0, 0.003, (0.005, 0.020)),  # V1's Leica track at ~10 Hz (MMAUD.md)
    })
    doppler: bool = True  # bags carry the radar's Doppler; challenge folders do not


_DAY0_NS = 1_692_846_880 * 1_000_000_000  # 2023-08-24, the MMAUD V1 recording day
_HOUR_NS = 3_600_000_000_000


def _flights(duration_s: float) -> tuple[FlightConfig, ...]:
    """One flight per drone type (the `full` benchmark preset)."""
    plan = [("11-14-40", "mavic2", "train"), ("11-31-05", "mavic3", "train"),
            ("11-52-17", "phantom4", "train"), ("12-20-44", "m300", "test")]
    return tuple(
        FlightConfig(name=f"2023-08-24-{clock}_{drone}", drone=drone, split=split,
                     duration_s=duration_s, start_ns=_DAY0_NS + i * _HOUR_NS, window=0.3)
        for i, (clock, drone, split) in enumerate(plan)
    )


# The demo: two flights of each training type (mavic2, mavic3, phantom4) and two held-out
# validation flights, 40 s and 30 s; nine held-out M300 test flights of 20 s (EVALUATION.md: at
# least 9 test flights pooled, whole flights). Each records a window of a whole flight: take-off,
# passes at every tier, hovers, landing, a close hover and Carpark passes among them. The first
# four keep their names and order (train, train, train, test).
DEMO_PLAN = (
    ("11-14-40", "mavic2", "train", Pattern.rooftop, 0.2, 40.0),
    ("11-31-05", "mavic3", "train", Pattern.rooftop, 0.5, 40.0),
    ("11-52-17", "phantom4", "train", Pattern.rooftop, 0.0, 40.0),
    ("12-20-44", "m300", "test", Pattern.rooftop, 0.3, 20.0),
    ("13-05-12", "mavic2", "train", Pattern.close_hover, 0.0, 40.0),
    ("13-26-37", "mavic3", "val", Pattern.rooftop, 0.7, 30.0),
    ("13-48-03", "phantom4", "train", Pattern.carpark, 0.4, 40.0),
    ("14-10-55", "m300", "test", Pattern.close_hover, 0.0, 20.0),
    ("14-33-21", "m300", "test", Pattern.carpark, 0.5, 20.0),
    ("15-02-10", "mavic3", "train", Pattern.carpark, 0.6, 40.0),
    ("15-20-31", "phantom4", "val", Pattern.rooftop, 0.35, 30.0),
    ("15-41-07", "m300", "test", Pattern.rooftop, 0.0, 20.0),  # take-off
    ("16-02-44", "m300", "test", Pattern.rooftop, 0.6, 20.0),
    ("16-20-19", "m300", "test", Pattern.rooftop, 1.0, 20.0),  # landing
    ("16-38-52", "m300", "test", Pattern.carpark, 0.15, 20.0),
    ("16-57-30", "m300", "test", Pattern.close_hover, 0.0, 20.0),
    ("17-15-08", "m300", "test", Pattern.rooftop, 0.8, 20.0),
)


def demo_flights(duration_s: float | None = None) -> tuple[FlightConfig, ...]:
    """`DEMO_PLAN`, each flight `duration_s` long when given (else its own length)."""
    return tuple(
        FlightConfig(name=f"2023-08-24-{clock}_{drone}", drone=drone, split=split,
                     duration_s=duration_s or length_s, start_ns=_DAY0_NS + i * _HOUR_NS, pattern=pattern,
                     window=window)
        for i, (clock, drone, split, pattern, window, length_s) in enumerate(DEMO_PLAN)
    )


# Short sequences as the UG2+ challenge release has them (MMAUD.md: 102 training sequences of
# about 20 s over four drone types, validation ones of 5-9 s): every type near (a close hover),
# mid (a rooftop pass) and far (a Carpark pass) on a second day, so that a drone-type classifier
# meets each type at every range. They sit in a split of their own (`types`). The plan is drawn
# `short_draws` times; each draw cuts its passes from another part of the pattern (as the
# challenge's sequences are cut from whole flights), so a classifier can be trained on some draws
# and tested on at least 20 flights of the others (issue 23).
SHORT_FLIGHT_S = 12.0
SHORT_DRAWS = 4
_SHORT_WINDOWS = {Pattern.close_hover: (0.0, 0.0, 0.0, 0.0), Pattern.rooftop: (0.45, 0.25, 0.65, 0.35),
                  Pattern.carpark: (0.55, 0.30, 0.75, 0.40)}  # per draw: where in the pattern the cut starts
SHORT_PLAN = tuple((drone, pattern, windows[draw % len(windows)])
                   for draw in range(SHORT_DRAWS) for drone in ("mavic2", "mavic3", "phantom4", "m300")
                   for pattern, windows in _SHORT_WINDOWS.items())
_DAY1_NS = _DAY0_NS + 86_400 * 1_000_000_000


def short_flights(duration_s: float, draws: int = SHORT_DRAWS) -> tuple[FlightConfig, ...]:
    """The first `draws` draws of `SHORT_PLAN` as 2023-08-25 flights ten minutes apart from 09:00
    (a draw every two hours), each `duration_s` long."""
    per_draw = len(SHORT_PLAN) // SHORT_DRAWS
    if not 0 <= draws <= SHORT_DRAWS:
        raise ConfigError(f"params synth.short_draws must be 0-{SHORT_DRAWS}, got {draws}")
    return tuple(
        FlightConfig(name=f"2023-08-25-{9 + i // 6:02d}-{i % 6 * 10:02d}-00_{drone}", drone=drone, split="types",
                     duration_s=duration_s, start_ns=_DAY1_NS + i * 600_000_000_000, pattern=pattern, window=window)
        for i, (drone, pattern, window) in enumerate(SHORT_PLAN[: draws * per_draw])
    )


# The UG2+ challenge release (MMAUD.md): training sequences of about 20 s with ground truth and
# class, validation ones of 5-9 s without, of Mavic 3, M300 and Phantom 4 (the world has no M30);
# the challenge folders carry the Leica track at ~20 Hz. Sequence names are the folders'.
CHALLENGE_PLAN = (("train", "mavic3", Pattern.rooftop, 0.3, 20.0), ("train", "m300", Pattern.rooftop, 0.5, 20.0),
                  ("train", "phantom4", Pattern.close_hover, 0.0, 20.0), ("train", "mavic3", Pattern.close_hover, 0.0,
                                                                            20.0),
                  ("val", "m300", Pattern.close_hover, 0.0, 8.8), ("val", "phantom4", Pattern.rooftop, 0.6, 6.0))
_DAY2_NS = _DAY0_NS + 2 * 86_400 * 1_000_000_000


def challenge_flights(duration_s: float | None = None) -> tuple[FlightConfig, ...]:
    counts: dict[str, int] = {}
    flights = []
    for i, (split, drone, pattern, window, length_s) in enumerate(CHALLENGE_PLAN):
        counts[split] = counts.get(split, 0) + 1
        flights.append(FlightConfig(name=f"{split}-seq{counts[split]:04d}", drone=drone, split=split,
                                    duration_s=min(duration_s or length_s, length_s),
                                    start_ns=_DAY2_NS + i * 600_000_000_000, pattern=pattern, window=window))
    return tuple(flights)


def preset_config(preset: Preset, seed: int = 0, duration_s: float | None = None,
                  short_draws: int = SHORT_DRAWS) -> WorldConfig:
    """`demo`: the 17 flights of `DEMO_PLAN` (20-40 s each; all `duration_s` long when given),
    then `short_draws` x twelve 12 s ones (`SHORT_PLAN`, no longer than `duration_s`). `full`: four
    180 s flights, for benchmarks. `challenge`: the UG2+ release's sequences (`CHALLENGE_PLAN`), for
    `synth --format challenge`. Every preset writes the sensors' real rows (19,968 Mid-360,
    24,000 Avia: `LidarConfig`), as a user's MMAUD bags hold them: at half / quarter density the
    demo saw the drone on 58 % of its test frames where the real sensors' density sees it on 74 %.

    The Mid-360 forms a drone cluster mostly in the near part of a flight (hits ~ density x
    area / range^2) and misses it farther out, as in MMAUD, so the radar has to carry the far part.
    """
    if preset == Preset.demo:
        short_s = min(SHORT_FLIGHT_S, duration_s or SHORT_FLIGHT_S)
        flights = demo_flights(duration_s) + short_flights(short_s, short_draws)
        return WorldConfig(flights=flights, seed=seed)
    if preset == Preset.challenge:
        clocks = {**WorldConfig(flights=()).clocks, "gt": Clock(20.0, 0.003, (0.005, 0.020))}
        return WorldConfig(flights=challenge_flights(duration_s), seed=seed, class_ids=dict(CHALLENGE_CLASS_IDS),
                           clocks=clocks)
    return WorldConfig(flights=_flights(duration_s or 180.0), seed=seed)
