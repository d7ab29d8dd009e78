"""The multi-target tracker (`pipeline.tracking.multi_target`) on small synthetic flights with
known answers: clutter beside the drone, a drone lost and found again, a bird crossing, no drone,
far clutter of the live clustering's first seconds, a coast that comes to rest."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pipeline.config import MultiTargetParams, SmootherParams
from pipeline.tracking.detections import Detections
from pipeline.tracking.multi_target import NO_TRACK, MultiTargetResult, drone_score, frame_measurements, track_drone

PARAMS = MultiTargetParams()
SMOOTHER = SmootherParams()
PRIOR = np.array([0.0, 0.0, 3.0])
FRAME_NS = 100_000_000  # 10 Hz
CLUSTER_VAR, RADAR_VAR = 0.2**2, 0.5**2


def frame(clusters: list[tuple[np.ndarray, float]] = (), radar: list[np.ndarray] = ()) -> Detections:  # type: ignore[assignment]
    """Radar points first, then kept clusters (position, LSTM probability), as `candidate_evidence`."""
    positions = [np.asarray(r, float) for r in radar] + [np.asarray(c, float) for c, _ in clusters]
    if not positions:
        return Detections()
    var = [RADAR_VAR] * len(radar) + [CLUSTER_VAR] * len(clusters)
    return Detections(np.array(positions), np.repeat(np.array(var)[:, None], 3, axis=1),
                      from_cluster=np.array([False] * len(radar) + [True] * len(clusters)),
                      drone_probability=np.array([0.0] * len(radar) + [p for _, p in clusters]))


def stamps(n: int) -> np.ndarray:
    return np.arange(n, dtype=np.int64) * FRAME_NS + 1_700_000_000_000_000_000


def run(frames: list[Detections]) -> MultiTargetResult:
    return run_with(frames, PARAMS)


def run_with(frames: list[Detections], params: MultiTargetParams) -> MultiTargetResult:
    return track_drone(stamps(len(frames)), frames, PRIOR, params, SMOOTHER)


def radar_cluster(rng: np.random.Generator, centre: np.ndarray, points: int = 8) -> list[np.ndarray]:
    """The radar's stationary cluster: a few points, ~0.08 m spread."""
    return list(centre + rng.normal(0.0, 0.08, (points, 3)))


def noisy(rng: np.random.Generator, p: np.ndarray, std_m: float = 0.1) -> np.ndarray:
    return p + rng.normal(0.0, std_m, 3)


def errors(track: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(track - truth, axis=1)


def test_a_frames_radar_returns_are_one_measurement_and_each_cluster_its_own():
    ev = frame([(np.array([0.0, 0.0, 1.0]), 0.9)], [np.array([5.0, 0, 1]), np.array([5.3, 0, 1]),
                                                    np.array([9.0, 0, 1])])
    meas = frame_measurements(ev, PARAMS)
    assert len(meas.position_m) == 3  # the cluster, the pair of radar points, the far point
    assert meas.from_cluster.tolist() == [True, False, False]
    np.testing.assert_allclose(meas.position_m[1], [5.15, 0, 1])
    assert meas.member_of.tolist() == [1, 1, 2, 0]


def test_stale_radar_repeats_drive_no_track():
    ev = frame(radar=[np.array([5.0, 0, 1])])
    ev.position_age_s = np.array([0.8])
    assert len(frame_measurements(ev, PARAMS).position_m) == 0


def test_drone_flying_past_a_stationary_radar_cluster_keeps_its_own_track():
    rng = np.random.default_rng(0)
    n = 120
    clutter = np.array([6.0, 1.0, 2.0])  # there from the start, the drone passes 1 m from it
    truth = np.array([[6.0 - 6.0 + 0.12 * i, 0.0, 2.0] for i in range(n)])  # 1.2 m/s along x
    frames = []
    for i in range(n):
        drone_radar = [noisy(rng, truth[i], 0.3)] if i % 4 == 0 else []
        frames.append(frame([(noisy(rng, truth[i], 0.05), 0.85)] if i >= 10 else [],
                            radar_cluster(rng, clutter) + drone_radar))
    result = run(frames)
    clutter_tracks = [t for t in result.tracks if t.stationary_clutter]
    assert len(clutter_tracks) == 1 and clutter_tracks[0].born_frame == 0
    for out in (result.causal, result.offline):
        on = out.track_id != NO_TRACK
        assert on[20:].all()
        assert len(set(out.track_id[on].tolist())) == 1  # never switched
        assert out.track_id[on][0] not in {t.ident for t in clutter_tracks}
        assert errors(out.position_m[20:], truth[20:]).max() < 0.5


def test_drone_unseen_for_3_s_reappearing_2_m_away_resumes_its_track():
    rng = np.random.default_rng(1)
    before, after = np.array([3.0, 2.0, 1.5]), np.array([5.0, 2.0, 1.5])
    frames = ([frame([(noisy(rng, before, 0.05), 0.9)]) for _ in range(40)] + [frame() for _ in range(30)]
              + [frame([(noisy(rng, after, 0.05), 0.9)]) for _ in range(30)])
    result = run(frames)
    assert len(result.tracks) == 1  # no second track started on its return
    ident = result.tracks[0].ident
    for out in (result.causal, result.offline):
        assert (out.track_id[5:] == ident).all()
    assert errors(result.causal.position_m[75:], np.tile(after, (25, 1))).max() < 0.3
    # offline, the smoother bridges the gap from where it was to where it came back
    assert errors(result.offline.position_m[:40], np.tile(before, (40, 1))).max() < 0.3
    assert errors(result.offline.position_m[75:], np.tile(after, (25, 1))).max() < 0.3


def test_a_bird_crossing_the_drones_path_takes_no_switch():
    rng = np.random.default_rng(2)
    n = 100
    drone = np.array([[0.1 * i, 0.0, 2.0] for i in range(n)])  # 1 m/s along x
    bird = np.array([[5.0, -5.0 + 0.2 * i, 2.0] for i in range(n)])  # 2 m/s along y: meets the drone at frame 50
    frames = [frame([(noisy(rng, drone[i], 0.05), 0.9), (noisy(rng, bird[i], 0.05), 0.55)]) for i in range(n)]
    result = run(frames)
    assert len([t for t in result.tracks if t.confirmed]) == 2
    for out in (result.causal, result.offline):
        assert (out.track_id[5:] == out.track_id[5]).all()
        assert errors(out.position_m[5:], drone[5:]).max() < 0.4


def test_a_recording_with_clutter_only_has_no_drone_track():
    rng = np.random.default_rng(3)
    static = np.array([-4.0, 3.0, 0.5])
    frames = [frame(radar=radar_cluster(rng, np.array([2.0, 1.0, 1.5])) + [noisy(rng, static, 0.02)])
              for _ in range(80)]
    result = run(frames)
    assert result.tracks  # the clutter is tracked ...
    assert all(t.stationary_clutter for t in result.tracks)  # ... and known for what it is
    for out in (result.causal, result.offline):
        assert (out.track_id == NO_TRACK).all()
        np.testing.assert_allclose(out.position_m[:1], PRIOR[None])


def test_the_same_flight_gives_the_same_tracks_bit_for_bit():
    rng = np.random.default_rng(4)
    frames = [frame([(noisy(rng, np.array([0.1 * i, 1.0, 2.0])), 0.8)] if i % 7 else [],
                    radar_cluster(rng, np.array([3.0, 0.0, 2.0])) + [rng.uniform(-10, 10, 3)]) for i in range(60)]
    first, second = run(frames), run(frames)
    for a, b in ((first.causal, second.causal), (first.offline, second.offline)):
        assert a.position_m.tobytes() == b.position_m.tobytes()
        assert a.velocity_mps.tobytes() == b.velocity_mps.tobytes()
        assert (a.track_id == b.track_id).all()
    assert first.tracks == second.tracks


def test_the_causal_output_uses_no_later_frame():
    rng = np.random.default_rng(5)
    frames = [frame([(noisy(rng, np.array([0.1 * i, 1.0, 2.0])), 0.8)], radar_cluster(rng, np.array([3.0, 0, 2])))
              for i in range(50)]
    whole, cut = run(frames), run(frames[:30])
    assert whole.causal.position_m[:30].tobytes() == cut.causal.position_m.tobytes()


def test_the_drone_score_weighs_cluster_evidence_over_a_moving_radar_track():
    from pipeline.tracking.multi_target import TrackFeatures

    drone = TrackFeatures(40, 0.9, 0.8, 1.0, 5.0, False, False)
    radar_mover = TrackFeatures(40, 0.0, 0.0, 1.0, 5.0, False, False)
    assert drone_score(drone, PARAMS) > drone_score(radar_mover, PARAMS) >= PARAMS.min_drone_score
    assert drone_score(replace(drone, stationary_clutter=True), PARAMS) == 0.0


def test_offline_a_bird_seen_while_the_drone_coasts_does_not_take_its_gap():
    rng = np.random.default_rng(6)
    n = 100
    drone = np.array([[0.1 * i, 0.0, 2.0] for i in range(n)])  # 1 m/s along x, unseen in frames 40-59
    bird = np.array([[0.1 * i, 1.5, 2.0 + 0.02 * (i - 40)] for i in range(n)])  # beside it, only then
    frames = [frame(([(noisy(rng, drone[i], 0.05), 0.9)] if not 40 <= i < 60 else [])
                    + ([(noisy(rng, bird[i], 0.05), 0.55)] if 40 <= i < 60 else [])) for i in range(n)]
    result = run(frames)
    assert len([t for t in result.tracks if t.confirmed]) == 2
    assert (result.offline.track_id[5:] == result.offline.track_id[5]).all()
    assert errors(result.offline.position_m[40:60], drone[40:60]).max() < 0.3  # bridged, not the bird's


def test_far_clutter_seen_only_in_the_first_seconds_does_not_keep_the_drone_while_it_coasts():
    """The live clustering's first seconds keep static structure as drone-like clusters (its map
    has not learnt them yet): a far cluster, the likelier one, seen for 2 s and then no more. The
    drone, seen from 1 s on, takes the causal output once the clutter has gone unseen for
    `choice_max_coast_s` and the drone was seen `confirm_hits` times since, and keeps it."""
    rng = np.random.default_rng(7)
    n = 100
    clutter, drone = np.array([35.0, -10.0, 4.0]), np.array([6.0, 2.0, 5.0])
    frames = [frame(([(noisy(rng, clutter, 0.05), 1.0)] if i < 20 else [])
                    + ([(noisy(rng, drone, 0.05), 0.8)] if i >= 10 and i % 2 == 0 else [])) for i in range(n)]
    out = run(frames).causal
    err = errors(out.position_m, np.tile(drone, (n, 1)))
    last_clutter_s = 1.9
    handover = round(10 * (last_clutter_s + PARAMS.choice_max_coast_s)) + 1
    assert err[:handover].max() > 20  # it did follow the clutter at first (the likelier cluster) ...
    assert err[handover:].max() < 0.3, np.flatnonzero(err > 0.3)  # ... and not for its 4 s of coasting


def test_one_sighting_of_clutter_does_not_take_the_drone_from_its_track_coasting_through_a_gap():
    rng = np.random.default_rng(8)
    n = 100
    drone, clutter = np.array([10.0, 0.0, 2.0]), np.array([-20.0, 15.0, 3.0])
    frames = []
    for i in range(n):
        seen = [(noisy(rng, drone, 0.05), 0.8)] if not 30 <= i < 70 else []  # unseen 4 s (still inside max_coast_s)
        other = [(noisy(rng, clutter, 0.05), 0.95)] if i < 6 or i == 50 else []  # confirmed early, then once
        frames.append(frame(seen + other))
    result = run(frames)
    on = result.causal.track_id[20:]  # the likelier clutter first, until it had gone unseen for 1 s
    assert (on == on[0]).all()  # then the drone's track throughout, coasting through frames 30-69
    assert errors(result.causal.position_m[20:], np.tile(drone, (n - 20, 1))).max() < 0.5


def test_a_coasting_track_comes_to_rest_near_where_it_was_last_seen():
    """The tracks' velocity decays (`velocity_decay_s`): a drone flying at 1 m/s and then unseen
    for 3 s is coasted at most about velocity x time constant past its last sighting, not 3 m."""
    rng = np.random.default_rng(9)
    n = 70
    truth = np.array([[0.1 * min(i, 39), 0.0, 2.0] for i in range(n)])  # flies 4 s, then hovers unseen
    frames = [frame([(noisy(rng, truth[i], 0.05), 0.9)]) if i < 40 else frame() for i in range(n)]
    causal = run(frames).causal
    assert (causal.track_id[5:] == causal.track_id[5]).all()
    ahead_m = causal.position_m[-1, 0] - truth[39, 0]
    assert 0.5 < ahead_m < 1.0 * PARAMS.velocity_decay_s, ahead_m
    constant_velocity = run_with(frames, replace(PARAMS, velocity_decay_s=0.0)).causal
    assert constant_velocity.position_m[-1, 0] - truth[39, 0] > 2.5  # what it did before: 3 m on


def test_the_velocity_decay_costs_little_while_the_drone_is_seen():
    rng = np.random.default_rng(10)
    n = 100
    truth = np.array([[1.5 * 0.1 * i, 0.5 * 0.1 * i, 2.0] for i in range(n)])  # 1.6 m/s, the M300's p90
    frames = [frame([(noisy(rng, truth[i], 0.05), 0.9)]) for i in range(n)]
    assert errors(run(frames).causal.position_m[10:], truth[10:]).max() < 0.25


def avia(p: np.ndarray) -> Detections:
    """The Avia points' median as `candidate_evidence` gives it: no kept cluster, flagged as the Avia's."""
    return Detections(np.asarray(p, float)[None], np.full((1, 3), 0.5**2), from_avia=np.ones(1, bool))


def test_a_drone_seen_by_the_avia_only_is_the_drone_and_a_radar_only_still_cluster_is_not():
    """The Avia looks up at open sky: a track on its points is a LiDAR sighting like a kept cluster
    (the drone high above the rig, out of the Mid-360's field of view); the radar's stationary
    cluster beside it stays clutter."""
    rng = np.random.default_rng(11)
    n = 60
    drone, clutter = np.array([3.0, -2.0, 25.0]), np.array([4.0, 1.0, 2.0])
    frames = [avia(noisy(rng, drone, 0.1)).extended(frame(radar=radar_cluster(rng, clutter))) for _ in range(n)]
    result = run(frames)
    assert errors(result.causal.position_m[5:], np.tile(drone, (n - 5, 1))).max() < 0.5
    assert any(t.stationary_clutter for t in result.tracks)
    radar_only = run([frame(radar=[noisy(rng, drone, 0.1)]) for _ in range(n)])  # the same, by the radar alone
    assert (radar_only.causal.track_id == NO_TRACK).all()  # still, and no LiDAR: not shown to be the drone


def test_an_avia_track_clears_a_high_bar_only_with_the_avia_probability():
    """The drone hovering where only the Avia and the radar see it, a bar of 0.6: without a drone
    probability its track scores at most weight_cluster + persistence + height + motion (0.6; less
    while it hovers) and is never the drone; with avia_probability 1 it is, in every frame from
    its confirmation."""
    rng = np.random.default_rng(12)
    n = 60
    drone = np.array([3.0, -2.0, 25.0])
    frames = [avia(noisy(rng, drone, 0.1)).extended(frame(radar=[noisy(rng, drone, 0.3)])) for _ in range(n)]
    high_bar = replace(PARAMS, min_drone_score=0.6)
    assert (run_with(frames, high_bar).causal.track_id == NO_TRACK).all()
    seen = run_with(frames, replace(high_bar, avia_probability=1.0))
    assert (seen.causal.track_id[5:] != NO_TRACK).all()
    assert errors(seen.causal.position_m[5:], np.tile(drone, (n - 5, 1))).max() < 0.5
