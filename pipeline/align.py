"""Stream clean-up and nearest-timestamp association (int64 nanoseconds throughout)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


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


class Match(NamedTuple):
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
