"""Every method's figures, per flight and pooled, and the verdict: the one place that decides
what beats what and which method is best (docs/EVALUATION.md).

Like with like: a method is judged against the best sanity row that looks no further ahead than
it does (a causal tracker is not held to an offline row), and a per-frame network against its
own anchor without the network, in the same form (a radar-only network against the radar
median, not the fusion anchor).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from fnmatch import fnmatchcase

import numpy as np

from pipeline import mapping
from pipeline.config import ScoreParams
from pipeline.dataset import SampleBatch
from pipeline.errors import ConfigError
from pipeline.evaluation.methods import Method
from pipeline.evaluation.metrics import Resampler, errors, figures, frame_period_s, time_to_lock_s
from pipeline.records import (
    AnchorVerdict,
    Causality,
    Coverage,
    FamilyVerdict,
    MethodKind,
    MethodResult,
    PoolScores,
    TrajectoryFigures,
    Verdict,
)

# how far ahead each label looks: a method may be judged against a sanity row that looks no further
LOOKAHEAD = {Causality.yes: 0, Causality.estimator: 1, Causality.no: 2}
# the kinds the verdict judges against the sanity rows (an oracle reads the truth: shown, never judged)
JUDGED = (MethodKind.baseline, MethodKind.learned)


@dataclass(frozen=True)
class WorldTruth:
    """The world's exact truth of one flight at each of its frames (synthetic recordings only)."""

    position_m: np.ndarray  # (n, 3), NaN at a frame the truth file does not hold
    velocity_mps: np.ndarray  # (n, 3)


@dataclass(frozen=True)
class Scores:
    methods: dict[str, MethodResult]
    per_sequence: dict[str, dict[str, TrajectoryFigures]]
    pools: dict[str, PoolScores]
    verdict: Verdict
    coverage: Coverage


def _block_frames(stamps_ns: np.ndarray, block_s: float) -> int:
    return max(1, round(float(block_s / max(frame_period_s(stamps_ns), 1e-3))))


@dataclass(frozen=True)
class _Flights:
    """The resamplers of one kind of truth over the test flights: pooled (two levels) and per flight."""

    pooled: Resampler
    single: dict[str, Resampler]

    @classmethod
    def of(cls, names: list[str], lengths: list[int], blocks: list[int], params: ScoreParams, offset: int
           ) -> _Flights:
        boot = params.bootstrap
        return cls(Resampler(lengths, blocks, boot.replicates, boot.seed + offset),
                   {s: Resampler([lengths[k]], [blocks[k]], boot.replicates, boot.seed + offset + 10 + k)
                    for k, s in enumerate(names)})


def pool_members(pools: dict[str, list[str]], names: list[str]) -> dict[str, list[int]]:
    """The indices into `names` (the test flights) of each pool's flights (`score.pools`: names or
    globs); a glob that matches no test flight is a ConfigError naming the key."""
    members = {}
    for pool, globs in pools.items():
        for glob in globs:
            if not any(fnmatchcase(s, glob) for s in names):
                raise ConfigError(f"params score.pools.{pool}: {glob!r} matches no test flight ({', '.join(names)}); "
                                  "name test flights, or leave the pool out")
        members[pool] = [k for k, s in enumerate(names) if any(fnmatchcase(s, g) for g in globs)]
    return members


def _whole(position_m: np.ndarray, world: WorldTruth, stamps_ns: np.ndarray, params: ScoreParams
           ) -> tuple[np.ndarray, np.ndarray, float | None]:
    """One flight against the world's truth: every frame's error, those of its first seconds, its
    time to lock."""
    err = np.linalg.norm(position_m - world.position_m, axis=1)  # NaN where the truth is unknown
    first = (stamps_ns - stamps_ns[0]) / 1e9 < params.first_s
    return err[np.isfinite(err)], err[first & np.isfinite(err)], time_to_lock_s(stamps_ns, err, params.lock_m,
                                                                              params.lock_hold_s)


def _with_whole(f: TrajectoryFigures, all_err: list[np.ndarray], first_err: list[np.ndarray],
                locks: list[float | None], resampler: Resampler) -> dict:
    lo, hi = resampler.rmse_interval(all_err)
    every, first = np.concatenate(all_err), np.concatenate(first_err)
    locked = [t for t in locks if t is not None]
    return {**mapping.plain(f),
            "position_rmse_all_frames_m": round(float(np.sqrt(np.mean(every**2))), 4) if len(every) else None,
            "position_rmse_all_frames_ci95_lo_m": round(lo, 4) if np.isfinite(lo) else None,
            "position_rmse_all_frames_ci95_hi_m": round(hi, 4) if np.isfinite(hi) else None,
            "position_rmse_first_s_m": round(float(np.sqrt(np.mean(first**2))), 4) if len(first) else None,
            "time_to_lock_s": round(float(np.mean(locked)), 3) if locked else None,
            "flights_not_locked": len(locks) - len(locked), "all_frames": len(every)}


def recorded_truth_m(batch: SampleBatch) -> np.ndarray:
    """(N, 3) float64 ground truth at every sample, NaN where the recording has none."""
    truth = batch.gt_position_m.numpy().astype(np.float64)
    truth[~batch.gt_valid.numpy()] = np.nan
    return truth


def exact_truth_m(batch: SampleBatch, sequences: dict[str, np.ndarray], world: dict[str, WorldTruth] | None
                  ) -> np.ndarray:
    """(N, 3) the world's exact truth where score has it (`world`, per test flight), else the
    recorded truth; NaN where neither knows the position."""
    truth = recorded_truth_m(batch)
    for name, idx in sequences.items():
        if world is not None and name in world:
            truth[idx] = world[name].position_m
    return truth


def score(batch: SampleBatch, methods: list[Method], sequences: dict[str, np.ndarray], params: ScoreParams,
          world: dict[str, WorldTruth] | None = None, clusters_causal: bool = False) -> Scores:
    """Figures of every method, per flight and pooled, with two-level bootstrap intervals; with
    the world's truth (`world`, per test flight) also over every frame of every flight. A causal
    method that reads the kept clusters is live-capable (`yes`) only when the clustering was
    (`clusters_causal`: the shards of `cluster.causal`, or the method's own `clusters_causal`:
    the live rows), else `estimator`."""
    truth = recorded_truth_m(batch)
    truth_vel = batch.gt_velocity_mps.numpy().astype(np.float64)
    names = list(sequences)
    seq_truth = {s: truth[idx] for s, idx in sequences.items()}
    seq_truth_vel = {s: truth_vel[idx] for s, idx in sequences.items()}
    blocks = [_block_frames(batch.stamp_ns[sequences[s]], params.bootstrap.block_s) for s in names]
    periods_s = [frame_period_s(batch.stamp_ns[sequences[s]]) for s in names]
    lengths = [int(np.isfinite(seq_truth[s]).all(1).sum()) for s in names]
    vel_lengths = [int(np.isfinite(seq_truth_vel[s]).all(1).sum()) for s in names]
    pos_flights = _Flights.of(names, lengths, blocks, params, 0)
    vel_flights = _Flights.of(names, vel_lengths, blocks, params, 1000)
    pools = pool_members(params.pools, names)
    boot = params.bootstrap

    def drawn(counts: list[int], ks: list[int], offset: int) -> Resampler:
        """A pool's own two-level draws over its flights `ks` (the whole pool's seeds untouched)."""
        return Resampler([counts[k] for k in ks], [blocks[k] for k in ks], boot.replicates, boot.seed + offset)

    pool_resamplers = {pool: (drawn(lengths, ks, 3000 + 100 * j), drawn(vel_lengths, ks, 3001 + 100 * j))
                       for j, (pool, ks) in enumerate(pools.items())}
    pool_figures: dict[str, dict[str, TrajectoryFigures]] = {pool: {} for pool in pools}
    whole = world is not None and all(s in world for s in names)
    if whole:
        assert world is not None
        all_lengths = [int(np.isfinite(world[s].position_m).all(1).sum()) for s in names]
        all_flights = _Flights.of(names, all_lengths, blocks, params, 2000)
    results: dict[str, MethodResult] = {}
    per_sequence: dict[str, dict[str, TrajectoryFigures]] = {}
    for m in methods:
        pos_err = [errors(m.position_m[sequences[s]], seq_truth[s]) for s in names]
        vel_err = [errors(m.velocity_mps[sequences[s]], seq_truth_vel[s]) for s in names]
        pooled = figures(pos_err, vel_err, pos_flights.pooled, vel_flights.pooled, params.track_loss_m, periods_s,
                         params.gospa_cutoff_m)
        singles = {s: figures([pos_err[k]], [vel_err[k]], pos_flights.single[s], vel_flights.single[s],
                              params.track_loss_m, [periods_s[k]], params.gospa_cutoff_m) for k, s in enumerate(names)}
        for pool, ks in pools.items():
            pos_r, vel_r = pool_resamplers[pool]
            pool_figures[pool][str(m.name)] = figures([pos_err[k] for k in ks], [vel_err[k] for k in ks], pos_r,
                                                      vel_r, params.track_loss_m, [periods_s[k] for k in ks],
                                                      params.gospa_cutoff_m)
        values = mapping.plain(pooled)
        if whole:
            assert world is not None
            parts = [_whole(m.position_m[sequences[s]], world[s], batch.stamp_ns[sequences[s]], params)
                     for s in names]
            values = _with_whole(pooled, [p[0] for p in parts], [p[1] for p in parts], [p[2] for p in parts],
                                 all_flights.pooled)
            singles = {s: TrajectoryFigures(**_with_whole(singles[s], [parts[k][0]], [parts[k][1]], [parts[k][2]],
                                                          all_flights.single[s]))
                       for k, s in enumerate(names)}
        live = m.causal and (clusters_causal or m.clusters_causal or not m.reads_clusters)
        name = str(m.name)
        results[name] = MethodResult(**values, kind=m.kind, causal=live,
                                     estimator_causal=m.causal, velocity_source=m.velocity_source.value,
                                     description=m.description, anchor=None if m.anchor is None else str(m.anchor))
        per_sequence[name] = singles
    lidar = batch.lidar_mask.any(1).numpy()
    radar = batch.radar_mask.any(1).numpy()
    coverage = Coverage(samples=len(batch), with_ground_truth=int(sum(lengths)),
                        with_truth_velocity=int(sum(vel_lengths)), with_lidar_points=int(lidar.sum()),
                        with_radar_points=int(radar.sum()), with_no_points=int((~lidar & ~radar).sum()))
    scored_pools = {pool: PoolScores(globs=list(params.pools[pool]), flights=[names[k] for k in ks],
                                     methods=pool_figures[pool]) for pool, ks in pools.items()}
    return Scores(results, per_sequence, scored_pools, verdict(results), coverage)


def beats(a: TrajectoryFigures, b: TrajectoryFigures, velocity: bool = False) -> bool:
    """`a` beats `b` when the whole 95 % interval of its RMSE lies below `b`'s interval."""
    if velocity:
        return a.velocity_rmse_ci95_hi_mps < b.velocity_rmse_ci95_lo_mps
    return a.position_rmse_ci95_hi_m < b.position_rmse_ci95_lo_m


def _lowest(names: list[str], figure: Callable[[str], float]) -> str:
    """The name with the lowest figure; ties: the first listed. A NaN figure (no frame scored)
    comes after every number: a method without figures is never best where one with them exists."""
    return min(names, key=lambda n: (math.isnan(figure(n)), figure(n)))


def best(results: dict[str, MethodResult], kind: MethodKind, family: Causality, fallback: str | None = None
         ) -> str | None:
    """The method of `kind` in the causal `family` (`MethodResult.in_family`) with the lowest
    pooled position RMSE; `fallback` when there is none (always for the oracle kind: it reads the
    truth). The one place "best" is decided."""
    pool = [n for n, r in results.items() if kind != MethodKind.oracle and r.kind == kind and r.in_family(family)]
    return _lowest(pool, lambda n: results[n].position_rmse_m) if pool else fallback


def _judged(results: dict[str, MethodResult], sanity: dict[str, MethodResult], others: list[str]) -> FamilyVerdict:
    best_pos = _lowest(list(sanity), lambda n: sanity[n].position_rmse_m)
    best_vel = _lowest(list(sanity), lambda n: sanity[n].velocity_rmse_mps)
    beat_pos = [n for n in others if beats(results[n], sanity[best_pos])]
    beat_vel = [n for n in others if beats(results[n], sanity[best_vel], velocity=True)]
    return FamilyVerdict(best_sanity_position=best_pos, best_sanity_velocity=best_vel,
                         beat_sanity_position=beat_pos, beat_sanity_velocity=beat_vel,
                         not_beating_sanity_position=[n for n in others if n not in beat_pos],
                         not_beating_sanity_velocity=[n for n in others if n not in beat_vel])


def verdict(results: dict[str, MethodResult]) -> Verdict:
    """Every learned and baseline method (`JUDGED`) against the best sanity row overall, against the
    best one of its own causal label (or a stricter one), and a per-frame network against its own
    anchor; an oracle row is neither judged nor judged against."""
    sanity = {n: r for n, r in results.items() if r.kind == MethodKind.sanity}
    if not sanity:
        raise ValueError(f"no sanity row among the methods {list(results)}: nothing to judge them against")
    others = [n for n, r in results.items() if r.kind in JUDGED]
    overall = _judged(results, sanity, others)
    by_causality = {}
    for label, reach in LOOKAHEAD.items():
        members = [n for n in others if results[n].causality == label]
        allowed = {n: r for n, r in sanity.items() if LOOKAHEAD[r.causality] <= reach}
        if members and allowed:
            by_causality[label.value] = _judged(results, allowed, members)
    against_anchor = {}
    for n in others:
        anchor = results[n].anchor
        if anchor in results:
            a, r = results[anchor], results[n]
            against_anchor[n] = AnchorVerdict(anchor=anchor, beats_position=beats(r, a),
                                              lower_median=r.position_median_m < a.position_median_m)
    return Verdict(**mapping.plain(overall), by_causality=by_causality, against_anchor=against_anchor)
