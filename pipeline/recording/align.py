"""The alignment policy of a sequence, whole: stream clean-up, nearest-timestamp association of
every modality with the reference frames, and the ground truth at the reference stamps
(int64 nanoseconds throughout)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from pipeline.config import ExtractParams, GtMode
from pipeline.errors import InputError
from pipeline.records import AlignmentStats, StreamStats


class StreamOrder(NamedTuple):
    keep: np.ndarray  # indices into the arrival-ordered stream, sorted by stamp, duplicates removed
    out_of_order: int  # messages whose stamp is earlier than the one before them
    duplicates: int  # messages whose stamp repeats an earlier one (the first is kept)


def order_stream(stamps_ns: np.ndarray) -> StreamOrder:
    """Sort a stream by header stamp (stable) and drop repeated stamps, counting both."""
    stamps_ns = np.asarray(stamps_ns, np.int64)
    if len(stamps_ns) == 0:
        return StreamOrder(np.empty(0, np.int64), 0, 0)
    out_of_order = int((np.diff(stamps_ns) < 0).sum())
    order = np.argsort(stamps_ns, kind="stable")
    sorted_stamps = stamps_ns[order]
    first = np.concatenate([[True], np.diff(sorted_stamps) != 0])
    return StreamOrder(order[first], out_of_order, int((~first).sum()))


@dataclass(frozen=True)
class Match:
    index: np.ndarray  # (R,) int64 index into the candidate stamps, -1 where none is within tolerance
    offset_ns: np.ndarray  # (R,) int64 candidate - reference, 0 where unmatched


def nearest(reference_ns: np.ndarray, candidate_ns: np.ndarray, tolerance_ns: int) -> Match:
    """For each reference stamp the nearest candidate stamp (sorted ascending) within tolerance.

    Ties go to the earlier candidate. |offset| <= tolerance_ns is a match.
    """
    reference_ns = np.asarray(reference_ns, np.int64)
    candidate_ns = np.asarray(candidate_ns, np.int64)
    if len(candidate_ns) == 0:
        return Match(np.full(len(reference_ns), -1, np.int64), np.zeros(len(reference_ns), np.int64))
    right = np.searchsorted(candidate_ns, reference_ns, side="left").clip(0, len(candidate_ns) - 1)
    left = (right - 1).clip(0, None)
    d_left = np.abs(reference_ns - candidate_ns[left])
    d_right = np.abs(candidate_ns[right] - reference_ns)
    index = np.where(d_left <= d_right, left, right)
    offset = candidate_ns[index] - reference_ns
    ok = np.abs(offset) <= tolerance_ns
    return Match(np.where(ok, index, -1), np.where(ok, offset, 0))


def offset_percentiles_ms(offset_ns: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    """|offset| percentiles of the matched rows, in ms (for the run summary)."""
    values = np.abs(offset_ns[valid]) / 1e6
    if len(values) == 0:
        return {}
    return {f"p{q}": round(float(np.percentile(values, q)), 3) for q in (50, 90, 99, 100)}


class StreamMatch(NamedTuple):
    rows: np.ndarray  # (R,) int64 row of the stream (arrival order) per reference frame, -1 unmatched
    offset_ns: np.ndarray  # (R,) int64 matched stamp - reference stamp, 0 where unmatched


class SequenceAlignment(NamedTuple):
    reference_ns: np.ndarray  # (R,) int64 stamps of the reference frames, ascending, unique
    matches: dict[str, StreamMatch]  # every modality, the reference included
    streams: dict[str, StreamStats]  # modalities that had frames


def align_sequence(stamps_ns: dict[str, np.ndarray], tolerance_ms: dict[str, float], where: str,
                   reference: str = "mid360", default_tolerance_ms: float = 50.0) -> SequenceAlignment:
    """The whole alignment policy of a sequence.

    Each stream (stamps in arrival order) is sorted by header stamp with repeated stamps
    dropped (both counted); every reference frame is one row; every other modality gives it
    its nearest frame within `tolerance_ms[modality]`, or none.
    """
    order = {m: order_stream(s) for m, s in stamps_ns.items() if len(s)}
    if reference not in order:
        raise InputError(f"{where}: no {reference} frames decoded; the reference modality is required")
    stats = {m: StreamStats(frames=len(stamps_ns[m]), out_of_order=o.out_of_order, duplicate_stamps=o.duplicates)
             for m, o in order.items()}
    ref_rows = order[reference].keep
    ref_ns = np.asarray(stamps_ns[reference], np.int64)[ref_rows]
    matches = {reference: StreamMatch(ref_rows, np.zeros(len(ref_rows), np.int64))}
    for modality in stamps_ns:
        if modality == reference:
            continue
        if modality not in order:
            matches[modality] = StreamMatch(np.full(len(ref_ns), -1, np.int64), np.zeros(len(ref_ns), np.int64))
            continue
        keep = order[modality].keep
        tol_ns = int(tolerance_ms.get(modality, default_tolerance_ms) * 1e6)
        match = nearest(ref_ns, np.asarray(stamps_ns[modality], np.int64)[keep], tol_ns)
        rows = np.where(match.index >= 0, keep[np.maximum(match.index, 0)], -1)
        matches[modality] = StreamMatch(rows, match.offset_ns)
    return SequenceAlignment(ref_ns, matches, stats)


def alignment_stats(alignment: SequenceAlignment, reference: str = "mid360") -> AlignmentStats:
    """Matched / unmatched rows and |offset| percentiles per modality, for the summaries."""
    valid = {m: match.rows >= 0 for m, match in alignment.matches.items()}
    return AlignmentStats(
        rows=len(alignment.reference_ns), streams=dict(alignment.streams),
        matched_rows={m: int(v.sum()) for m, v in valid.items()},
        unmatched_rows={m: int((~v).sum()) for m, v in valid.items()},
        offset_abs_ms={m: offset_percentiles_ms(alignment.matches[m].offset_ns, valid[m])
                       for m in alignment.matches if m != reference})


# --- ground truth at the reference stamps --------------------------------------------------


@dataclass(frozen=True)
class TruthAtStamps:
    xyz_m: np.ndarray  # (R, 3) float64, NaN where invalid
    velocity_mps: np.ndarray  # (R, 3) float64, NaN where unknown
    valid: np.ndarray  # (R,) bool: a position is known at the stamp
    interpolated_rows: int  # rows whose truth lies strictly between two samples


def sample_velocities(stamps_ns: np.ndarray, xyz_m: np.ndarray, max_gap_ns: int) -> np.ndarray:
    """(S, 3) velocity at each ground-truth sample: central difference over its neighbours,
    one-sided where only one neighbour lies within `max_gap_ns`, NaN for an isolated sample."""
    t = np.asarray(stamps_ns, np.int64)
    out = np.full((len(t), 3), np.nan)
    if len(t) < 2:
        return out
    dt = np.diff(t)
    ok = dt <= max_gap_ns  # segment i joins samples i and i+1
    slope = np.diff(xyz_m, axis=0) / (dt / 1e9)[:, None]
    has_prev = np.concatenate([[False], ok])
    has_next = np.concatenate([ok, [False]])
    both = has_prev & has_next
    idx = np.flatnonzero(both)
    out[idx] = (xyz_m[idx + 1] - xyz_m[idx - 1]) / ((t[idx + 1] - t[idx - 1]) / 1e9)[:, None]
    only_next = np.flatnonzero(has_next & ~has_prev)
    out[only_next] = slope[only_next]
    only_prev = np.flatnonzero(has_prev & ~has_next)
    out[only_prev] = slope[only_prev - 1]
    return out


def truth_at_stamps(reference_ns: np.ndarray, gt_ns: np.ndarray, gt_xyz_m: np.ndarray, mode: GtMode,
                    max_gap_ns: int, tolerance_ns: int) -> TruthAtStamps:
    """Ground truth (sorted unique stamps) at each reference stamp, with its velocity.

    interpolate: linear between the samples around the stamp when they are at most
    `max_gap_ns` apart (a stamp exactly on a sample takes it); nothing beyond the ends or
    across a longer gap. nearest: the nearest sample within `tolerance_ns`. Velocities
    come from the samples (`sample_velocities`), interpolated the same way.
    """
    ref = np.asarray(reference_ns, np.int64)
    gt_ns = np.asarray(gt_ns, np.int64)
    n = len(ref)
    xyz, vel, valid = np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.zeros(n, bool)
    if len(gt_ns) == 0:
        return TruthAtStamps(xyz, vel, valid, 0)
    sample_vel = sample_velocities(gt_ns, gt_xyz_m, max_gap_ns)
    if mode == GtMode.nearest:
        match = nearest(ref, gt_ns, tolerance_ns)
        valid = match.index >= 0
        xyz[valid], vel[valid] = gt_xyz_m[match.index[valid]], sample_vel[match.index[valid]]
        return TruthAtStamps(xyz, vel, valid, 0)
    left = np.searchsorted(gt_ns, ref, side="right") - 1
    on_sample = (left >= 0) & (gt_ns[np.maximum(left, 0)] == ref)
    right = np.minimum(left + 1, len(gt_ns) - 1)
    inside = (left >= 0) & (left + 1 < len(gt_ns)) & ~on_sample
    inside &= (gt_ns[right] - gt_ns[np.maximum(left, 0)]) <= max_gap_ns
    i = np.flatnonzero(on_sample)
    xyz[i], vel[i] = gt_xyz_m[left[i]], sample_vel[left[i]]
    j = np.flatnonzero(inside)
    a, b = left[j], right[j]
    w = ((ref[j] - gt_ns[a]) / (gt_ns[b] - gt_ns[a]))[:, None]
    xyz[j] = (1 - w) * gt_xyz_m[a] + w * gt_xyz_m[b]
    segment = (gt_xyz_m[b] - gt_xyz_m[a]) / ((gt_ns[b] - gt_ns[a]) / 1e9)[:, None]
    blended = (1 - w) * sample_vel[a] + w * sample_vel[b]
    vel[j] = np.where(np.isfinite(blended), blended, segment)
    valid = on_sample | inside
    return TruthAtStamps(xyz, vel, valid, int(inside.sum()))


def truth_of_stream(reference_ns: np.ndarray, gt_stamps_ns: np.ndarray, gt_xyz_m: np.ndarray,
                    params: ExtractParams) -> TruthAtStamps:
    """The ground truth at every reference stamp (`extract.gt_mode`), from the ground-truth stream
    as decoded (arrival order, repeated stamps and all)."""
    order = order_stream(gt_stamps_ns)
    return truth_at_stamps(reference_ns, np.asarray(gt_stamps_ns, np.int64)[order.keep],
                           np.asarray(gt_xyz_m, np.float64)[order.keep], params.gt_mode,
                           int(params.gt_max_gap_ms * 1e6), int(params.tolerance_ms.get("gt", 100.0) * 1e6))
