"""The classical builders of methods (docs/EVALUATION.md): how estimates become whole tracks.

Every estimator becomes one or more methods (`methods.MethodName`: estimator and form), each a
whole track (a position and a velocity for every frame) labelled with its kind (sanity,
baseline, learned) and whether it is causal:
- per-frame estimators (a network, its anchor without the network) in a causal form (frames
  without evidence hold the last estimate) and offline forms (gaps interpolated, then the
  paper's post-processing: none, smoothing, outlier fix, both);
- the sanity predictors: the training flights' mean position (velocity 0), hold-last of the
  nearest kept cluster, hold-last of the radar median, and the network's anchor alone;
- the LiDAR-only Kalman baseline as a tracker (the causal filter with track management) and
  offline (the RTS smoother over each track, and the paper's post-processing on the tracker's);
- the robust smoother and causal tracker over the frames' candidates, with a network's
  estimate as one more candidate when given.
`classical_methods` builds those that need no trained model: `score` (through `builders`) and
`tune` both call it, so a tuned setting is chosen on the very method that is scored.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pipeline.config import Modalities, ScoreParams
from pipeline.dataset import SampleBatch
from pipeline.evaluation.methods import (
    ANCHORS,
    POST_PROCESSING,
    Estimator,
    Form,
    Method,
    MethodName,
    PerFrame,
    VariantName,
    VelocitySource,
)
from pipeline.learning.model import has_evidence, masked_median, reference_point
from pipeline.records import MethodKind
from pipeline.tracking.baseline import track
from pipeline.tracking.detections import Detections
from pipeline.tracking.evidence import candidate_evidence, candidate_track, kept_clusters, network_evidence
from pipeline.tracking.multi_target import track_drone
from pipeline.tracking.postprocess import fill_gaps, fix_outliers, hold_gaps, moving_average, track_velocity


def post_process(positions: np.ndarray, post: Form, params: ScoreParams) -> np.ndarray:
    """One of the paper's offline post-processing options (`POST_PROCESSING`) on a gap-free track."""
    if post in (Form.outlier_fix, Form.outlier_fix_and_smoothing):
        positions, _ = fix_outliers(positions, params.outlier_jump_m)
    if post in (Form.smoothing, Form.outlier_fix_and_smoothing):
        positions = moving_average(positions, params.smoothing_window)
    return positions


def _per_sequence(batch: SampleBatch, sequences: dict[str, np.ndarray],
                  fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Apply `fn(idx) -> (positions, velocities)` to each sequence; assemble in batch order."""
    pos, vel = np.zeros((len(batch), 3)), np.zeros((len(batch), 3))
    for idx in sequences.values():
        pos[idx], vel[idx] = fn(idx)
    return pos, vel


def per_frame_forms(est: PerFrame, batch: SampleBatch, sequences: dict[str, np.ndarray], prior_m: np.ndarray,
                    params: ScoreParams) -> list[Method]:
    """The causal form and the four offline forms of a per-frame estimator."""
    stamps = batch.stamp_ns

    def causal(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = hold_gaps(est.position_m[idx], est.known[idx], prior_m)
        return pos, track_velocity(stamps[idx], pos, causal=True)

    pos, vel = _per_sequence(batch, sequences, causal)
    def anchor(form: Form) -> MethodName | None:
        return MethodName(est.anchor, form) if est.anchor is not None else None

    methods = [Method(MethodName(est.estimator, Form.causal), est.kind, True, VelocitySource.backward_difference,
                      f"{est.description}; frames without evidence hold the last estimate", pos, vel,
                      est.reads_clusters, anchor(Form.causal))]
    for post in POST_PROCESSING:
        def offline(idx: np.ndarray, post: Form = post) -> tuple[np.ndarray, np.ndarray]:
            filled = fill_gaps(stamps[idx], est.position_m[idx], est.known[idx])
            filled = np.where(np.isfinite(filled), filled, prior_m)  # no evidence in the whole flight
            out = post_process(filled, post, params)
            return out, track_velocity(stamps[idx], out, causal=False)

        pos, vel = _per_sequence(batch, sequences, offline)
        methods.append(Method(MethodName(est.estimator, post), est.kind, False, VelocitySource.central_difference,
                              f"{est.description}; gaps interpolated, post-processing: {post.value}", pos, vel,
                              est.reads_clusters, anchor(post)))
    return methods


# --- sanity predictors ----------------------------------------------------------------------


def reference_only(batch: SampleBatch, modalities: Modalities) -> PerFrame:
    """The network's anchor with no network: what it would predict with a zero offset."""
    anchor = reference_point(batch.lidar_points, batch.lidar_mask, batch.radar_points, batch.radar_mask, modalities)
    known = has_evidence(batch.lidar_mask, batch.radar_mask, modalities)
    return PerFrame(ANCHORS[modalities], MethodKind.sanity,
                    f"the {modalities.value} network's anchor (median of its points), no network",
                    anchor.numpy().astype(np.float64), known.numpy(), reads_clusters=modalities != Modalities.radar)


def radar_median(batch: SampleBatch) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) median of each frame's (range-gated) radar points, and whether it had any."""
    med = masked_median(batch.radar_points, batch.radar_mask)
    return med.numpy().astype(np.float64), batch.radar_mask.any(1).numpy()


def hold_last_cluster(batch: SampleBatch, idx: np.ndarray, prior_m: np.ndarray) -> np.ndarray:
    """The kept cluster nearest the previous estimate (first: the most drone-like); the last
    estimate is held through frames without one; the prior before the first."""
    out = np.zeros((len(idx), 3))
    last: np.ndarray | None = None
    for k, i in enumerate(idx):
        cands = kept_clusters(batch, int(i))
        if len(cands):
            last = cands[0] if last is None else cands[np.argmin(np.linalg.norm(cands - last, axis=1))]
        out[k] = prior_m if last is None else last
    return out


def sanity_methods(batch: SampleBatch, sequences: dict[str, np.ndarray], prior_m: np.ndarray,
                   params: ScoreParams) -> list[Method]:
    """The simple predictors: the constant, the held last cluster and radar median, and each
    modality's network anchor without a network in every form (each network is judged against its
    own: like with like)."""
    n = len(batch)
    stamps = batch.stamp_ns
    constant = Method(MethodName(Estimator.constant), MethodKind.sanity, True, VelocitySource.zero,
                      "the training flights' mean ground-truth position, velocity 0",
                      np.tile(prior_m, (n, 1)), np.zeros((n, 3)), reads_clusters=False)

    def cluster(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = hold_last_cluster(batch, idx, prior_m)
        return pos, track_velocity(stamps[idx], pos, causal=True)

    radar_pos, radar_known = radar_median(batch)

    def radar(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = hold_gaps(radar_pos[idx], radar_known[idx], prior_m)
        return pos, track_velocity(stamps[idx], pos, causal=True)

    methods = [constant]
    pos, vel = _per_sequence(batch, sequences, cluster)
    methods.append(Method(MethodName(Estimator.hold_last_cluster), MethodKind.sanity, True,
                          VelocitySource.backward_difference,
                          "nearest-to-previous kept Mid-360 cluster, held through misses", pos, vel))
    pos, vel = _per_sequence(batch, sequences, radar)
    methods.append(Method(MethodName(Estimator.hold_last_radar), MethodKind.sanity, True,
                          VelocitySource.backward_difference, "median of the radar points, held through empty frames",
                          pos, vel, reads_clusters=False))
    for modalities in Modalities:
        methods += per_frame_forms(reference_only(batch, modalities), batch, sequences, prior_m, params)
    return methods


# --- the classical baseline -----------------------------------------------------------------


def lidar_candidates(batch: SampleBatch, i: int, params: ScoreParams) -> Detections:
    """Kept Mid-360 clusters, and the Avia points' median as the fallback (LiDAR only)."""
    clusters = kept_clusters(batch, i)
    prob = batch.clusters[i, : len(clusters), 3].numpy().astype(np.float64)
    n_avia = int(batch.lidar_avia_count[i])
    positions, var = [clusters], [np.full((len(clusters), 3), params.kalman.cluster_noise_m ** 2)]
    from_cluster, probability = [np.ones(len(clusters), bool)], [prob]
    if n_avia:
        avia = batch.lidar_points[i, :n_avia].numpy().astype(np.float64)
        positions.append(np.median(avia, axis=0, keepdims=True))
        var.append(np.full((1, 3), params.kalman.avia_noise_m ** 2))
        from_cluster.append(np.zeros(1, bool))
        probability.append(np.zeros(1))
    return Detections(np.concatenate(positions), np.concatenate(var), from_cluster=np.concatenate(from_cluster),
                      drone_probability=np.concatenate(probability))


def baseline_methods(batch: SampleBatch, sequences: dict[str, np.ndarray], prior_m: np.ndarray,
                     params: ScoreParams) -> list[Method]:
    n = len(batch)
    causal_pos, causal_vel = np.zeros((n, 3)), np.zeros((n, 3))
    rts_pos, rts_vel = np.zeros((n, 3)), np.zeros((n, 3))
    both_pos, both_vel = np.zeros((n, 3)), np.zeros((n, 3))
    for idx in sequences.values():
        candidates = [lidar_candidates(batch, int(i), params) for i in idx]
        causal, offline = track(batch.stamp_ns[idx], candidates, prior_m, params.kalman)
        causal_pos[idx], causal_vel[idx] = causal.position_m, causal.velocity_mps
        rts_pos[idx], rts_vel[idx] = offline.position_m, offline.velocity_mps
        both_pos[idx] = post_process(causal.position_m, Form.outlier_fix_and_smoothing, params)
        both_vel[idx] = track_velocity(batch.stamp_ns[idx], both_pos[idx], causal=False)
    what = "LiDAR-only constant-velocity Kalman with M-of-N confirmation and re-seeding"
    return [
        Method(MethodName(Estimator.kalman, Form.tracker), MethodKind.baseline, True, VelocitySource.state,
               f"{what}; filter", causal_pos, causal_vel),
        Method(MethodName(Estimator.kalman, Form.smoother), MethodKind.baseline, False, VelocitySource.state,
               f"{what}; RTS smoother over each track", rts_pos, rts_vel),
        Method(MethodName(Estimator.kalman, Form.outlier_fix_and_smoothing), MethodKind.baseline, False,
               VelocitySource.central_difference, f"{what}; filter track + outlier fix and smoothing", both_pos,
               both_vel),
    ]


# --- smoothers over per-frame evidence ---------------------------------------------------------


SMOOTHER_FORMS = (Form.smoother, Form.tracker)


def smoother_methods(estimator: Estimator | VariantName, kind: MethodKind, description: str, batch: SampleBatch,
                     sequences: dict[str, np.ndarray], prior_m: np.ndarray, params: ScoreParams,
                     est: PerFrame | None = None, std_m: np.ndarray | None = None,
                     var_scale: np.ndarray | None = None, forms: tuple[Form, ...] = SMOOTHER_FORMS) -> list[Method]:
    """The offline smoother (`score.smoother`) and the causal tracker (`score.tracker`) over the
    frames' candidates, with a per-frame estimator's output (and its uncertainty) as one more
    candidate when `est` is given, the candidates weighted by a learned association's
    `var_scale` when given; only `forms` of them (each is built on its own)."""
    n = len(batch)
    settings = {Form.smoother: (params.smoother, False), Form.tracker: (params.tracker, True)}
    out = {form: (np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))) for form in forms}
    for idx in sequences.values():
        for form in forms:
            sp, causal = settings[form]
            own = ([network_evidence(est.position_m, est.known, std_m, int(i), sp) for i in idx] if est is not None
                   else None)
            result = candidate_track(batch, idx, prior_m, sp, causal, own, var_scale)
            position, velocity, std = out[form]
            position[idx], velocity[idx], std[idx] = result.position_m, result.velocity_mps, result.position_std_m
    what = {Form.smoother: "robust RTS smoother, Student-t weights, gated refinement",
            Form.tracker: "robust causal tracker, gated"}
    return [Method(MethodName(estimator, form), kind, settings[form][1], VelocitySource.state,
                   f"{description}; {what[form]}", *out[form][:2], position_std_m=out[form][2]) for form in forms]


def multi_target_methods(batch: SampleBatch, sequences: dict[str, np.ndarray], prior_m: np.ndarray,
                         params: ScoreParams, corrected: tuple[VariantName, str, np.ndarray] | None = None
                         ) -> list[Method]:
    """The multi-target tracker (`score.multi_target`) over the classical candidates: its causal
    drone track (`tracker`), and its offline global association under the robust smoother
    (`score.smoother`) (`smoother`). With `corrected` (a depth-correction variant's name, its
    description and its (N, clusters pad + 1, 3) offsets of the LiDAR candidates) the same
    tracker with the same settings over the corrected candidates: learned methods whose anchors
    are the classical ones."""
    n = len(batch)
    pos, vel = {form: np.zeros((n, 3)) for form in SMOOTHER_FORMS}, {form: np.zeros((n, 3)) for form in SMOOTHER_FORMS}
    offline_std = np.zeros((n, 3))
    offsets = None if corrected is None else corrected[2]
    for idx in sequences.values():
        candidates = [candidate_evidence(batch, int(i), params.smoother,
                                         lidar_offset_m=None if offsets is None else offsets[int(i)]) for i in idx]
        result = track_drone(batch.stamp_ns[idx], candidates, prior_m, params.multi_target, params.smoother)
        for form, drone in ((Form.tracker, result.causal), (Form.smoother, result.offline)):
            pos[form][idx], vel[form][idx] = drone.position_m, drone.velocity_mps
        offline_std[idx] = result.offline.position_std_m
    what = ("classical candidates, multi-target tracker (GNN, M-of-N, coasting, stationary-clutter memory, "
            "drone score)")
    estimator: Estimator | VariantName = Estimator.multi_target
    kind = MethodKind.baseline
    if corrected is not None:
        estimator, what, kind = corrected[0], f"{corrected[1]}; {what}", MethodKind.learned

    def anchor(form: Form) -> MethodName | None:
        return None if corrected is None else MethodName(Estimator.multi_target, form)

    return [Method(MethodName(estimator, Form.tracker), kind, True, VelocitySource.state,
                   f"{what}; the chosen drone track's filter", pos[Form.tracker], vel[Form.tracker],
                   anchor=anchor(Form.tracker)),
            Method(MethodName(estimator, Form.smoother), kind, False,
                   VelocitySource.state, f"{what}; global association over the flight, robust smoother over "
                   "its detections", pos[Form.smoother], vel[Form.smoother], position_std_m=offline_std,
                   anchor=anchor(Form.smoother))]


def smoother_forms(wanted: MethodName | None) -> tuple[Form, ...]:
    """The smoother forms to build for `wanted` (every one when no single form is wanted)."""
    return (wanted.form,) if wanted is not None and wanted.form in SMOOTHER_FORMS else SMOOTHER_FORMS


# --- every method without a trained model -----------------------------------------------------

SANITY = (Estimator.constant, Estimator.hold_last_cluster, Estimator.hold_last_radar, *ANCHORS.values())


def classical_methods(batch: SampleBatch, sequences: dict[str, np.ndarray], prior_m: np.ndarray,
                      params: ScoreParams, wanted: MethodName | None = None) -> list[Method]:
    """The sanity rows, the Kalman baseline and the smoother and tracker over the classical
    candidates; only `wanted` when given (none when it is not among them)."""
    def needed(estimators: tuple[Estimator, ...]) -> bool:
        return wanted is None or wanted.estimator in estimators

    methods = []
    if needed(SANITY):
        methods += sanity_methods(batch, sequences, prior_m, params)
    if needed((Estimator.kalman,)):
        methods += baseline_methods(batch, sequences, prior_m, params)
    if needed((Estimator.candidates,)):
        methods += smoother_methods(Estimator.candidates, MethodKind.baseline,
                                    "classical: LiDAR clusters, Avia median and radar points (Doppler, repeat age) "
                                    "as candidates, no network", batch, sequences, prior_m, params,
                                    forms=smoother_forms(wanted))
    if needed((Estimator.multi_target,)):
        methods += multi_target_methods(batch, sequences, prior_m, params)
    return [m for m in methods if wanted is None or m.name == wanted]
