"""A multi-target tracker over a flight's candidates: several tracks at once (the drone, birds,
persistent clutter), with track management, a clutter memory, a drone score per track, a causal
drone choice per frame and an offline global association.

Per frame (`Detections`, int64 ns stamps):
- measurements: each kept Mid-360 cluster is one; the other positions (radar points no older than
  `radar_max_age_s`, the Avia median) are grouped around leaders (most precise first, within
  `radar_group_m`): one object's radar returns are one measurement, not one track each;
- prediction: every track by the order-2 `MotionModel` (per axis, `pipeline.tracking.kalman`) with a
  velocity that decays with time constant `velocity_decay_s` (MMAUD's drones hover much of the
  time): a track without an update coasts to rest near where it was last seen, its covariance
  growing, so a target that reappears is re-acquired by its own track inside the grown gate, and a
  coasting track (or the output held after it) does not fly off at a velocity it picked up by
  hopping between static returns;
- association: global nearest neighbour (`scipy.optimize.linear_sum_assignment`) on the
  Gaussian negative log-likelihood (Mahalanobis distance squared plus log det S, inside the
  chi-square gate: a coasting track's wide gate does not beat a tight one at equal distance),
  confirmed tracks first, then tentative ones on what is left;
- management: an unassigned measurement outside every gate starts a tentative track; M of the
  last N frames with an update confirm it, fewer delete it; a track coasting longer than
  `max_coast_s` is deleted;
- clutter memory: a track whose updates all came from the radar (no kept cluster, no Avia) and stayed
  within `stationary_radius_m` of its first one for `stationary_min_s` from its birth (the start
  of the recording, or of its life) is stationary clutter for good: it keeps explaining those
  returns, and is never the drone;
- drone score (`drone_score`): a weighted sum of per-track features in [0, 1], weights in params
  score.multi_target. The Avia points' median counts as a LiDAR sighting like a kept cluster (the
  Avia looks up at open sky: its points are the drone's, or a bird's; on the training flights the
  median lies within 1 m of the truth on all 99 frames with Avia points, the likeliest kept
  cluster on 97 % of 567); it has no LSTM filter, so it carries `avia_probability` as its drone
  probability.

Causal output (`DroneTrack`, live): per frame the filtered state of the chosen track: the
confirmed non-clutter track with the highest drone score at least `min_drone_score` among those
seen within `choice_max_coast_s`, kept until such another scores `switch_margin` higher, or it is
deleted, or it has gone unseen for longer than `choice_max_coast_s` while another was updated
`confirm_hits` times since it was last seen (`_choose`: the live clustering's first seconds keep
static structure as drone-like clusters, and tracks on it must not hold the drone for the seconds
they coast before deletion; a single sighting of clutter must not take it from the drone's track
coasting through a gap); before any, the prior, and between tracks the last output held
(velocity 0). Offline output: a best path (Viterbi) over per-frame
states "track k" (every track ever confirmed and not clutter, over its life) and "none":
reward per frame the track's drone score over its whole life (from its first update to its
last, coasts included: one object throughout, so a nearer object seen while it coasts does not
take its gap), `min_drone_score` for "none", `switch_cost` per change; then the robust smoother
(`pipeline.tracking.smoother.smooth`) over only the detections the chosen track explained in
the chosen frames, so a wrong stretch near the drone cannot win by being near.

Why hand-written rather than Stone Soup: its components build a Python State, Detection and
Hypothesis object per track, measurement and pair every frame, while here a frame is a few
(tracks x measurements) numpy arrays; its release has no Kalman IMM; the clutter memory and the
drone score are per-track features it does not keep; and its deleter mishandles two sensors at
one stamp (its issue #610), which the LiDAR + radar frames are. The predictor and updater are
the baseline's (`pipeline.tracking.kalman`), the assignment solver scipy's. Measured on the demo's
test flights, one core of an AMD EPYC: 0.3 ms per frame for the causal pass, 1.6 ms with the
global association and the smoother (the candidates built beforehand).
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from pipeline.config import MultiTargetParams, SmootherParams
from pipeline.tracking import kalman
from pipeline.tracking.detections import Detections
from pipeline.tracking.motion import MotionModel
from pipeline.tracking.smoother import smooth

NO_TRACK = -1
_OUTSIDE = 1e12  # assignment cost of a pair outside the gate (finite: the solver needs one)


@dataclass(frozen=True)
class Measurements:
    """One frame's measurements, from its detections."""

    position_m: np.ndarray  # (g, 3)
    position_var_m2: np.ndarray  # (g, 3)
    from_cluster: np.ndarray  # (g,) a kept Mid-360 cluster
    drone_probability: np.ndarray  # (g,) the cluster LSTM's; avia_probability for a group with the Avia median; 0 else
    from_lidar: np.ndarray  # (g,) a kept cluster, or a group holding the Avia points' median (a sky return)
    member_of: np.ndarray  # (k,) the measurement each detection is part of; NO_TRACK: none (a stale repeat)


def frame_measurements(ev: Detections, params: MultiTargetParams) -> Measurements:
    """Each kept cluster alone; the other fresh positions grouped around leaders, the most
    precise first: a group's position is its inverse-variance mean, its variance its most
    precise member's (one object's returns are not independent looks at it)."""
    k = len(ev.positions_m)
    member_of = np.full(k, NO_TRACK, np.int64)
    clusters = np.flatnonzero(ev.from_cluster)
    member_of[clusters] = np.arange(len(clusters))
    points = np.flatnonzero(~ev.from_cluster & (ev.position_age_s <= params.radar_max_age_s))
    points = points[np.argsort(ev.position_var[points].sum(axis=1), kind="stable")]
    leaders: list[int] = []
    for j in points:
        if leaders:
            dist = np.linalg.norm(ev.positions_m[leaders] - ev.positions_m[j], axis=1)
            nearest = int(np.argmin(dist))
            if dist[nearest] <= params.radar_group_m:
                member_of[j] = len(clusters) + nearest
                continue
        member_of[j] = len(clusters) + len(leaders)
        leaders.append(int(j))
    g = len(clusters) + len(leaders)
    position, var = np.zeros((g, 3)), np.zeros((g, 3))
    position[: len(clusters)], var[: len(clusters)] = ev.positions_m[clusters], ev.position_var[clusters]
    for m in range(len(clusters), g):
        rows = member_of == m
        weight = 1.0 / ev.position_var[rows]
        position[m] = (weight * ev.positions_m[rows]).sum(axis=0) / weight.sum(axis=0)
        var[m] = ev.position_var[rows].min(axis=0)
    from_cluster = np.arange(g) < len(clusters)
    from_lidar = from_cluster.copy()
    from_lidar[member_of[ev.from_avia & (member_of != NO_TRACK)]] = True
    probability = np.where(from_lidar, params.avia_probability, 0.0)
    probability[: len(clusters)] = ev.drone_probability[clusters]
    return Measurements(position, var, from_cluster, probability, from_lidar, member_of)


@dataclass(frozen=True)
class TrackFeatures:
    """What a track has shown so far, for the drone score."""

    updates: int
    cluster_share: float  # of its updates, from a LiDAR: a kept Mid-360 cluster or the Avia points' median
    mean_probability: float  # over its LiDAR updates (a kept cluster's LSTM's, the Avia's avia_probability; else 0)
    mean_height_m: float  # of its updates, above the rig's origin
    extent_m: float  # diagonal of the box around its updates
    still_radar_only: bool  # so far no LiDAR update, and within stationary_radius_m of its first update
    stationary_clutter: bool  # the clutter memory: it was so for stationary_min_s from its birth


def drone_score(f: TrackFeatures, params: MultiTargetParams) -> float:
    """How much a track behaves like a drone, in [0, 1] for weights summing to 1: drone
    probability (LSTM, Avia), LiDAR share (kept clusters and the Avia median), persistence, height above the
    ground and motion, each capped at 1; 0 for stationary clutter, and for a track that has not yet
    shown either a LiDAR sighting or a move (the radar's stationary cluster before the memory knows
    it)."""
    if f.stationary_clutter or f.still_radar_only:
        return 0.0
    height = (f.mean_height_m - params.ground_z_m) / params.height_full_m
    return float(params.weight_probability * f.mean_probability + params.weight_cluster * f.cluster_share
                 + params.weight_persistence * min(1.0, f.updates / params.persistence_updates)
                 + params.weight_height * float(np.clip(height, 0.0, 1.0))
                 + params.weight_motion * min(1.0, f.extent_m / params.motion_full_m))


@dataclass
class _Track:
    """A track's filter state, management state, features and history (mutated in the loop only)."""

    ident: int
    x: np.ndarray  # (3, 2) per axis [position, velocity]
    p: np.ndarray  # (3, 2, 2)
    born_frame: int
    born_ns: int
    first_m: np.ndarray  # its first measurement
    last_update_ns: int
    last_update_frame: int
    hits: deque[bool]
    confirmed: bool = False
    ever_confirmed: bool = False
    clutter: bool = False
    max_offset_m: float = 0.0  # of its updates from the first
    updates: int = 0
    lidar_updates: int = 0  # from a kept cluster or the Avia median
    probability_sum: float = 0.0
    height_sum_m: float = 0.0
    box_lo: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    box_hi: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))
    explained: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> its detection rows
    update_frames: list[int] = field(default_factory=list)  # the frames of its updates, in order

    @property
    def radar_only(self) -> bool:
        """No update from a LiDAR so far (a kept cluster or the Avia median)."""
        return not self.lidar_updates

    def features(self, params: MultiTargetParams) -> TrackFeatures:
        n = max(self.updates, 1)
        return TrackFeatures(self.updates, self.lidar_updates / n,
                             self.probability_sum / self.lidar_updates if self.lidar_updates else 0.0,
                             self.height_sum_m / n, float(np.linalg.norm(self.box_hi - self.box_lo)),
                             self.radar_only and self.max_offset_m <= params.stationary_radius_m, self.clutter)

    def record_update(self, frame: int, t_ns: int, meas: Measurements, m: int, params: MultiTargetParams) -> None:
        z = meas.position_m[m]
        self.updates += 1
        self.last_update_ns, self.last_update_frame = t_ns, frame
        self.update_frames.append(frame)
        self.height_sum_m += float(z[2])
        self.box_lo, self.box_hi = np.minimum(self.box_lo, z), np.maximum(self.box_hi, z)
        if meas.from_lidar[m]:
            self.lidar_updates += 1
            self.probability_sum += float(meas.drone_probability[m])
        self.max_offset_m = max(self.max_offset_m, float(np.linalg.norm(z - self.first_m)))
        still = self.radar_only and self.max_offset_m <= params.stationary_radius_m
        if still and (t_ns - self.born_ns) / 1e9 >= params.stationary_min_s:
            self.clutter = True  # for good: it was there, still, before anything else came by


@dataclass(frozen=True)
class TrackSummary:
    """One track of a flight, as it ended."""

    ident: int
    born_frame: int
    last_update_frame: int
    confirmed: bool  # ever
    stationary_clutter: bool
    drone_score: float
    updates: int


@dataclass(frozen=True)
class DroneTrack:
    """The drone's track over a flight: one row per frame."""

    position_m: np.ndarray  # (n, 3)
    velocity_mps: np.ndarray  # (n, 3)
    position_std_m: np.ndarray  # (n, 3) causal: the track's (held with its position; inf before any)
    track_id: np.ndarray  # (n,) int64 the track taken for the drone; NO_TRACK: none (prior or hold)


@dataclass(frozen=True)
class MultiTargetResult:
    causal: DroneTrack  # live: each frame from that frame and the ones before
    offline: DroneTrack  # the global association and the smoother over the whole flight
    tracks: tuple[TrackSummary, ...]  # every track that was ever confirmed, by ident


def _cost(tracks: list[_Track], meas: Measurements, gate_chi2: float) -> tuple[np.ndarray, np.ndarray]:
    """(tracks, measurements) Mahalanobis distance squared, and the assignment cost (it plus
    log det S; `_OUTSIDE` outside the gate)."""
    if not tracks or not len(meas.position_m):
        return np.zeros((len(tracks), len(meas.position_m))), np.zeros((len(tracks), len(meas.position_m)))
    x = np.stack([t.x[:, 0] for t in tracks])  # (K, 3)
    p = np.stack([t.p[:, 0, 0] for t in tracks])  # (K, 3)
    s = p[:, None, :] + meas.position_var_m2[None, :, :]
    d2 = ((meas.position_m[None, :, :] - x[:, None, :]) ** 2 / s).sum(axis=2)
    return d2, np.where(d2 <= gate_chi2, d2 + np.log(s).sum(axis=2), _OUTSIDE)


def _assign(tracks: list[_Track], meas: Measurements, free: np.ndarray, gate_chi2: float) -> list[tuple[int, int]]:
    """(track index, measurement index) pairs of the global nearest neighbour among `free` measurements."""
    columns = np.flatnonzero(free)
    if not tracks or not len(columns):
        return []
    _, cost = _cost(tracks, Measurements(meas.position_m[columns], meas.position_var_m2[columns],
                                         meas.from_cluster[columns], meas.drone_probability[columns],
                                         meas.from_lidar[columns], meas.member_of), gate_chi2)
    rows, cols = linear_sum_assignment(cost)
    return [(int(r), int(columns[c])) for r, c in zip(rows, cols, strict=True) if cost[r, c] < _OUTSIDE]


def _explained_rows(meas: Measurements, m: int, unassigned: np.ndarray, group_m: float) -> np.ndarray:
    """The detection rows a track's update at measurement m explains: m's own, and those of
    unassigned measurements within `group_m` of it (its radar returns beside its cluster)."""
    near = unassigned & (np.linalg.norm(meas.position_m - meas.position_m[m], axis=1) <= group_m)
    near[m] = True
    return np.flatnonzero(near[meas.member_of] & (meas.member_of != NO_TRACK))


def _choose(tracks: list[_Track], current: int, t_ns: int, params: MultiTargetParams) -> int:
    """The causal drone track, with hysteresis, among the confirmed non-clutter tracks scoring at
    least `min_drone_score`; only a track seen within `choice_max_coast_s` takes the drone: from
    none, the best-scoring such one; from the chosen track while it is seen, one that scores
    `switch_margin` higher; from the chosen track once it has gone unseen for longer than that, the
    best-scoring such one updated at least `confirm_hits` times since it was last seen (re-confirmed
    in its absence). Otherwise the chosen one stays, coasting: a track seen for long does not keep
    the drone for the seconds it coasts unseen, and a single new sighting of clutter does not take
    it from the drone's track coasting through a gap."""
    scores = {t.ident: drone_score(t.features(params), params) for t in tracks if t.confirmed and not t.clutter}
    scores = {i: s for i, s in scores.items() if s >= params.min_drone_score}

    def unseen_s(t: _Track) -> float:
        return (t_ns - t.last_update_ns) / 1e9

    def best(among: list[_Track]) -> int:
        return max(among, key=lambda t: (scores[t.ident], -t.ident)).ident  # ties: the older track

    seen = [t for t in tracks if t.ident in scores and unseen_s(t) <= params.choice_max_coast_s]
    chosen = next((t for t in tracks if t.ident == current and t.ident in scores), None)
    if chosen is None:
        return best(seen) if seen else NO_TRACK
    others = [t for t in seen if t.ident != current]
    if unseen_s(chosen) > params.choice_max_coast_s:
        since = chosen.last_update_frame
        others = [t for t in others
                  if len(t.update_frames) - bisect.bisect_right(t.update_frames, since) >= params.confirm_hits]
        return best(others) if others else current
    if others and scores[best(others)] > scores[current] + params.switch_margin:
        return best(others)
    return current


def _run(stamps_ns: np.ndarray, detections: list[Detections], prior_m: np.ndarray, params: MultiTargetParams
         ) -> tuple[DroneTrack, list[_Track]]:
    """The causal pass: every track over the flight and the drone choice per frame; the causal
    output and every track that was ever confirmed."""
    model = MotionModel(order=2, noise=params.process_noise_mps2, velocity_decay_s=params.velocity_decay_s)
    n = len(stamps_ns)
    pos, vel, std = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    chosen_at = np.full(n, NO_TRACK, np.int64)
    tracks: list[_Track] = []
    kept: list[_Track] = []  # deleted tracks that were ever confirmed
    held, held_std = np.asarray(prior_m, np.float64), np.full(3, np.inf)
    chosen, next_ident = NO_TRACK, 0
    for i in range(n):
        t_ns = int(stamps_ns[i])
        if i:
            dt = (t_ns - int(stamps_ns[i - 1])) / 1e9
            f, q = model.transition(dt), model.process_noise(dt)
            for t in tracks:
                t.x, t.p = kalman.predict_with(t.x, t.p, f, q)
        meas = frame_measurements(detections[i], params)
        g = len(meas.position_m)
        free = np.ones(g, bool)
        updated: dict[int, int] = {}  # track index -> measurement
        for confirmed in (True, False):  # confirmed tracks first: a tentative one never takes their measurement
            group = [k for k, t in enumerate(tracks) if t.confirmed == confirmed]
            for r, m in _assign([tracks[k] for k in group], meas, free, params.gate_chi2):
                updated[group[r]], free[m] = m, False
        for k, m in updated.items():
            t = tracks[k]
            t.x, t.p = kalman.update(t.x, t.p, meas.position_m[m], meas.position_var_m2[m])
            t.record_update(i, t_ns, meas, m, params)
            t.explained[i] = _explained_rows(meas, m, free, params.radar_group_m)
        survivors = []
        for k, t in enumerate(tracks):
            t.hits.append(k in updated)
            while len(t.hits) > params.confirm_frames:
                t.hits.popleft()
            if not t.confirmed and sum(t.hits) >= params.confirm_hits:
                t.confirmed = t.ever_confirmed = True
            lapsed = (not t.confirmed and len(t.hits) >= params.confirm_frames) or \
                (t_ns - t.last_update_ns) / 1e9 > params.max_coast_s
            if not lapsed:
                survivors.append(t)
            elif t.ever_confirmed:
                kept.append(t)
        tracks = survivors
        d2, _ = _cost(tracks, meas, params.gate_chi2)
        outside = ~(d2 <= params.gate_chi2).any(axis=0) if tracks else np.ones(g, bool)
        started: list[np.ndarray] = []
        for new in np.flatnonzero(free & outside).tolist():  # clusters first: the most precise start a track
            z = meas.position_m[new]
            if any(np.linalg.norm(z - s) <= params.radar_group_m for s in started):
                continue  # one object's cluster and radar returns start one track
            x, p = kalman.initial_state(z, meas.position_var_m2[new], params.init_velocity_std_mps)
            t = _Track(next_ident, x, p, i, t_ns, z.copy(), t_ns, i, deque([True]))
            t.record_update(i, t_ns, meas, new, params)
            t.explained[i] = _explained_rows(meas, new, free, params.radar_group_m)
            tracks.append(t)
            started.append(z)
            next_ident += 1
        if len(tracks) > params.max_tracks:  # the least recently updated tentative tracks go first
            order = sorted(range(len(tracks)), key=lambda k: (tracks[k].confirmed, tracks[k].last_update_ns))
            drop = set(order[: len(tracks) - params.max_tracks])
            tracks = [t for k, t in enumerate(tracks) if k not in drop or t.confirmed]
        chosen = _choose(tracks, chosen, t_ns, params)
        track = next((t for t in tracks if t.ident == chosen), None)
        if track is not None:
            pos[i], vel[i] = track.x[:, 0], track.x[:, 1]
            std[i] = np.sqrt(track.p[:, 0, 0])
            held, held_std = pos[i].copy(), std[i].copy()
            chosen_at[i] = chosen
        else:
            pos[i], std[i] = held, held_std
    kept += [t for t in tracks if t.ever_confirmed]
    return DroneTrack(pos, vel, std, chosen_at), sorted(kept, key=lambda t: t.ident)


def global_association(tracks: list[_Track], n: int, params: MultiTargetParams) -> np.ndarray:
    """(n,) the track (index into `tracks`) taken for the drone in each frame, NO_TRACK for none:
    the path of highest total reward (Viterbi over the states "track k" and "none")."""
    scores = [drone_score(t.features(params), params) for t in tracks]
    eligible = [k for k, t in enumerate(tracks) if not t.clutter and scores[k] >= params.min_drone_score]
    reward = np.full((n, len(eligible) + 1), -np.inf)
    reward[:, -1] = params.min_drone_score  # the last state: none
    for s, k in enumerate(eligible):
        t = tracks[k]
        # the whole of its life, coasts included: it is one object throughout, seen or not (a
        # stretch on another object inside it would make two objects the drone at once)
        reward[t.born_frame : t.last_update_frame + 1, s] = scores[k]
    value = reward[0].copy()
    stay = np.zeros((n, len(eligible) + 1), bool)  # whether the best way into (frame, state) stays in it
    came_from_best = np.zeros(n, np.int64)  # the best state of the frame before (the one a switch leaves)
    for i in range(1, n):
        best = int(np.argmax(value))
        switch = value[best] - params.switch_cost
        stay[i] = value >= switch
        came_from_best[i] = best
        value = np.where(stay[i], value, switch) + reward[i]
    path = np.zeros(n, np.int64)
    state = int(np.argmax(value))
    for i in range(n - 1, -1, -1):
        path[i] = state
        if i and not stay[i, state]:
            state = int(came_from_best[i])
    labels = np.array([*eligible, NO_TRACK], np.int64)
    return labels[path]


def _offline(stamps_ns: np.ndarray, detections: list[Detections], tracks: list[_Track], path: np.ndarray,
             prior_m: np.ndarray, smoother: SmootherParams) -> DroneTrack:
    """The robust smoother over the detections the chosen track explained in its chosen frames."""
    evidence = []
    for i, k in enumerate(path):
        rows = tracks[int(k)].explained.get(i) if k != NO_TRACK else None
        if rows is None:
            evidence.append(Detections())
            continue
        keep = np.zeros(len(detections[i].positions_m), bool)
        keep[rows] = True
        evidence.append(detections[i].only(keep))
    result = smooth(stamps_ns, evidence, evidence, prior_m, smoother, keep_primary=False)
    ident = np.array([tracks[int(k)].ident if k != NO_TRACK else NO_TRACK for k in path], np.int64)
    return DroneTrack(result.position_m, result.velocity_mps, result.position_std_m, ident)


def track_drone_causal(stamps_ns: np.ndarray, detections: list[Detections], prior_m: np.ndarray,
                       params: MultiTargetParams) -> DroneTrack:
    """The causal pass alone (what a live system runs per frame): the drone's causal track."""
    return _run(np.asarray(stamps_ns, np.int64), detections, prior_m, params)[0]


def track_drone(stamps_ns: np.ndarray, detections: list[Detections], prior_m: np.ndarray,
                params: MultiTargetParams, smoother: SmootherParams) -> MultiTargetResult:
    """The drone's causal and offline tracks over one flight (frames in time order), and every
    track that was ever confirmed."""
    causal, tracks = _run(np.asarray(stamps_ns, np.int64), detections, prior_m, params)
    path = global_association(tracks, len(stamps_ns), params)
    offline = _offline(np.asarray(stamps_ns, np.int64), detections, tracks, path, prior_m, smoother)
    summaries = tuple(TrackSummary(t.ident, t.born_frame, t.last_update_frame, t.ever_confirmed, t.clutter,
                                   drone_score(t.features(params), params), t.updates) for t in tracks)
    return MultiTargetResult(causal, offline, summaries)
