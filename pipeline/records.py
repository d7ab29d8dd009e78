"""Typed records: what each stage reports, and the JSON artefacts it writes.

A record is a frozen dataclass; `to_json` gives the file's exact text (sorted keys, so the
same content gives the same bytes) and `from_json` reads it back with the same checks as
params (an unexpected key or a wrong type is a `FormatError` naming the file and key).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, TypeVar

from pipeline import mapping
from pipeline.errors import FormatError

R = TypeVar("R", bound="Record")


class Record:
    def to_json(self) -> str:
        return json.dumps(mapping.plain(self), indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_json(cls: type[R], text: str, where: str) -> R:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise FormatError(f"{where}: not valid JSON ({err})") from err
        return mapping.build(cls, data, where, FormatError)


# --- synth ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlightRecord(Record):
    name: str
    drone: str
    class_id: int
    split: str
    duration_s: float
    seed: int
    flight_index: int
    files: dict[str, str]  # relative path -> sha256
    truth_sha256: str  # its world truth (`<truth_dir>/<name>.parquet`)


@dataclass(frozen=True)
class SynthManifest(Record):
    generator: str
    preset: str
    seed: int
    format: str
    compression: str
    topics: dict[str, str]
    types: dict[str, str]
    class_ids: dict[str, int]
    flights: list[FlightRecord]

    @property
    def files(self) -> dict[str, str]:
        return {name: digest for f in self.flights for name, digest in f.files.items()}

    def lines(self) -> list[str]:
        return [f"{f.name}: {f.drone} (class {f.class_id}, {f.split}), {len(f.files)} files" for f in self.flights]


# --- extract ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class StreamStats(Record):
    frames: int
    out_of_order: int  # messages whose stamp is earlier than the one before them
    duplicate_stamps: int  # repeats of an earlier stamp (the first is kept)


@dataclass
class DecodeCounts(Record):
    """What one decode job saw, per modality (summed over the jobs of a sequence)."""

    messages: dict[str, int] = field(default_factory=dict)
    rows_total: dict[str, int] = field(default_factory=dict)
    rows_zero: dict[str, int] = field(default_factory=dict)  # Livox's (0, 0, 0) "no return" rows
    rows_nonfinite: dict[str, int] = field(default_factory=dict)
    bad_messages: dict[str, int] = field(default_factory=dict)  # skipped (on_bad_message: skip)
    stamp_from_bag_time: dict[str, int] = field(default_factory=dict)  # header.stamp was unset

    def add(self, name: str, modality: str, n: int = 1) -> None:
        counter: dict[str, int] = getattr(self, name)
        counter[modality] = counter.get(modality, 0) + n

    def merge(self, other: DecodeCounts) -> None:
        for name in mapping.field_names(DecodeCounts):
            for modality, n in getattr(other, name).items():
                self.add(name, modality, n)


@dataclass(frozen=True)
class InputFile(Record):
    name: str
    size_bytes: int


@dataclass(frozen=True)
class AlignmentStats(Record):
    """How the other modalities matched the reference frames of one sequence."""

    rows: int
    streams: dict[str, StreamStats]
    matched_rows: dict[str, int]
    unmatched_rows: dict[str, int]
    offset_abs_ms: dict[str, dict[str, float]]  # modality -> p50 / p90 / p99 / p100


@dataclass(frozen=True)
class TruthStats(Record):
    """Ground truth at the reference stamps (extract.gt_mode)."""

    mode: str
    rows: int  # rows with a truth position
    interpolated_rows: int  # of them, strictly between two samples
    velocity_rows: int  # rows with a truth velocity


@dataclass(frozen=True)
class TopicSalvage(Record):
    """One topic of a damaged bag: what salvage mode recovered (bag time, int64 ns)."""

    topic: str
    type: str
    messages: int
    start_ns: int  # first and last recovered message; nothing after end_ns survived
    end_ns: int


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


@dataclass(frozen=True)
class TopicGap(Record):
    """One topic around a lost byte range: its messages there, if any, were lost (bag time, ns)."""

    topic: str
    last_before_ns: int | None  # the last message kept before the range (None: none before it)
    first_after_ns: int | None  # the first kept after it (None: none after it)


@dataclass(frozen=True)
class LostRange(Record):
    """Damaged bytes salvage skipped to the next intact chunk (`--salvage`); in a sqlite3
    database, the row ids probed past to the next readable row (bytes unknown: 0, 0)."""

    file: str
    byte_start: int  # the damaged record
    byte_end: int  # the next intact chunk
    chunks: int | None  # chunks the bag's own index places there (None: no index was read)
    reason: str
    topics: list[TopicGap] = field(default_factory=list)
    rowid_start: int | None = None  # sqlite3: the first unreadable row id
    rowid_end: int | None = None  # sqlite3: the next readable one (or one past the last id)


@dataclass(frozen=True)
class SalvageReport(Record):
    """What salvage mode kept of one damaged bag, and what was lost (`--salvage`)."""

    path: str
    format: str
    damage: str  # the damaged records (where, what), or why strict reading failed
    bytes_total: int  # the file(s) as found
    bytes_read: int  # up to the end of the last intact record; the rest is lost
    chunks_read: int  # intact chunks decoded
    chunks_declared: int  # chunks the bag's header / summary declares (0: not recorded, e.g. never closed)
    complete: bool  # every message record was intact: only an index or summary was lost
    topics: list[TopicSalvage]
    lost: list[LostRange] = field(default_factory=list)  # damaged ranges inside the bag, skipped over

    @property
    def messages(self) -> int:
        return sum(t.messages for t in self.topics)

    def line(self) -> str:
        name = self.path.rsplit("/", 1)[-1]
        if self.format == "rosbag2-sqlite3":
            return self._rows_line(name)
        chunks = f"{self.chunks_read} of {self.chunks_declared}" if self.chunks_declared else f"{self.chunks_read}"
        kept = (f"salvaged {self.messages} messages from {chunks} intact chunks, {self.bytes_read:,} of "
                f"{self.bytes_total:,} bytes")
        if self.complete:
            return f"{name}: {kept}; every message record is intact ({self.damage})"
        if self.lost:
            skipped = sum(r.byte_end - r.byte_start for r in self.lost)
            ranges = ", ".join(f"{r.byte_start:,}-{r.byte_end:,}" + ("" if r.chunks is None else
                                                                      f" ({_count(r.chunks, 'chunk')})")
                               for r in self.lost)
            return (f"{name}: {kept}; skipped {_count(len(self.lost), 'damaged range')} ({skipped:,} bytes: "
                    f"{ranges}) and read on from the next intact chunk: {self.damage}")
        first = min((t.start_ns for t in self.topics), default=0)
        last = max((t.end_ns for t in self.topics), default=0)
        return (f"{name}: {kept}; lost {self.bytes_total - self.bytes_read:,} bytes and everything recorded after "
                f"bag time {last / 1e9:.3f} s ({(last - first) / 1e9:.1f} s in): {self.damage}")


    def _rows_line(self, name: str) -> str:
        kept = f"salvaged {self.messages} messages, {self.chunks_read} of {self.chunks_declared or '?'} rows recovered"
        if self.complete:
            return f"{name}: {kept}; every row is readable ({self.damage})"
        if not self.lost:
            return f"{name}: {kept}; every row recovered: {self.damage}"
        ids = ", ".join(f"{r.rowid_start}-{(r.rowid_end or 1) - 1}" for r in self.lost)
        return f"{name}: {kept}; skipped row ids {ids}: {self.damage}"


@dataclass(frozen=True)
class SequenceSummary(Record):
    """`<sequence>.summary.json`, beside the extracted file."""

    sequence: str
    drone: str | None
    class_id: int
    sources: list[str]
    alignment: AlignmentStats  # rows, streams, matched / unmatched rows, |offset| percentiles
    decoded: DecodeCounts  # messages, rows, dropped zero / non-finite rows, skipped messages per modality
    truth: TruthStats
    inputs: list[InputFile]  # names and sizes: a rerun skips the sequence when they are unchanged
    params: str  # fingerprint of the extract params
    salvaged: list[SalvageReport] = field(default_factory=list)  # damaged bags read in salvage mode


@dataclass(frozen=True)
class SequenceBrief(Record):
    rows: int
    matched_rows: dict[str, int]
    offset_abs_ms: dict[str, dict[str, float]]
    streams: dict[str, StreamStats]
    bad_messages_skipped: dict[str, int]


@dataclass(frozen=True)
class ExtractRunSummary(Record):
    """`extract_summary.json`, written last: `cluster` reads only the sequences it lists."""

    sequences: list[str]
    rows: int
    per_sequence: dict[str, SequenceBrief]


@dataclass(frozen=True)
class ExtractSummary:
    run: ExtractRunSummary
    skipped_already_done: list[str]
    salvaged: dict[str, list[SalvageReport]] = field(default_factory=dict)  # sequence -> its damaged bags
    # CPU seconds of this run: the driver's own (planning, scheduling, summaries) and its tasks'
    # (decoding, aligning, writing); not in extract_summary.json, whose bytes must not vary.
    driver_cpu_s: float = 0.0
    task_cpu_s: float = 0.0

    @property
    def driver_share(self) -> float:
        total = self.driver_cpu_s + self.task_cpu_s
        return self.driver_cpu_s / total if total else 0.0

    def costs(self) -> dict[str, float]:
        return {"driver_cpu_s": round(self.driver_cpu_s, 3), "task_cpu_s": round(self.task_cpu_s, 3),
                "driver_share": round(self.driver_share, 4)}

    def lines(self) -> list[str]:
        out = []
        for name in self.run.sequences:
            s = self.run.per_sequence[name]
            note = " (already done)" if name in self.skipped_already_done else ""
            out.append(f"{name}: {s.rows} rows, matched {s.matched_rows}{note}")
            out += [f"  {report.line()}" for report in self.salvaged.get(name, [])]
        out.append(f"CPU: driver {self.driver_cpu_s:.2f} s, tasks {self.task_cpu_s:.2f} s "
                   f"(driver {100 * self.driver_share:.1f} %)")
        return out


# --- cluster ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class FilterMetrics(Record):
    tracks: int  # labelled tracklets; with cluster.causal, labelled tracklet frames (each decided as it arrives)
    positives: int
    tp: int
    fp: int
    fn: int
    precision: float
    recall: float
    f1: float


@dataclass
class Overflow(Record):
    lidar: int = 0  # frames whose LiDAR cloud exceeded lidar_pad
    radar: int = 0
    clusters: int = 0  # frames with more kept clusters than MAX_CLUSTERS
    radar_range_gated: int = 0  # radar points beyond radar_max_range_m


@dataclass(frozen=True)
class SequenceClusterStats(Record):
    frames: int
    points_raw: int
    points_foreground: int
    static_voxels: int  # of the map the last frame is cleaned with (cluster.causal: the past windows')
    clusters: int
    clusters_per_frame: float
    frames_with_gt: int
    frames_drone_cluster_found: int
    tracks: int  # tracklets (the metrics keep their first name)
    tracks_drone: int
    tracks_unlabelled: int


@dataclass(frozen=True)
class SplitSequenceStats(SequenceClusterStats):
    split: str = ""
    frames_drone_cluster_kept: int = 0  # of frames_drone_cluster_found, those the LSTM filter kept


@dataclass(frozen=True)
class ShardEntry(Record):
    path: str
    rows: int
    sha256: str
    sequence: str
    split: str


@dataclass(frozen=True)
class SchemaField(Record):
    name: str
    type: str


@dataclass(frozen=True)
class FilterRecord(Record):
    files: dict[str, str]
    metrics: dict[str, FilterMetrics]
    trained: bool = True  # False: a trained filter was given (`cluster --filter`) and applied


@dataclass(frozen=True)
class ShardManifest(Record):
    """`data/shards/manifest.json`: written last, so its presence means the shards are whole."""

    format: str
    format_version: int
    schema: list[SchemaField]
    lidar_pad: int
    radar_pad: int
    max_clusters: int
    params: dict[str, Any]  # the cluster params (workers, executor, ray_address: null, they never change an output)
    params_hash: str
    inputs: dict[str, str]  # extracted file name -> sha256
    splits: dict[str, str]  # sequence -> split
    shards: list[ShardEntry]
    overflow: Overflow
    filter: FilterRecord


@dataclass(frozen=True)
class ClusterSummary(Record):
    """`metrics/cluster.json`."""

    filter: dict[str, FilterMetrics]
    overflow: Overflow
    sequences: dict[str, SplitSequenceStats]
    shards: int
    samples: int

    def lines(self) -> list[str]:
        test = self.filter.get("test")
        quality = (f"precision {test.precision}, recall {test.recall}, F1 {test.f1}" if test else "no test tracklets")
        return [f"{self.samples} samples in {self.shards} shards; filter on test: {quality}; "
                f"overflow {mapping.plain(self.overflow)}"]


# --- train ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpochRecord(Record):
    epoch: int
    train_loss: float
    val_rmse_m: float
    val_median_m: float | None = None  # where the variant selects by it (train.selection: median)
    val_loss: float | None = None  # the learned association selects by its validation cross-entropy


@dataclass(frozen=True)
class ClassifierCalibration(Record):
    """The drone-type classifier on its training flights, each held out (scored by a model trained
    without it): the temperatures fitted there and the calibration that remains."""

    flights: int  # training flights that could be held out
    frame_temperature: float
    flight_temperature: float
    frame_ece: float  # expected calibration error of the frames' confidence (10 bins), tempered
    frame_ece_untempered: float  # ... with temperature 1
    flight_ece: float  # of the flights' confidence, both temperatures applied
    flight_ece_untempered: float  # ... with neither
    flight_accuracy: float  # held-out flight accuracy (the novelty check aside)
    novelty_flights: int  # held-out flights whose novelty could be measured (two more of their type)
    novelty_threshold: float | None  # the largest of those distances: beyond it a flight is unknown (None: never)
    rig_flights: int = 0  # training flights whose Mid-360 beam spacing could be measured (pipeline.learning.rig)
    rig_spacing_rad: float | None = None  # their median spacing
    rig_between_sd: float | None = None  # their log spacing's spread beyond each flight's own error (None: no check)


@dataclass(frozen=True)
class ModelRecord(Record):
    """`data/models/<variant>/config.json`: what built the weights beside it."""

    variant: str
    model: dict[str, Any]
    train: dict[str, Any]
    shard_manifest_sha256: str
    best_epoch: int  # the epoch whose weights these are (lowest validation RMSE)
    temporal: dict[str, Any] | None = None  # a sequence model's config (TemporalConfig)
    classifier: dict[str, Any] | None = None  # the drone-type classifier's config (ClassifierParams)
    association: dict[str, Any] | None = None  # the learned association's config (AssociationParams)
    depth_correction: dict[str, Any] | None = None  # the LiDAR candidates' correction (DepthCorrectionParams)
    class_ids: dict[str, int] | None = None  # classifier: drone type -> the class id the recordings use
    calibration: ClassifierCalibration | None = None  # classifier: its held-out calibration
    prior_m: list[float] | None = None  # the training flights' mean position (a temporal model starts there)
    world_size: int = 1  # training processes: each step's effective batch is world_size x train.batch_size


@dataclass(frozen=True)
class TrainSummary(Record):
    variant: str
    samples: int
    validation_samples: int
    best_epoch: int
    final: EpochRecord | None
    files: dict[str, str]
    world_size: int = 1  # training processes (data parallel)

    def lines(self) -> list[str]:
        final = mapping.plain(self.final) if self.final else {}
        processes = f" in {self.world_size} processes" if self.world_size > 1 else ""
        return [f"{self.variant}: {self.samples} training samples{processes}, {self.validation_samples} validation "
                f"samples; kept epoch {self.best_epoch}; last epoch {final}"]


# --- score ------------------------------------------------------------------------------------


class MethodKind(StrEnum):
    sanity = "sanity"  # a simple predictor every method must beat
    baseline = "baseline"  # a classical estimator (no learning)
    learned = "learned"
    # a diagnostic that reads the truth (the oracle association): shown in the tables, never best,
    # never a sanity row or a baseline, never judged or judged against
    oracle = "oracle"


class Causality(StrEnum):
    """How much of the future a method sees: score.json, score.md and the page print the values,
    the members are named as them (the report's column is "causal": yes, estimator, no)."""

    yes = "yes"  # neither the method nor its inputs use a future frame: it could run live
    estimator = "estimator"  # the estimator uses no future frame, but its inputs (the shards) look ahead
    no = "no"  # the method itself uses future frames


@dataclass(frozen=True)
class TrajectoryFigures(Record):
    """One method's figures over one flight or pooled over the test flights."""

    position_rmse_m: float
    position_rmse_ci95_lo_m: float  # 95 % circular block bootstrap interval
    position_rmse_ci95_hi_m: float
    velocity_rmse_mps: float
    velocity_rmse_ci95_lo_mps: float
    velocity_rmse_ci95_hi_mps: float
    position_median_m: float
    position_p90_m: float
    position_p95_m: float
    track_loss_share: float  # frames with a position error above score.track_loss_m
    pose_mse_m2: float  # the UG2+ challenge's ranking metric
    # GOSPA of order 2, alpha 2, cut-off score.gospa_cutoff_m (`ScoreSummary.gospa`): one estimate and
    # one truth a frame, so sqrt(mean(min(error, cut-off)^2)), with the RMSE's interval
    gospa_m: float
    gospa_ci95_lo_m: float
    gospa_ci95_hi_m: float
    wrong_object_s: float  # seconds whose position error exceeds the cut-off: on a wrong object, or none
    wrong_object_share: float  # of scored_s
    scored_s: float  # the time the scored frames stand for (each frame its flight's frame period)
    frames: int  # frames with truth (position)
    velocity_frames: int  # frames with a truth velocity
    # Whole flights, against the world's exact truth at every frame (synthetic recordings; null
    # on real ones, which have no such truth): acquisition, gaps and ends included.
    position_rmse_all_frames_m: float | None = None
    position_rmse_all_frames_ci95_lo_m: float | None = None
    position_rmse_all_frames_ci95_hi_m: float | None = None
    position_rmse_first_s_m: float | None = None  # over each flight's first score.first_s seconds
    time_to_lock_s: float | None = None  # error below score.lock_m for score.lock_hold_s; pooled: mean of the locked
    flights_not_locked: int | None = None  # flights whose error never stays below score.lock_m that long
    all_frames: int | None = None  # frames scored against the world's truth


@dataclass(frozen=True, kw_only=True)
class MethodResult(TrajectoryFigures):
    """`metrics/score.json` methods.<name>: pooled figures and what the method is."""

    kind: MethodKind
    causal: bool  # could run live: neither it nor its inputs use a future frame
    estimator_causal: bool  # the estimator uses no future frame of the shards (which may look ahead)
    velocity_source: str  # state, central_difference, backward_difference or zero
    description: str
    anchor: str | None = None  # a per-frame network's own anchor (a sanity row), judged against it

    @property
    def causality(self) -> Causality:
        return Causality.yes if self.causal else Causality.estimator if self.estimator_causal else Causality.no

    def in_family(self, family: Causality) -> bool:
        """yes: could run live; estimator: uses no future frame of the shards (the `yes` methods
        included); no: uses future frames."""
        if family == Causality.yes:
            return self.causal
        return self.estimator_causal if family == Causality.estimator else not self.estimator_causal


@dataclass(frozen=True)
class Coverage(Record):
    samples: int
    with_ground_truth: int
    with_truth_velocity: int
    with_lidar_points: int
    with_radar_points: int
    with_no_points: int


@dataclass(frozen=True)
class FamilyVerdict(Record):
    """Which methods beat the best sanity row: their 95 % interval wholly below its interval."""

    best_sanity_position: str
    best_sanity_velocity: str
    beat_sanity_position: list[str]
    beat_sanity_velocity: list[str]
    not_beating_sanity_position: list[str]  # learned and baseline methods that do not
    not_beating_sanity_velocity: list[str]


@dataclass(frozen=True)
class AnchorVerdict(Record):
    """A per-frame network against its own anchor without the network, in the same form."""

    anchor: str
    beats_position: bool  # the network's position interval lies wholly below the anchor's
    lower_median: bool  # its median error is lower (nominally: medians carry no interval here)


@dataclass(frozen=True)
class Verdict(FamilyVerdict):
    """The best sanity row overall and what beats it; the same per causal label, each against the
    sanity rows that look no further ahead ("yes", "estimator", "no"); each network against its anchor."""

    by_causality: dict[str, FamilyVerdict] = field(default_factory=dict)
    against_anchor: dict[str, AnchorVerdict] = field(default_factory=dict)


@dataclass(frozen=True)
class ClassificationScores(Record):
    """Drone-type classification on held-out flights of every type (`score`, key `classification`)."""

    classes: list[str]
    train_flights: list[str]
    test_flights: dict[str, str]  # flight -> its drone type (from the recording's name)
    predicted: dict[str, str]  # flight -> the predicted type, or "unknown" (novel: no type claimed)
    confidence: dict[str, float]  # the most likely type's tempered share (also for an unknown flight)
    novelty: dict[str, float]  # distance to the nearest type's training flights
    frames_lidar_saw: dict[str, int]  # frames with a LiDAR point within 1.5 m of the truth (a diagnostic)
    beam_spacing_ratio: dict[str, float | None]  # Mid-360 beam spacing over the training rig's
    other_rig: list[str]  # flights unknown because that ratio lies outside the training flights'
    flight_accuracy: float  # an unknown flight counts as wrong
    flight_accuracy_ci95: list[float]  # Wilson interval over the flights
    majority_flight_share: float  # the test flights' most common type's share
    unknown_flights: int
    committed_accuracy: float | None  # over the flights given a type
    flight_ece: float  # expected calibration error of the flights' confidence (10 bins)
    flights_lidar_saw: int  # test flights with at least one such frame
    accuracy_where_lidar_saw: float | None
    accuracy_where_lidar_saw_ci95: list[float] | None
    heldout_calibration: ClassifierCalibration | None  # on the training flights, each held out
    named_as_training: int  # scored flights whose name a training flight's pattern matches (see the report)
    frame_accuracy: float
    frame_accuracy_ci95: list[float]  # bootstrap over whole flights
    frames: int
    chance_accuracy: float  # 1 / number of classes
    majority_frame_share: float  # the frames of the test flights' most common type
    confusion_flights: list[list[int]]  # rows: true class, columns: predicted, the last one unknown
    confusion_frames: list[list[int]]


@dataclass(frozen=True)
class PoolScores(Record):
    """Every method scored on a named pool of the test flights alone (params score.pools), beside
    the whole pool: e.g. the paper's conditions, its rooftop M300 flights."""

    globs: list[str]  # as params names the pool
    flights: list[str]  # the test flights they match
    methods: dict[str, TrajectoryFigures]  # pooled over those flights, with their own intervals


@dataclass(frozen=True)
class GospaSettings(Record):
    """The GOSPA metric's settings (`metrics/score.json` key `gospa`)."""

    cutoff_m: float  # c: an error beyond it counts as a missed target plus a false one
    order: int  # p
    alpha: int


@dataclass(frozen=True)
class ScoreSummary(Record):
    """`metrics/score.json` (the evaluation contract; keep it stable)."""

    split: str
    main: str
    test_sequences: list[str]
    seeds: dict[str, int]  # the world's seed and each trained variant's training seed
    bootstrap: dict[str, float]
    gospa: GospaSettings
    coverage: Coverage
    methods: dict[str, MethodResult]
    per_sequence: dict[str, dict[str, TrajectoryFigures]]  # method -> sequence -> figures
    pools: dict[str, PoolScores]  # params score.pools: each method on those test flights alone
    verdict: Verdict
    variants: dict[str, VariantInfo]
    classification: ClassificationScores | None = None


@dataclass(frozen=True)
class VariantInfo(Record):
    model: dict[str, Any]
    loss: str
    epochs_trained: int
    best_epoch: int  # the epoch whose weights were kept (lowest validation RMSE)


# --- tune -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TuneCandidate(Record):
    parameter: str  # <section>.<field> of score's params
    value: float
    round: int  # of the coordinate search
    position_rmse_m: float  # its method's pooled RMSE on the tuning flights (recorded truth)


@dataclass(frozen=True)
class TuneRecord(Record):
    """`data/tuned/score.json`: what `tune` chose for score's estimators, and every candidate's
    validation figure. `score` and `predict` apply `chosen` over params.yaml's score section."""

    chosen: dict[str, float]
    candidates: list[TuneCandidate]
    flights: list[str]  # the flights it was chosen on
    splits: list[str]

    def lines(self) -> list[str]:
        return [f"tuned on {len(self.flights)} flights ({', '.join(self.splits)}): "
                + ", ".join(f"{k} = {v:g}" for k, v in self.chosen.items())]


# --- predict ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PredictedFlight(Record):
    frames: int
    drone_type: str | None
    confidence: float | None


@dataclass(frozen=True)
class PredictSummary(Record):
    method: str
    classifier: str | None
    flights: dict[str, PredictedFlight]

    def lines(self) -> list[str]:
        return [f"{name}: {f.frames} frames by {self.method}"
                + (f", {f.drone_type} ({f.confidence:.2f})" if f.drone_type else "")
                for name, f in self.flights.items()]


@dataclass(frozen=True)
class ViewSummary(Record):
    sequence: str
    frames: int
    messages: dict[str, int]  # per topic

    def lines(self) -> list[str]:
        return [f"{self.sequence}: {self.frames} frames, {sum(self.messages.values())} messages on "
                f"{len(self.messages)} topics"]


@dataclass(frozen=True)
class PageSummary(Record):
    path: str
    flights: int
    methods_plotted: list[str]
    size_bytes: int

    def lines(self) -> list[str]:
        return [f"{self.path}: {self.flights} flights, plotted {', '.join(self.methods_plotted)} "
                f"({self.size_bytes / 1e6:.1f} MB, self-contained)"]


# --- info -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TopicReport(Record):
    topic: str
    type: str
    count: int
    rate_hz: float
    modality: str  # what extract would map it to, "-" for none


@dataclass(frozen=True)
class BagReport(Record):
    path: str
    format: str
    compression: str
    start_ns: int
    end_ns: int
    duration_s: float
    messages: int
    topics: list[TopicReport]
    salvage: SalvageReport | None = None  # `info --salvage`: what the scan found intact
