"""Classical estimation over time, in the words of the field's libraries (Stone Soup):

- detection: one frame's measurements, a position with its per-axis variance (and radar Doppler),
  in one record, `detections.Detections`, for every tracker; `evidence` builds them from a batch.
- motion model: constant velocity or constant acceleration per axis (transition, process noise,
  integer powers as multiplications), `motion.MotionModel`, the one model of all three trackers.
- predictor / updater: per axis for the Kalman baseline (`kalman.predict`, `kalman.update`,
  `kalman.rts_smooth`); over the stacked x, y, z state for the robust smoother and the causal
  tracker (`smoother._predict`, `smoother._update_frame`, gating in `smoother._gated`).
- track: an estimated trajectory of one sequence: the Kalman baseline's, with M-of-N
  confirmation and re-seeding (`baseline.track` -> `TrackEstimate`); the robust smoother's and
  the causal tracker's (`smoother.smooth`, `smoother.track_causal` -> `Smoothed`); gap filling
  and post-processing of a per-frame track (`postprocess`).
- multi-target tracking: several tracks at once with an initiator (M of N), a deleter (coast
  limit), global-nearest-neighbour data association, a stationary-clutter memory and a drone
  score per track; offline a global association (Viterbi over the tracks) under the robust
  smoother (`multi_target.track_drone` -> `MultiTargetResult`).
"""
