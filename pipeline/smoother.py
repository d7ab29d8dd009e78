"""An uncertainty-aware, outlier-robust smoother over per-frame evidence.

State [p, v] (constant velocity, white acceleration) or [p, v, a] (constant acceleration,
white jerk: drones manoeuvre) in x, y, z. Measurements per frame, each with its own
variance: positions (a network's estimate with the variance it predicts, LiDAR cluster
centroids, radar points; a repeated radar point of known age shows p(t - age)) and radar
Doppler (the radial velocity u . v, u the unit vector to the radar point). Updates are
sequential scalar ones (diagonal measurement noise), so a frame may carry any number of
measurements and no matrix is inverted in the forward pass.

Offline (`smooth`): a Kalman filter and an RTS pass, repeated with Student-t weights
(iteratively reweighted: a measurement's variance is multiplied by (nu + r^2) / (nu + d) for
its normalised residual r^2 with d degrees of freedom, so outliers fade instead of pulling
the track); then the raw candidates inside the gate of the smoothed track are used and the
whole is smoothed again. Causal (`filter_causal`): the same filter, each measurement
weighted by its innovation against the prediction and gated, no backward pass, no future.
Frames with no evidence are bridged by the motion model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import factorial

import numpy as np

from pipeline.config import SmootherParams


@dataclass
class FrameEvidence:
    """Measurements of one frame (all may be empty)."""

    positions_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (k, 3)
    position_var: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (k, 3) per-axis variance
    position_age_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (k,) a repeat shows where it was
    doppler_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (d,) radial velocities
    doppler_dir: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (d, 3) unit vectors
    doppler_var: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (d,)

    def __post_init__(self) -> None:
        if len(self.position_age_s) != len(self.positions_m):  # not given: fresh points
            self.position_age_s = np.zeros(len(self.positions_m))

    def extended(self, other: FrameEvidence) -> FrameEvidence:
        return FrameEvidence(np.concatenate([self.positions_m, other.positions_m]),
                             np.concatenate([self.position_var, other.position_var]),
                             np.concatenate([self.position_age_s, other.position_age_s]),
                             np.concatenate([self.doppler_mps, other.doppler_mps]),
                             np.concatenate([self.doppler_dir, other.doppler_dir]),
                             np.concatenate([self.doppler_var, other.doppler_var]))

    def __bool__(self) -> bool:
        return bool(len(self.positions_m) or len(self.doppler_mps))


@dataclass(frozen=True)
class Smoothed:
    position_m: np.ndarray  # (n, 3)
    velocity_mps: np.ndarray  # (n, 3)
    position_std_m: np.ndarray  # (n, 3) from the covariance
    evidence_frames: int  # frames with at least one measurement used


class _Model:
    """The motion model: state layout, transition, process noise, measurement rows."""

    def __init__(self, params: SmootherParams) -> None:
        self.order = params.motion_order
        self.dim = 3 * self.order
        self.noise = params.process_noise
        self.params = params

    def transition(self, dt_s: float) -> np.ndarray:
        phi = np.eye(self.order)
        for i in range(self.order):
            for j in range(i + 1, self.order):
                phi[i, j] = dt_s ** (j - i) / factorial(j - i)
        return np.kron(phi, np.eye(3))

    def process_noise(self, dt_s: float) -> np.ndarray:
        """Discrete white noise on the highest derivative, constant over the step."""
        g = np.array([dt_s ** (self.order - i) / factorial(self.order - i) for i in range(self.order)])
        return np.kron(self.noise**2 * np.outer(g, g), np.eye(3))

    def steps(self, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, dim, dim) transitions and process noises into each frame (the first: identity, 0)."""
        dts = np.concatenate([[0.0], np.diff(np.asarray(stamps_ns, np.int64)) / 1e9])
        fs = np.array([self.transition(dt) for dt in dts])
        qs = np.array([self.process_noise(dt) for dt in dts])
        return fs, qs

    def predicted_position(self, x: np.ndarray, age_s: np.ndarray) -> np.ndarray:
        """(k, 3) where points of the given ages would show the state x."""
        out = np.repeat(x[None, :3], len(age_s), axis=0)
        for k in range(1, self.order):
            out = out + ((-age_s) ** k / factorial(k))[:, None] * x[3 * k : 3 * k + 3]
        return out

    def initial(self, evidence: list[FrameEvidence], prior_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """At the first frame's inverse-variance mean position (the prior if none), at rest."""
        stds = [self.params.init_velocity_std_mps, self.params.init_accel_std_mps2][: self.order - 1]
        rest = np.concatenate([np.full(3, s**2) for s in stds])
        for ev in evidence:
            if len(ev.positions_m):
                w = 1.0 / ev.position_var
                z = (ev.positions_m * w).sum(0) / w.sum(0)
                return np.concatenate([z, np.zeros(self.dim - 3)]), np.diag(np.concatenate([1.0 / w.sum(0), rest]))
        return np.concatenate([prior_m, np.zeros(self.dim - 3)]), np.diag(np.concatenate([np.full(3, 100.0), rest]))


def _update_frame(model: _Model, x: np.ndarray, p: np.ndarray, ev: FrameEvidence, pos_scale: np.ndarray,
                  dop_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All of a frame's measurements in one update (diagonal noise, so the same as updating
    them one scalar at a time), variances multiplied by the robust scales."""
    k, d = len(ev.positions_m), len(ev.doppler_mps)
    if k + d == 0:
        return x, p
    h = np.zeros((k, 3, model.dim))
    axes = np.arange(3)
    for order in range(model.order):  # p(t - age) = p - age v + age^2 / 2 a
        h[:, axes, 3 * order + axes] = ((-ev.position_age_s) ** order / factorial(order))[:, None]
    h_dop = np.zeros((d, model.dim))
    h_dop[:, 3:6] = ev.doppler_dir
    hh = np.concatenate([h.reshape(3 * k, model.dim), h_dop])
    z = np.concatenate([ev.positions_m.reshape(-1), ev.doppler_mps])
    r = np.concatenate([(ev.position_var * pos_scale[:, None]).reshape(-1), ev.doppler_var * dop_scale])
    hp = hh @ p  # (m, dim)
    s = hp @ hh.T + np.diag(r)
    gain = np.linalg.solve(s, hp).T  # (dim, m) = P H^T S^-1 (S symmetric)
    x = x + gain @ (z - hh @ x)
    p = p - gain @ hp
    return x, 0.5 * (p + p.T)


def _robust_scales(model: _Model, ev: FrameEvidence, x: np.ndarray, p: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Student-t variance multipliers (>= 1) of a frame's measurements against state (x, p)."""
    nu = model.params.student_t_dof
    res = ev.positions_m - model.predicted_position(x, ev.position_age_s)
    r2 = (res**2 / (ev.position_var + np.diag(p)[:3])).sum(axis=1)
    d_res = ev.doppler_mps - ev.doppler_dir @ x[3:6]
    d_s = ev.doppler_var + np.einsum("ka,ab,kb->k", ev.doppler_dir, p[3:6, 3:6], ev.doppler_dir)
    return np.maximum((nu + r2) / (nu + 3), 1.0), np.maximum((nu + d_res**2 / d_s) / (nu + 1), 1.0)


def _gated(model: _Model, candidates: FrameEvidence, x: np.ndarray, p: np.ndarray) -> FrameEvidence:
    """The candidate positions (and their Doppler) inside the gate of state (x, p)."""
    if not len(candidates.positions_m):
        return FrameEvidence()
    res = candidates.positions_m - model.predicted_position(x, candidates.position_age_s)
    r2 = (res**2 / (candidates.position_var + np.diag(p)[:3])).sum(axis=1)
    keep = r2 <= model.params.gate_chi2
    dop = keep[: len(candidates.doppler_mps)]
    return FrameEvidence(candidates.positions_m[keep], candidates.position_var[keep], candidates.position_age_s[keep],
                         candidates.doppler_mps[dop], candidates.doppler_dir[dop], candidates.doppler_var[dop])


def _forward(model: _Model, steps: tuple[np.ndarray, np.ndarray], evidence: list[FrameEvidence],
             scales: list[tuple[np.ndarray, np.ndarray]], prior_m: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    fs, qs = steps
    n, d = len(fs), model.dim
    x, p = model.initial(evidence, prior_m)
    xs_pred, ps_pred, xs, ps = np.zeros((n, d)), np.zeros((n, d, d)), np.zeros((n, d)), np.zeros((n, d, d))
    for i in range(n):
        if i:
            x, p = fs[i] @ x, fs[i] @ p @ fs[i].T + qs[i]
        xs_pred[i], ps_pred[i] = x, p
        x, p = _update_frame(model, x, p, evidence[i], *scales[i])
        xs[i], ps[i] = x, p
    return xs_pred, ps_pred, xs, ps


def _backward(steps: tuple[np.ndarray, np.ndarray], xs_pred: np.ndarray, ps_pred: np.ndarray, xs: np.ndarray,
              ps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fs = steps[0]
    xs, ps = xs.copy(), ps.copy()
    # every smoother gain at once: G_k = P_k F^T (P_pred_{k+1})^-1 (the filtered covariances do not change)
    gains = np.linalg.solve(ps_pred[1:], fs[1:] @ ps[:-1]).transpose(0, 2, 1)
    for k in range(len(xs) - 2, -1, -1):
        gain = gains[k]
        xs[k] = xs[k] + gain @ (xs[k + 1] - xs_pred[k + 1])
        ps[k] = ps[k] + gain @ (ps[k + 1] - ps_pred[k + 1]) @ gain.T
    return xs, ps


def _result(xs: np.ndarray, ps: np.ndarray, evidence: list[FrameEvidence]) -> Smoothed:
    std = np.sqrt(np.maximum(np.einsum("nii->ni", ps)[:, :3], 0.0))
    return Smoothed(xs[:, :3].copy(), xs[:, 3:6].copy(), std, sum(1 for ev in evidence if ev))


def smooth(stamps_ns: np.ndarray, primary: list[FrameEvidence], candidates: list[FrameEvidence], prior_m: np.ndarray,
           params: SmootherParams, keep_primary: bool = True) -> Smoothed:
    """Offline: robust RTS over the primary evidence, then over the candidates inside the gate
    of that track (plus the primary evidence, unless `keep_primary` is False: then the
    primary only finds the track).

    `candidates[i]` holds raw points of frame i; a candidate's Doppler entries, when present,
    belong to its first positions in the same order (radar points first)."""
    model = _Model(params)
    steps = model.steps(stamps_ns)
    evidence = primary
    scales = [(np.ones(len(ev.positions_m)), np.ones(len(ev.doppler_mps))) for ev in evidence]
    for round_ in range(params.refine_rounds + 1):
        for _ in range(params.robust_iterations):
            xs_pred, ps_pred, xs, ps = _forward(model, steps, evidence, scales, prior_m)
            xs, ps = _backward(steps, xs_pred, ps_pred, xs, ps)
            scales = [_robust_scales(model, ev, xs[i], ps[i]) for i, ev in enumerate(evidence)]
        if round_ == params.refine_rounds:
            break
        evidence = [(p if keep_primary else FrameEvidence()).extended(_gated(model, c, xs[i], ps[i]))
                    for i, (p, c) in enumerate(zip(primary, candidates, strict=True))]
        scales = [_robust_scales(model, ev, xs[i], ps[i]) for i, ev in enumerate(evidence)]
    return _result(xs, ps, evidence)


def filter_causal(stamps_ns: np.ndarray, primary: list[FrameEvidence], candidates: list[FrameEvidence],
                  prior_m: np.ndarray, params: SmootherParams, keep_primary: bool = True) -> Smoothed:
    """Causal: one forward pass. The track starts at the first frame with primary evidence
    and restarts there again after `restart_after_s` without gated evidence; in between each
    frame uses its candidates inside the gate of the prediction (and its primary evidence,
    weighted by its innovation, when `keep_primary`). Uses nothing after the frame it
    estimates."""
    model = _Model(params)
    fs, qs = model.steps(stamps_ns)
    n = len(stamps_ns)
    x, p = model.initial([], prior_m)
    started, last_evidence_ns = False, 0
    xs, ps = np.zeros((n, model.dim)), np.zeros((n, model.dim, model.dim))
    used: list[FrameEvidence] = []
    for i in range(n):
        t_ns = int(stamps_ns[i])
        lost = started and (t_ns - last_evidence_ns) / 1e9 > params.restart_after_s
        if (not started or lost) and len(primary[i].positions_m):
            x, p = model.initial([primary[i]], x[:3] if started else prior_m)
            started, last_evidence_ns = True, t_ns
            ev = primary[i] if keep_primary else FrameEvidence()
        else:
            if i:
                x, p = fs[i] @ x, fs[i] @ p @ fs[i].T + qs[i]
            ev = FrameEvidence()
            if started:
                ev = (primary[i] if keep_primary else FrameEvidence()).extended(_gated(model, candidates[i], x, p))
        if ev:
            x, p = _update_frame(model, x, p, ev, *_robust_scales(model, ev, x, p))
            if len(ev.positions_m):
                last_evidence_ns = t_ns
        xs[i], ps[i] = x, p
        used.append(ev)
    return _result(xs, ps, used)
