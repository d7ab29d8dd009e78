"""Whether a recording comes from the rig the drone-type classifier was trained on: the
Mid-360's beam pitch, read from the angular spacing of the hits on the drone.

The classifier's hit rates are beam density x cross-section, so a rig with another density
(MMAUD's real Mid-360 has twice the demo's rows) shifts them as a bigger or smaller drone
would, and the novelty check cannot tell: the types' own spread of rates is wider. The pitch
can be read without the drone's size. In a frame where the drone holds many hits, the angle
(seen from the rig) from each hit to its nearest neighbour is set by the beams, about
density^-1/2, not by the body; the hits are the drone's by the track, never the truth.
A flight is another rig's when its spacing lies more than `Z` standard errors from the
training flights'.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.dataset import SampleBatch

Z = 3.0  # a flight's spacing this many standard errors from the training rig's is another rig's
MIN_FRAMES = 5  # frames that measure the spacing, below which a flight says nothing (its spread is unknown)


@dataclass(frozen=True)
class BeamSpacing:
    """A flight's Mid-360 beam spacing: the median log over its measuring frames and its standard
    error (1.2533 x the frames' std / sqrt(frames): a median's), NaN without `MIN_FRAMES`."""

    log_rad: float
    standard_error: float
    frames: int


NO_SPACING = BeamSpacing(float("nan"), float("nan"), 0)


def beam_spacing(batch: SampleBatch, rows: np.ndarray, position_m: np.ndarray, min_hits: int,
                 near_m: float) -> BeamSpacing:
    """Over the frames whose Mid-360 points within `near_m` of the track number at least
    `min_hits`: per frame the median angle from each such point to its nearest neighbour."""
    from sklearn.neighbors import KDTree  # type: ignore[import-untyped]

    per_frame = []
    for k, i in enumerate(rows):
        count = int(batch.lidar_mask[i].sum())
        points = batch.lidar_points[i, int(batch.lidar_avia_count[i]): count].numpy().astype(np.float64)
        own = points[np.linalg.norm(points - position_m[k], axis=1) <= near_m]
        if len(own) < max(min_hits, 2):
            continue
        directions = own / np.maximum(np.linalg.norm(own, axis=1, keepdims=True), 1e-9)
        distance, _ = KDTree(directions).query(directions, k=2)
        per_frame.append(float(np.median(distance[:, 1])))  # chord ~ angle for small angles
    if len(per_frame) < MIN_FRAMES:
        return BeamSpacing(float("nan"), float("nan"), len(per_frame))
    logs = np.log(np.maximum(per_frame, 1e-12))
    return BeamSpacing(float(np.median(logs)), float(1.2533 * logs.std(ddof=1) / np.sqrt(len(logs))), len(logs))


@dataclass(frozen=True)
class RigReference:
    log_spacing: float  # median log beam spacing of the training flights (NaN: fewer than 3 measured)
    between_sd: float  # the spread between training flights beyond their own standard errors
    standard_error: float  # of `log_spacing`
    flights: int  # training flights that measured it


def fit_rig(spacings: list[BeamSpacing]) -> RigReference:
    """The training flights' beam spacing and how much flights of the rig differ beyond what
    their own frames explain (a flight's hit count changes its spacing a little); fewer than
    three measured flights give no check."""
    measured = [s for s in spacings if np.isfinite(s.log_rad)]
    if len(measured) < 3:
        return RigReference(float("nan"), float("nan"), float("nan"), len(measured))
    logs = np.array([s.log_rad for s in measured])
    own = np.array([s.standard_error for s in measured])
    between = float(np.sqrt(max(logs.var(ddof=1) - float(np.mean(own**2)), 0.0)))
    spread = float(np.sqrt(logs.var(ddof=1) / len(logs)))
    return RigReference(float(np.median(logs)), between, 1.2533 * spread, len(measured))


def spacing_ratio(spacing: BeamSpacing, rig: RigReference) -> float | None:
    """A flight's beam spacing over the training flights' (None where either is unmeasured)."""
    if not (np.isfinite(spacing.log_rad) and np.isfinite(rig.log_spacing)):
        return None
    return float(np.exp(spacing.log_rad - rig.log_spacing))


def other_rig(spacing: BeamSpacing, rig: RigReference) -> bool:
    """The flight's spacing lies more than `Z` standard errors (its own, the reference's and the
    spread between the rig's flights) from the training rig's."""
    if spacing_ratio(spacing, rig) is None:
        return False
    error = np.sqrt(spacing.standard_error**2 + rig.standard_error**2 + rig.between_sd**2)
    return bool(abs(spacing.log_rad - rig.log_spacing) > Z * error)
