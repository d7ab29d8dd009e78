"""Every stage's params as frozen dataclasses, with their defaults, declared once.

`section(name, mapping)` turns a `params.yaml` section into its dataclass: unknown keys at
any depth and wrong types are one-line `ConfigError`s naming `params <section>.<key>`.
Closed choices are str enums. Reading the YAML file is the CLI's job (`stages/cli.py`);
nothing here touches the file system.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from pipeline import mapping
from pipeline.errors import ConfigError
from pipeline.schema import MODALITIES

# --- closed choices -------------------------------------------------------------------------


class Preset(StrEnum):
    demo = "demo"  # the default repro's flights, at the sensors' real LiDAR density
    full = "full"  # real density and flight length, for benchmarks
    challenge = "challenge"  # UG2+ challenge sequences: ~20 s train (with truth), 5-9 s val (without)


class BagFormat(StrEnum):
    ros1 = "ros1"
    rosbag2_mcap = "rosbag2-mcap"
    rosbag2_sqlite3 = "rosbag2-sqlite3"


class SynthFormat(StrEnum):
    """What `synth` writes: the bag formats, or the UG2+ challenge's folders of .npy frames."""

    ros1 = "ros1"
    rosbag2_mcap = "rosbag2-mcap"
    rosbag2_sqlite3 = "rosbag2-sqlite3"
    challenge = "challenge"


class Compression(StrEnum):
    bz2 = "bz2"
    lz4 = "lz4"
    none = "none"


class Executor(StrEnum):
    local = "local"  # processes on this machine
    ray = "ray"  # Ray core tasks: a local Ray or an existing cluster (`ray_address`)


class OnBadMessage(StrEnum):
    error = "error"  # stop with a one-line error naming the message
    skip = "skip"  # count and leave out undecodable messages


class OnDamagedBag(StrEnum):
    error = "error"  # a truncated or damaged bag is a one-line error naming --salvage
    salvage = "salvage"  # keep every intact chunk (past damaged ones), report what was lost


class GtMode(StrEnum):
    interpolate = "interpolate"  # linear between the samples around the stamp (the MMAUD maintainers' advice)
    nearest = "nearest"  # the nearest sample within tolerance_ms.gt


class Loss(StrEnum):
    smooth_l1 = "smooth_l1"
    rmse = "rmse"


class Selection(StrEnum):
    """Which epoch `train` keeps, by its figure on the validation flights."""

    rmse = "rmse"  # the paper's: RMSE over every validation frame with points
    median = "median"  # the median error over the frames whose points hold the drone (robust to lost frames)


class Attention(StrEnum):
    paper = "paper"  # pooled query, one pooled key: softmax is always 1
    token = "token"  # pooled query over the other modality's per-point tokens


class ReferenceInput(StrEnum):
    absolute = "absolute"  # the anchor's xyz: lets the network learn where the training drones flew
    range = "range"  # only the anchor's range and elevation: nothing to memorise a flight by


class Modalities(StrEnum):
    fusion = "fusion"
    lidar = "lidar"
    radar = "radar"


# --- shared defaults (synth writes them, extract expects them) --------------------------------

# MMAUD V1 drone types; the challenge uses its own map (0 Mavic 3, 1 M30, 2 M300, 3 Phantom 4).
DEFAULT_CLASS_IDS: dict[str, int] = {"mavic2": 0, "mavic3": 1, "phantom4": 2, "avata": 3, "m300": 4}
CHALLENGE_CLASS_IDS: dict[str, int] = {"mavic3": 0, "m30": 1, "m300": 2, "phantom4": 3}  # the likely map [I]
# The likely MMAUD topics; the Livox names of the release are not published (MMAUD.md).
DEFAULT_TOPICS: dict[str, str] = {"mid360": "/livox/lidar", "avia": "/livox/avia",
                                  "radar": "/radar_enhanced_pcl", "gt": "/leica/point/relative"}


# --- synth ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SynthParams:
    preset: Preset = Preset.demo
    seed: int = 0
    format: SynthFormat = SynthFormat.ros1
    compression: Compression = Compression.bz2
    duration_s: float | None = None  # None: the preset's flight length
    short_draws: int = 4  # demo: draws of the twelve short flights (pipeline.synth.config.SHORT_PLAN), 0-4
    topics: dict[str, str] = field(default_factory=dict)  # overrides of DEFAULT_TOPICS
    types: dict[str, str] = field(default_factory=dict)  # overrides of the message types
    class_ids: dict[str, int] = field(default_factory=dict)  # overrides of DEFAULT_CLASS_IDS
    workers: int = 2

    def __post_init__(self) -> None:
        for name, by_modality in (("topics", self.topics), ("types", self.types)):
            if bad := sorted(set(by_modality) - set(MODALITIES)):
                raise ConfigError(f"{name}: unknown modality {bad[0]!r}; modalities are {', '.join(MODALITIES)}")
        if self.format != SynthFormat.ros1 and self.compression != Compression.none:
            raise ConfigError(f"compression {self.compression} applies to ROS1 bags only; use compression none "
                             f"with format {self.format}")


# --- extract ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExtractParams:
    topics: dict[str, str | None] = field(default_factory=dict)  # modality -> topic; absent: detect by type
    required: tuple[str, ...] = ("mid360",)
    tolerance_ms: dict[str, float] = field(default_factory=lambda: {"avia": 50.0, "radar": 70.0, "gt": 100.0})
    # Bags whose stem matches with the same `sequence` group belong to one sequence.
    group_pattern: str = r"^(?P<sequence>.+?)(?:_gt|_groundtruth|_leica|_sensors)?$"
    drone_pattern: str = r"(?i)(mavic2|mavic3|phantom4|avata|m300|m30)"
    class_ids: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_CLASS_IDS))
    on_bad_message: OnBadMessage = OnBadMessage.error
    # Not in the fingerprint: intact bags give the same output either way, and a sequence
    # salvaged earlier is redone (and refused) when this is `error` again.
    on_damaged_bag: OnDamagedBag = OnDamagedBag.error
    # Ground truth at each reference stamp: interpolated between samples at most gt_max_gap_ms
    # apart (250 ms: the ~5 Hz Leica track of the V1 bags, with jitter), or the nearest sample.
    gt_mode: GtMode = GtMode.interpolate
    gt_max_gap_ms: float = 250.0
    # The radar's "enhanced" cloud repeats past points for ~1 s, jittered: a point within
    # radar_repeat_match_m of one seen at most radar_repeat_window_ms before is its repeat and gets
    # its age (window 0: every point fresh; match 0: exact copies only). 0.2 m: the jitter of the
    # stationary cluster of the real val/seq1, 0.06-0.10 m per axis (MMAUD.md).
    radar_repeat_window_ms: float = 1500.0
    radar_repeat_match_m: float = 0.2
    workers: int = 1  # chunk-aligned slices of a ROS1 bag decoded in parallel
    # Sequences decoding, aligning or writing at once (each holds its decoded spill on disk
    # until written): the next one decodes while the last one aligns and writes.
    sequences_in_flight: int = 2
    executor: Executor = Executor.local
    # executor ray: a cluster ("auto", "ray://host:10001"); null: RAY_ADDRESS, else a new local Ray
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if bad := sorted(set(self.topics) - set(MODALITIES)):
            raise ConfigError(f"topics: unknown modality {bad[0]!r}; modalities are {', '.join(MODALITIES)}")
        if bad := sorted(set(self.required) - set(MODALITIES)):
            raise ConfigError(f"required: unknown modality {bad[0]!r}; modalities are {', '.join(MODALITIES)}")
        if self.workers < 1:
            raise ConfigError("workers must be at least 1")
        if self.sequences_in_flight < 1:
            raise ConfigError("sequences_in_flight must be at least 1")


# --- cluster ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class BackgroundParams:
    voxel_m: float = 0.5
    window_frames: int = 20
    static_min_fraction: float = 0.5
    static_min_windows: int = 3
    ground_z_m: float = -1.5
    ground_margin_m: float = 0.3
    max_range_m: float = 90.0
    # a static structure no larger than this in every axis, touching no other, stays foreground:
    # a drone hovering for most of the sequence (the largest airframe, 0.9 m, drifting about its spot)
    compact_m: float = 2.5
    enabled: bool = True


@dataclass(frozen=True)
class HdbscanParams:
    min_cluster_size: int = 3
    min_samples: int = 2  # hdbscan-package convention (sklearn's k = this + 1)
    cluster_selection_epsilon_m: float = 0.5
    allow_single_cluster: bool = True


@dataclass(frozen=True)
class TrackletParams:
    block_frames: int = 20  # K of the paper
    gate_m: float = 1.0
    max_speed_mps: float = 12.0
    max_gap_frames: int = 2
    label_distance_m: float = 1.5  # a tracklet is "drone" when its median distance to GT is below this


class FilterPosition(StrEnum):
    """How the LSTM filter sees a cluster's centroid."""

    xyz = "xyz"  # the paper's: x, y, z in the rig frame
    # horizontal range and height: blind to azimuth, so it cannot learn where the training flights'
    # drones happened to fly (measured on the demo: params.yaml, beside cluster.filter)
    range_height = "range_height"


@dataclass(frozen=True)
class ClusterFilterParams:
    hidden_size: int = 32
    num_layers: int = 1
    epochs: int = 40
    batch_size: int = 64
    learning_rate: float = 3e-3
    keep_threshold: float = 0.5
    seed: int = 0
    # sequence-name globs outside the training split whose labelled tracklets the filter trains on
    # as well (never a test flight's: a pattern that names one is a config error)
    also_train_on: tuple[str, ...] = ()
    position: FilterPosition = FilterPosition.xyz


@dataclass(frozen=True)
class ClusterParams:
    background: BackgroundParams = field(default_factory=BackgroundParams)
    hdbscan: HdbscanParams = field(default_factory=HdbscanParams)
    tracklets: TrackletParams = field(default_factory=TrackletParams)
    filter: ClusterFilterParams = field(default_factory=ClusterFilterParams)
    lidar_pad: int = 64
    radar_pad: int = 32
    radar_max_range_m: float = 80.0  # range gate: the radar's far ghosts (100-400 m) never reach a shard
    # True: every step reads past frames only (the background map from the windows before a
    # frame's own, the LSTM filter over a tracklet's frames up to each frame), so a tracker over
    # these shards could run live; False: the paper's (whole-sequence map, whole-block tracklets)
    causal: bool = False
    # split -> drone names or sequence-name globs; unmatched sequences go to "other"
    splits: dict[str, list[str]] = field(default_factory=lambda: {
        "train": ["mavic2", "mavic3", "phantom4"], "test": ["m300"]})
    workers: int = 2  # sequences clustered in parallel (executor local)
    executor: Executor = Executor.local
    ray_address: str | None = None  # as extract.ray_address

    def __post_init__(self) -> None:
        if self.lidar_pad < 1 or self.radar_pad < 1:
            raise ConfigError("lidar_pad and radar_pad must be at least 1")


# --- train ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SmootherParams:
    """The robust smoother and causal tracker over per-frame evidence (`pipeline.tracking.smoother`).
    Measurement noise figures are the sensors' (MMAUD.md, DESIGN.md); the process noise trades
    lag against noise and belongs to the drones' dynamics."""

    motion_order: int = 2  # 2: constant velocity (white acceleration); 3: constant acceleration (white jerk)
    process_noise: float = 8.0  # std of the white noise: m/s^2 (order 2) or m/s^3 (order 3)
    init_position_std_m: float = 10.0  # diffuse start: the first measurement counts once
    init_velocity_std_mps: float = 3.0
    init_accel_std_mps2: float = 5.0
    restart_after_s: float = 2.0  # causal: a track without gated evidence this long re-seeds
    student_t_dof: float = 4.0  # robust weights: heavy tails for outliers
    robust_iterations: int = 3  # reweighting passes per round
    refine_rounds: int = 2  # rounds of adding the raw candidates inside the gate of the track
    gate_chi2: float = 11.34  # chi-square, 3 dof, 99 %
    radar_noise_m: float = 0.5  # per radar point, per axis
    doppler_noise_mps: float = 0.3  # per radar point (the vendor's accumulation repeats stale ones)
    cluster_noise_m: float = 0.2  # a kept Mid-360 cluster centroid
    avia_noise_m: float = 0.3  # the Avia points' median
    fixed_std_m: float = 1.0  # per-frame estimates that carry no uncertainty of their own
    min_std_m: float = 0.05  # floor on a network's predicted standard deviation


@dataclass(frozen=True)
class MultiTargetParams:
    """The multi-target tracker over the frames' candidates (`pipeline.tracking.multi_target`):
    track management, the clutter memory, the drone score (a weighted sum of per-track features
    in [0, 1]) and the offline global association. Set by hand on the synthetic cases of
    tests/test_multi_target.py before any flight was scored; not tuned (never on the test split)."""

    process_noise_mps2: float = 2.0  # white acceleration of every track (hover-dominated flights)
    velocity_decay_s: float = 2.0  # the tracks' velocity time constant (0: constant velocity)
    init_velocity_std_mps: float = 3.0
    gate_chi2: float = 11.34  # chi-square, 3 dof, 99 %
    radar_group_m: float = 1.0  # a frame's radar points within this of a leader are one measurement
    radar_max_age_s: float = 0.3  # older repeats of radar points do not drive the tracks
    confirm_hits: int = 3  # M of the last N frames with an update confirm a tentative track
    confirm_frames: int = 5
    max_coast_s: float = 4.0  # a track without an update this long is deleted
    max_tracks: int = 64  # the least recently updated tentative tracks go first beyond this
    stationary_radius_m: float = 0.5  # clutter memory: a track without a kept cluster within this of its start ...
    stationary_min_s: float = 2.0  # ... for this long from its birth is stationary clutter, for good
    ground_z_m: float = -1.5  # the ground below the rig (as cluster.background)
    weight_probability: float = 0.4  # mean drone probability of its LiDAR updates
    # the drone probability an Avia update carries (the Avia has no LSTM filter: it looks up at open
    # sky, where its points are the drone's or a bird's); 0: none, as of a radar return
    avia_probability: float = 0.0
    weight_cluster: float = 0.3  # share of its updates from a kept Mid-360 cluster
    weight_persistence: float = 0.2  # updates over persistence_updates, capped at 1
    weight_height: float = 0.05  # mean height above ground over height_full_m, capped at 1
    weight_motion: float = 0.05  # extent of its updates over motion_full_m, capped at 1
    persistence_updates: int = 30
    height_full_m: float = 2.0
    motion_full_m: float = 2.0
    min_drone_score: float = 0.15  # below this a track is not the drone (also the "none" reward offline)
    switch_margin: float = 0.1  # causal: another track must score this much higher to take over
    # causal: the chosen track unseen this long yields the drone to one updated confirm_hits times since
    choice_max_coast_s: float = 1.0
    switch_cost: float = 2.0  # offline: the path's cost of changing track (or to / from none)

    def __post_init__(self) -> None:
        if not 1 <= self.confirm_hits <= self.confirm_frames:
            raise ConfigError("multi_target: confirm_hits must be at least 1 and at most confirm_frames (M of N)")




@dataclass(frozen=True)
class FusionConfig:
    """The network's shape (stored beside its weights, nanoGPT-style)."""

    attention: Attention = Attention.paper
    modalities: Modalities = Modalities.fusion
    width: int = 256
    head_hidden: int = 128
    reduction: int = 4  # channel-attention squeeze factor
    dropout: float = 0.1
    scale_m: float = 5.0
    reference_scale_m: float = 20.0
    reference_input: ReferenceInput = ReferenceInput.absolute  # what the network is told of its anchor
    radar_motion: bool = False  # radar points carry [Doppler / doppler_scale_mps, age_s] beside xyz
    doppler_scale_mps: float = 5.0
    uncertainty: bool = False  # a second head predicts the per-axis log std (trained by Gaussian NLL)


@dataclass(frozen=True)
class TrainParams:
    loss: Loss = Loss.smooth_l1
    smooth_l1_beta: float = 1.0
    learning_rate: float = 1e-3
    batch_size: int = 32
    epochs: int = 50  # Table 1 of the paper
    seed: int = 0
    device: str = "cpu"
    threads: int = 2  # fixed, so results do not depend on the machine's core count
    validation_split: str = "val"  # held-out flights (cluster.splits); the best epoch on them is kept
    augment_yaw: bool = False  # rotate each training sample about the vertical by a random angle
    # a frame is a training target only when one of the network's own points lies this close to
    # the truth (a candidate holds the drone); None: every frame with truth and points (the paper)
    target_within_m: float | None = None
    selection: Selection = Selection.rmse

    def __post_init__(self) -> None:
        if self.target_within_m is not None and self.target_within_m <= 0:
            raise ConfigError("train.target_within_m must be positive (or null: every frame, as the paper)")


@dataclass(frozen=True)
class TemporalConfig:
    """A sequence model over the frames of a flight (`pipeline.learning.temporal`): per-frame point
    encoders centred on a classical reference track, a GRU over time, corrections of the
    track's position and velocity per frame."""

    bidirectional: bool = True  # offline; False: causal (a forward GRU over the causal tracker's track)
    hidden_size: int = 64
    num_layers: int = 1
    window_frames: int = 48  # training windows (inference runs over whole flights)
    window_stride_frames: int = 16
    windows_per_batch: int = 8
    velocity_loss_weight: float = 0.5
    velocity_scale_mps: float = 5.0
    reference: SmootherParams = field(default_factory=SmootherParams)


# the drone-type classifier's features (`classify.ALL_FEATURES`): per LiDAR the hit rate and the hits'
# extent across the beam, vertically and along it, whether it saw the drone, and the track's motion; not
# the radar points near the track (held out, they made it worse: near the rig they are the stationary
# radar cluster, a pattern's, not a type's)
DEFAULT_CLASSIFIER_FEATURES = ("log_avia_rate", "avia_across_m", "avia_vertical_m", "avia_depth_m", "avia_unseen",
                               "log_mid360_rate", "mid360_across_m", "mid360_vertical_m", "mid360_depth_m",
                               "mid360_unseen", "speed_mps", "speed_p90_mps", "accel_mps2")


@dataclass(frozen=True)
class ClassifierParams:
    """The drone-type classifier (`pipeline.learning.classify`): trained on held-out-flight splits where
    every type appears on both sides (not the trajectories' held-out-type split)."""

    train_flights: list[str] = field(default_factory=list)  # sequence names or globs
    test_flights: list[str] = field(default_factory=list)  # scored by `score`
    classes: list[str] = field(default_factory=lambda: ["mavic2", "mavic3", "phantom4", "m300"])
    # features over +- this many frames (0.5 s at 10 Hz), chosen by leave-one-flight-out cross-validation on
    # the training flights (held-out flight NLL 1.134 / 0.989 / 1.031 / 1.143 / 1.237 at 0 / 2 / 5 / 20 /
    # 100): short windows give the network many partly independent looks at a flight, which the flight's
    # mean log-probability pools
    window_frames: int = 2
    # the frame features the network reads (`classify.ALL_FEATURES`), chosen by leave-one-flight-out
    # cross-validation on the training flights (params.yaml says with what held-out figures)
    features: list[str] = field(default_factory=lambda: list(DEFAULT_CLASSIFIER_FEATURES))
    mid360_min_hits: int = 3  # fewer Mid-360 hits never reach the shards; `train` sets it from theirs
    rig_min_hits: int = 8  # a frame measures the Mid-360 beam spacing with this many hits on the drone
    hidden_size: int = 32
    epochs: int = 60
    batch_size: int = 128
    learning_rate: float = 3e-3
    weight_decay: float = 1e-3
    # the loss weighs every training flight of a type alike (`classify.frame_weights`); False: every frame
    weight_flights: bool = True
    seed: int = 0
    track: SmootherParams = field(default_factory=SmootherParams)  # the track the features follow


@dataclass(frozen=True)
class AssociationParams:
    """The learned association (`pipeline.learning.association`): a score per candidate that the
    smoother and the causal tracker take as weights."""

    within_m: float = 1.0  # a candidate this close to the truth (the prism) is the drone
    width: int = 32
    heads: int = 4
    layers: int = 1
    dropout: float = 0.1
    frames_per_batch: int = 64
    # candidates scored below min_probability are dropped, the rest weighted (variance / probability);
    # with validation flights, train picks it from the grid: the lowest RMSE of the weighted causal tracker there
    min_probability: float = 0.05
    min_probability_grid: list[float] = field(default_factory=lambda: [0.05, 0.1, 0.2, 0.3, 0.5, 0.7])


@dataclass(frozen=True)
class DepthCorrectionParams:
    """The learned depth / bias correction of the LiDAR candidates (`pipeline.learning.depth_correction`):
    an offset per kept cluster and Avia median that the multi-target tracker's candidates take."""

    within_m: float = 1.0  # a training candidate this close to the truth (the prism) holds the drone
    geometry_radius_m: float = 1.0  # the frame's points of the candidate's sensor this close to it are its shape
    hidden_size: int = 8  # of 8 / 16 / 32, the lowest validation median (the val flights hold 65 such candidates)
    max_offset_m: float = 1.0  # no correction is longer (the targets' own bound; clutter is extrapolation)


@dataclass(frozen=True)
class Variant:
    """One trained model: its name (a key of `train.variants`), shape and training values;
    `temporal` set: a sequence model whose per-frame encoders take their shape from `model`;
    `classifier` set: the drone-type classifier; `association` set: the learned association;
    `depth_correction` set: the learned correction of the LiDAR candidates."""

    name: str
    model: FusionConfig = field(default_factory=FusionConfig)
    train: TrainParams = field(default_factory=TrainParams)
    temporal: TemporalConfig | None = None
    classifier: ClassifierParams | None = None
    association: AssociationParams | None = None
    depth_correction: DepthCorrectionParams | None = None


def train_variant(section_values: dict[str, Any], name: str) -> Variant:
    """`train:` of params.yaml: shared values, with `variants.<name>` (trained by `dvc repro`) or
    `on_request.<name>` (trained only when asked for: `mmaud-pipe train --variant <name>`)
    overriding them. Every key is a field of FusionConfig or TrainParams."""
    values = dict(section_values or {})
    variants: dict[str, Any] = {}
    for key in ("variants", "on_request"):
        given = values.pop(key, None) or {}
        if not isinstance(given, dict):
            raise ConfigError(f"params train.{key}: expected a mapping, got {given!r}")
        twice = sorted(given.keys() & variants.keys())
        if twice:
            raise ConfigError(f"params train.on_request.{twice[0]}: also under train.variants; name it in one of them")
        variants.update(given)
    if name not in variants:
        raise ConfigError(f"params train.variants: no variant {name!r} (variants and on_request: "
                          f"{', '.join(sorted(variants))})")
    model_keys, train_keys = mapping.field_names(FusionConfig), mapping.field_names(TrainParams)
    known = (*model_keys, *train_keys, "temporal", "classifier", "association", "depth_correction")
    merged: dict[str, tuple[Any, str]] = {}
    for where, given in (("params train", values), (f"params train.variants.{name}", variants[name] or {})):
        if not isinstance(given, dict):
            raise ConfigError(f"{where}: expected a mapping, got {given!r}")
        for key, value in given.items():
            if key not in known:
                raise ConfigError(f"{where}.{key}: unknown key; known keys: {', '.join(known)}")
            merged[key] = (value, f"{where}.{key}")
    model = mapping.with_changes(FusionConfig(), "params train", ConfigError,
                               **{k: v for k, (v, _) in merged.items() if k in model_keys})
    train = mapping.with_changes(TrainParams(), "params train", ConfigError,
                               **{k: v for k, (v, _) in merged.items() if k in train_keys})
    nested: dict[str, Any] = {}
    for key, cls in (("temporal", TemporalConfig), ("classifier", ClassifierParams),
                     ("association", AssociationParams), ("depth_correction", DepthCorrectionParams)):
        if key in merged:
            value, where = merged[key]
            nested[key] = mapping.build(cls, value, where, ConfigError)
    return Variant(name, model, train, **nested)


# --- score ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KalmanParams:
    """The LiDAR-only baseline tracker (`pipeline.tracking.baseline`)."""

    accel_noise_mps2: float = 2.0  # white-acceleration process noise
    cluster_noise_m: float = 0.3  # std of a kept Mid-360 cluster centroid
    avia_noise_m: float = 0.5  # std of the Avia points' median (the fallback)
    gate_chi2: float = 11.34  # Mahalanobis gate on the innovation (chi-square, 3 dof, 99 %)
    init_velocity_std_mps: float = 3.0
    confirm_hits: int = 3  # M of the last N frames associated confirms a track
    confirm_frames: int = 5
    max_coast_s: float = 2.0  # no update for this long: drop and re-seed
    nis_window: int = 10  # mean normalised innovation over the last updates ...
    nis_max: float = 3.0  # ... above this (1 is nominal): drop and re-seed
    avia_only_max_s: float = 1.0  # fed only by Avia points this long while a kept cluster is outside the gate


@dataclass(frozen=True)
class BootstrapParams:
    """Circular block bootstrap of every RMSE (blocks resampled within flights)."""

    block_s: float = 2.0
    replicates: int = 1000
    seed: int = 0


@dataclass(frozen=True)
class ScoreParams:
    main: str = "fusion_paper"  # the variant of the paper's Table 2
    loss_ablation: str = "fusion_rmse"  # the variant trained with the RMSE loss (Table 3)
    # variants compared in the report's ablation table (attention form, modalities)
    ablations: list[str] = field(default_factory=lambda: ["fusion_paper", "fusion_token", "lidar_only", "radar_only"])
    split: str = "test"
    outlier_jump_m: float = 2.0
    smoothing_window: int = 5
    track_loss_m: float = 2.0  # a frame with a larger error counts as track loss
    # GOSPA's cut-off c (order 2, alpha 2: pipeline.evaluation.metrics); an error beyond it is a
    # frame on a wrong object (a missed target and a false one)
    gospa_cutoff_m: float = 2.0
    # whole flights (synthetic recordings, against the world's exact truth): a track has locked
    # on once its error stays below lock_m for lock_hold_s; the first first_s of a flight apart
    lock_m: float = 1.0
    lock_hold_s: float = 2.0
    first_s: float = 2.0
    kalman: KalmanParams = field(default_factory=KalmanParams)
    smoother: SmootherParams = field(default_factory=SmootherParams)  # the offline smoother's (`<estimator>:smoother`)
    tracker: SmootherParams = field(default_factory=SmootherParams)  # the causal tracker's (`<estimator>:tracker`)
    multi_target: MultiTargetParams = field(default_factory=MultiTargetParams)  # several tracks at once
    bootstrap: BootstrapParams = field(default_factory=BootstrapParams)
    # the flights (names or globs) the drone-type classifier is scored on; null: its own test
    # flights. ['*'] on shards of recordings it never saw, e.g. another seed of the world
    classifier_flights: list[str] | None = None
    # named pools of test flights (names or globs), every method scored on each alone beside the
    # whole pool (score.json `pools`), e.g. the paper's conditions: the flights like the paper's test
    pools: dict[str, list[str]] = field(default_factory=dict)


@dataclass(frozen=True)
class TuneParams:
    """`tune`: the settings of score's estimators chosen by code on these splits' flights (never
    the test split), over this grid (`pipeline.evaluation.tuning`)."""

    splits: list[str] = field(default_factory=lambda: ["train", "val"])  # the estimators learn nothing from train
    passes: int = 2  # rounds of the coordinate search
    grid: dict[str, list[float]] = field(default_factory=lambda: {
        "smoother.process_noise": [2.0, 4.0, 8.0, 16.0], "tracker.process_noise": [2.0, 4.0, 8.0, 16.0],
        "tracker.restart_after_s": [1.0, 2.0, 4.0], "tracker.gate_chi2": [7.81, 11.34, 16.27],
        "kalman.accel_noise_mps2": [0.5, 1.0, 2.0, 4.0], "kalman.max_coast_s": [1.0, 2.0, 4.0],
        "multi_target.min_drone_score": [0.15, 0.3, 0.45, 0.6], "multi_target.avia_probability": [0.0, 0.5, 1.0]})

    def __post_init__(self) -> None:
        if "test" in self.splits:
            raise ConfigError("tune.splits: never the test split (its flights touch nothing but the final score)")
        if self.passes < 1:
            raise ConfigError("tune.passes must be at least 1")


@dataclass(frozen=True)
class PredictParams:
    """`predict`: which estimator and classifier to run on new recordings (the estimators
    themselves are defined by the `score` section)."""

    method: str = "multi_target:smoother"  # a method name of metrics/score.json
    classifier: str | None = "drone_type"  # a classifier variant; None: no type prediction
    split: str | None = None  # None: every sequence of the shards


# --- loading ----------------------------------------------------------------------------------

SECTIONS: dict[str, type] = {"synth": SynthParams, "extract": ExtractParams, "cluster": ClusterParams,
                             "score": ScoreParams, "predict": PredictParams, "tune": TuneParams}
# (section, old key) -> new key: an old params file gets the rename named, not "unknown key"
RENAMED_KEYS: dict[tuple[str, str], str] = {("cluster", "tracks"): "tracklets"}


def section(name: str, values: Any, **overrides: Any) -> Any:
    """The dataclass of params section `name`; `overrides` (command-line options) replace
    keys of the mapping before the checks, so they are checked the same way."""
    if values is not None and not isinstance(values, dict):
        raise ConfigError(f"params {name}: expected a mapping, got {values!r}")
    merged = {**(values or {}), **{k: v for k, v in overrides.items() if v is not None}}
    for (section_name, old), new in RENAMED_KEYS.items():
        if section_name == name and old in merged:
            raise ConfigError(f"params {name}.{old} is now {name}.{new} (the same keys): rename it in the params file")
    return mapping.build(SECTIONS[name], merged, f"params {name}", ConfigError)


# Where and how widely work runs: never part of an output.
RUNTIME_ONLY: tuple[str, ...] = ("workers", "sequences_in_flight", "executor", "ray_address")


def fingerprint(params: Any, ignore: tuple[str, ...] = (*RUNTIME_ONLY, "on_damaged_bag")) -> str:
    """16 hex digits over every value that can change an output (`RUNTIME_ONLY` never does;
    `extract.on_damaged_bag` does not for an intact bag, and salvaged sequences say so)."""
    content = {k: v for k, v in mapping.plain(params).items() if k not in ignore}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]
