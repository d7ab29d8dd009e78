"""An uncertainty-aware, outlier-robust smoother over per-frame evidence.

State [p, v] (constant velocity, white acceleration) or [p, v, a] (constant acceleration,
white jerk: drones manoeuvre) in x, y, z. Measurements per frame, each with its own
variance: positions (a network's estimate with the variance it predicts, LiDAR cluster
centroids, radar points; a repeated radar point of known age shows p(t - age), with the
motion model's noise over that age added to its variance) and radar Doppler (the radial
velocity u . v, u the unit vector to its radar point). A frame's measurements are applied in
one joint update (diagonal measurement noise: the same as one scalar update at a time), so a
frame may carry any number of them.

Offline (`smooth`): a Kalman filter and an RTS pass, repeated with Student-t weights
(iteratively reweighted: a measurement's variance is multiplied by (nu + r^2) / (nu + d) for
its normalised residual r^2 with d degrees of freedom, so outliers fade instead of pulling
the track); then the raw candidates inside the gate of the smoothed track are used and the
whole is smoothed again. Causal (`track_causal`): the same filter, the candidates gated
against the prediction, a primary estimate (a network's) weighted by its innovation; it
seeds on one candidate and re-seeds when it has had no evidence for a while; no backward
pass, no future. Frames with no
evidence are bridged by the motion model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.config import SmootherParams
from pipeline.tracking.detections import Detections
from pipeline.tracking.motion import MotionModel, taylor_term


@dataclass(frozen=True)
class Smoothed:
    position_m: np.ndarray  # (n, 3)
    velocity_mps: np.ndarray  # (n, 3)
    position_std_m: np.ndarray  # (n, 3) from the covariance
    evidence_frames: int  # frames with at least one measurement used


class _StateSpace:
    """The smoother's full state [p (3), v (3), a (3)][: 3 * order]: the motion model's per-axis
    blocks stacked over x, y, z, the measurement rows of a frame's detections, the initial state."""

    def __init__(self, params: SmootherParams) -> None:
        self.motion = MotionModel(order=params.motion_order, noise=params.process_noise)
        self.order = params.motion_order
        self.dim = 3 * self.order
        self.params = params

    def steps(self, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, dim, dim) transitions and process noises into each frame (the first: identity, 0)."""
        dts = np.concatenate([[0.0], np.diff(np.asarray(stamps_ns, np.int64)) / 1e9])
        fs = np.array([np.kron(self.motion.transition(dt), np.eye(3)) for dt in dts])
        qs = np.array([np.kron(self.motion.process_noise(dt), np.eye(3)) for dt in dts])
        return fs, qs

    def rows(self, ev: Detections) -> np.ndarray:
        """(m, dim) measurement rows of a frame: 3 per position (a point seen `age` ago shows
        p - age v (+ age^2 / 2 a): the first row of the transition over -age), then one per
        Doppler reading (u . v at that age)."""
        k, d = len(ev.positions_m), len(ev.doppler_mps)
        h = np.zeros((k, 3, self.dim))
        axes = np.arange(3)
        for order in range(self.order):
            h[:, axes, 3 * order + axes] = np.asarray(taylor_term(-ev.position_age_s, order))[..., None]
        h_dop = np.zeros((d, self.dim))
        h_dop[:, 3:6] = ev.doppler_dir
        if self.order > 2:  # v(t - age) = v - age a
            h_dop[:, 6:9] = -ev.position_age_s[ev.doppler_of][:, None] * ev.doppler_dir
        return np.concatenate([h.reshape(3 * k, self.dim), h_dop])

    def initial(self, z_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """At rest at z, diffuse: the first measurement then counts once, in its update."""
        stds = [self.params.init_position_std_m, self.params.init_velocity_std_mps,
                self.params.init_accel_std_mps2][: self.order]
        return np.concatenate([z_m, np.zeros(self.dim - 3)]), np.diag(np.repeat(np.square(stds), 3))


def _predict(f: np.ndarray, q: np.ndarray, x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return f @ x, f @ p @ f.T + q


def _noise(model: _StateSpace, ev: Detections, pos_scale: np.ndarray, dop_scale: np.ndarray) -> np.ndarray:
    """(m,) measurement variances: the sensor's (times the robust scale) plus the motion
    model's over each reading's age."""
    pos_age, dop_age = model.motion.age_variance(ev.position_age_s)
    pos = (ev.position_var + pos_age[:, None]) * pos_scale[:, None]
    dop = (ev.doppler_var + dop_age[ev.doppler_of]) * dop_scale
    return np.concatenate([pos.reshape(-1), dop])


def _update_frame(model: _StateSpace, x: np.ndarray, p: np.ndarray, ev: Detections, pos_scale: np.ndarray,
                  dop_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All of a frame's measurements in one update, variances multiplied by the robust scales."""
    if not ev:
        return x, p
    h = model.rows(ev)
    z = np.concatenate([ev.positions_m.reshape(-1), ev.doppler_mps])
    hp = h @ p  # (m, dim)
    s = hp @ h.T + np.diag(_noise(model, ev, pos_scale, dop_scale))
    gain = np.linalg.solve(s, hp).T  # (dim, m) = P H^T S^-1 (S symmetric)
    x = x + gain @ (z - h @ x)
    p = p - gain @ hp
    return x, 0.5 * (p + p.T)


def _normalised_residuals(model: _StateSpace, ev: Detections, x: np.ndarray, p: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Per position (3 dof) and per Doppler reading (1 dof): residual^2 / (H P H^T + R)."""
    k = len(ev.positions_m)
    h = model.rows(ev)
    var = np.einsum("md,de,me->m", h, p, h) + _noise(model, ev, np.ones(k), np.ones(len(ev.doppler_mps)))
    res = np.concatenate([ev.positions_m.reshape(-1), ev.doppler_mps]) - h @ x
    r2 = res**2 / var
    return r2[: 3 * k].reshape(k, 3).sum(axis=1), r2[3 * k :]


def _robust_scales(model: _StateSpace, ev: Detections, x: np.ndarray, p: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Student-t variance multipliers (>= 1) of a frame's measurements against state (x, p)."""
    nu = model.params.student_t_dof
    r2_pos, r2_dop = _normalised_residuals(model, ev, x, p)
    return np.maximum((nu + r2_pos) / (nu + 3), 1.0), np.maximum((nu + r2_dop) / (nu + 1), 1.0)


def _gated(model: _StateSpace, candidates: Detections, x: np.ndarray, p: np.ndarray) -> Detections:
    """The candidate positions (and their Doppler) inside the gate of state (x, p)."""
    if not len(candidates.positions_m):
        return Detections()
    r2_pos, _ = _normalised_residuals(model, candidates, x, p)
    return candidates.only(r2_pos <= model.params.gate_chi2)


def _forward(model: _StateSpace, steps: tuple[np.ndarray, np.ndarray], evidence: list[Detections],
             scales: list[tuple[np.ndarray, np.ndarray]], prior_m: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    fs, qs = steps
    n, d = len(fs), model.dim
    first = next((ev for ev in evidence if len(ev.positions_m)), None)
    x, p = model.initial(first.positions_m[np.argmin(first.position_var.sum(1))] if first is not None else prior_m)
    xs_pred, ps_pred, xs, ps = np.zeros((n, d)), np.zeros((n, d, d)), np.zeros((n, d)), np.zeros((n, d, d))
    for i in range(n):
        if i:
            x, p = _predict(fs[i], qs[i], x, p)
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


def _result(xs: np.ndarray, ps: np.ndarray, evidence: list[Detections]) -> Smoothed:
    std = np.sqrt(np.maximum(np.einsum("nii->ni", ps)[:, :3], 0.0))
    return Smoothed(xs[:, :3].copy(), xs[:, 3:6].copy(), std, sum(1 for ev in evidence if ev))


def smooth(stamps_ns: np.ndarray, primary: list[Detections], candidates: list[Detections], prior_m: np.ndarray,
           params: SmootherParams, keep_primary: bool = True) -> Smoothed:
    """Offline: robust RTS over the primary evidence, then over the candidates inside the gate
    of that track (plus the primary evidence, unless `keep_primary` is False: then the
    primary only finds the track).

    `candidates[i]` holds raw points of frame i (Doppler readings tied to their positions)."""
    model = _StateSpace(params)
    steps = model.steps(stamps_ns)

    def robust(evidence: list[Detections], scales: list[tuple[np.ndarray, np.ndarray]]
               ) -> tuple[np.ndarray, np.ndarray]:
        """Filter + RTS, reweighted `robust_iterations` times."""
        xs_pred, ps_pred, xs, ps = _forward(model, steps, evidence, scales, prior_m)
        xs, ps = _backward(steps, xs_pred, ps_pred, xs, ps)
        for _ in range(params.robust_iterations - 1):
            scales = [_robust_scales(model, ev, xs[i], ps[i]) for i, ev in enumerate(evidence)]
            xs_pred, ps_pred, xs, ps = _forward(model, steps, evidence, scales, prior_m)
            xs, ps = _backward(steps, xs_pred, ps_pred, xs, ps)
        return xs, ps

    evidence = primary
    xs, ps = robust(evidence, [(np.ones(len(ev.positions_m)), np.ones(len(ev.doppler_mps))) for ev in evidence])
    for _ in range(params.refine_rounds):  # the candidates inside the gate of the last track
        evidence = [(p if keep_primary else Detections()).extended(_gated(model, c, xs[i], ps[i]))
                    for i, (p, c) in enumerate(zip(primary, candidates, strict=True))]
        xs, ps = robust(evidence, [_robust_scales(model, ev, xs[i], ps[i]) for i, ev in enumerate(evidence)])
    return _result(xs, ps, evidence)


def _seed(ev: Detections) -> Detections:
    """One measurement to start a track on: the frame's most precise position (a kept cluster
    before the Avia median before a radar point; the first of equals: the most drone-like)."""
    j = int(np.argmin(ev.position_var.sum(axis=1)))
    return ev.only(np.arange(len(ev.positions_m)) == j)


def track_causal(stamps_ns: np.ndarray, primary: list[Detections], candidates: list[Detections],
                  prior_m: np.ndarray, params: SmootherParams, keep_primary: bool = True) -> Smoothed:
    """Causal: one forward pass. The track seeds on one measurement of the first frame with
    primary evidence; it re-seeds the same way after `restart_after_s` without evidence (not on a
    high normalised innovation: docs/EVALUATION.md says why). In between, each frame uses its
    candidates inside the gate of the prediction, and its primary evidence (weighted by its
    innovation) when `keep_primary`. Uses nothing after the frame it estimates."""
    model = _StateSpace(params)
    fs, qs = model.steps(stamps_ns)
    n = len(stamps_ns)
    x, p = model.initial(prior_m)
    started, last_evidence_ns = False, 0
    xs, ps = np.zeros((n, model.dim)), np.zeros((n, model.dim, model.dim))
    used: list[Detections] = []
    for i in range(n):
        t_ns = int(stamps_ns[i])
        if i:
            x, p = _predict(fs[i], qs[i], x, p)
        stale = started and (t_ns - last_evidence_ns) / 1e9 > params.restart_after_s
        ev = Detections()
        if (not started or stale) and len(primary[i].positions_m):
            ev = _seed(primary[i])
            x, p = model.initial(ev.positions_m[0])
            started = True
        elif started:
            ev = (primary[i] if keep_primary else Detections()).extended(_gated(model, candidates[i], x, p))
        if ev:
            x, p = _update_frame(model, x, p, ev, *_robust_scales(model, ev, x, p))
            if len(ev.positions_m):
                last_evidence_ns = t_ns
        xs[i], ps[i] = x, p
        used.append(ev)
    return _result(xs, ps, used)
