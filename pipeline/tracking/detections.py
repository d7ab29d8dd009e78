"""The one record of a frame's detections, read by every tracker here."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Detections:
    """One frame's detections (all may be empty): positions, each with its per-axis variance
    (a repeated radar point of known age shows where the target was that long ago), and radar
    Doppler readings, each tied to the position of its radar point."""

    positions_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (k, 3)
    position_var: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (k, 3) per-axis variance, m^2
    position_age_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (k,) a repeat shows where it was
    doppler_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (d,) radial velocities
    doppler_dir: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (d, 3) unit vectors
    doppler_var: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (d,)
    doppler_of: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (d,) its position's row
    from_cluster: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # (k,) a kept Mid-360 cluster
    drone_probability: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (k,) the cluster LSTM's; else 0
    from_avia: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # (k,) the Avia points' median

    def __post_init__(self) -> None:
        k = len(self.positions_m)
        if len(self.position_age_s) != k:  # not given: fresh points
            self.position_age_s = np.zeros(k)
        if len(self.doppler_of) != len(self.doppler_mps):  # not given: the first positions, in order
            self.doppler_of = np.arange(len(self.doppler_mps), dtype=np.int64)
        if len(self.from_cluster) != k:  # not given: none is a kept cluster
            self.from_cluster = np.zeros(k, bool)
        if len(self.drone_probability) != k:
            self.drone_probability = np.zeros(k)
        if len(self.from_avia) != k:  # not given: none is the Avia's
            self.from_avia = np.zeros(k, bool)

    def extended(self, other: Detections) -> Detections:
        return Detections(np.concatenate([self.positions_m, other.positions_m]),
                          np.concatenate([self.position_var, other.position_var]),
                          np.concatenate([self.position_age_s, other.position_age_s]),
                          np.concatenate([self.doppler_mps, other.doppler_mps]),
                          np.concatenate([self.doppler_dir, other.doppler_dir]),
                          np.concatenate([self.doppler_var, other.doppler_var]),
                          np.concatenate([self.doppler_of, other.doppler_of + len(self.positions_m)]),
                          np.concatenate([self.from_cluster, other.from_cluster]),
                          np.concatenate([self.drone_probability, other.drone_probability]),
                          np.concatenate([self.from_avia, other.from_avia]))

    def only(self, keep: np.ndarray) -> Detections:
        """The positions where `keep` is True, with their Doppler readings."""
        dop = keep[self.doppler_of]
        new_row = np.cumsum(keep) - 1
        return Detections(self.positions_m[keep], self.position_var[keep], self.position_age_s[keep],
                          self.doppler_mps[dop], self.doppler_dir[dop], self.doppler_var[dop],
                          new_row[self.doppler_of[dop]], self.from_cluster[keep], self.drone_probability[keep],
                          self.from_avia[keep])

    def __bool__(self) -> bool:
        return bool(len(self.positions_m) or len(self.doppler_mps))
