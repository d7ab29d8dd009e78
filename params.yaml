# Values for every stage. Paths live in dvc.yaml; DVC tracks these at leaf keys.
synth:
  preset: demo
  seed: 0
  format: ros1
  compression: lz4  # MMAUD's bags are bz2 (the default, tested); bz2 was 2/3 of synth's CPU at real density
  duration_s: null  # null: the preset's flight length (demo 60 s, full 180 s)
  short_draws: 4  # demo: draws of the twelve short flights (every type near, mid, far), 0-4
  # topics / types / class_ids may be overridden here, e.g.
  # topics: {mid360: /livox/lidar, avia: /livox/avia, radar: /radar_enhanced_pcl, gt: /leica/point/relative}

extract:
  # modality -> topic; leave a modality out (or null) to detect it by message type.
  topics:
    mid360: /livox/lidar
    avia: /livox/avia
    radar: /radar_enhanced_pcl
    gt: /leica/point/relative
  required: [mid360]
  tolerance_ms: {avia: 50.0, radar: 70.0, gt: 100.0}
  group_pattern: '^(?P<sequence>.+?)(?:_gt|_groundtruth|_leica|_sensors)?$'
  drone_pattern: '(?i)(mavic2|mavic3|phantom4|avata|m300|m30)'
  class_ids: {mavic2: 0, mavic3: 1, phantom4: 2, avata: 3, m300: 4}
  on_bad_message: error
  on_damaged_bag: error  # or salvage (--salvage): keep the intact chunks of a truncated or damaged bag
  gt_mode: interpolate  # or nearest (within tolerance_ms.gt)
  gt_max_gap_ms: 250.0
  radar_repeat_window_ms: 1500.0  # the radar repeats past points ~1 s, jittered: a point within
  radar_repeat_match_m: 0.2  # this of one seen up to the window before is its repeat (0: exact copies only)
  workers: 2  # chunk-aligned slices per bag decoded in parallel
  sequences_in_flight: 2  # sequences decoding or aligning at once (the next decodes while the last one writes)
  executor: local  # or ray (--executor ray; pip install 'mmaud-pipe[ray]')
  ray_address: null  # executor ray: an existing cluster ("auto" on a node of it); null: RAY_ADDRESS, else a new local Ray

cluster:
  lidar_pad: 64
  radar_pad: 32
  radar_max_range_m: 80.0
  # true: past frames only (background map from earlier windows, LSTM filter over track prefixes),
  # so trackers over the shards are live-capable (`yes`); false: the paper's look-ahead form
  causal: false
  # split -> drone types or sequence-name globs, first match wins; val = held-out training flight(s);
  # types = the short second-day flights, for the drone-type classifier only
  splits: {types: ['2023-08-25-*'], val: [2023-08-24-13-26-37_mavic3, 2023-08-24-15-20-31_phantom4],
           train: [mavic2, mavic3, phantom4],
           test: [m300]}
  workers: 2
  executor: local
  ray_address: null
  background: {voxel_m: 0.5, window_frames: 20, static_min_fraction: 0.5, static_min_windows: 3,
               ground_z_m: -1.5, ground_margin_m: 0.3, max_range_m: 90.0, compact_m: 2.5, enabled: true}
  hdbscan: {min_cluster_size: 3, min_samples: 2, cluster_selection_epsilon_m: 0.5, allow_single_cluster: true}
  tracklets: {block_frames: 20, gate_m: 1.0, max_speed_mps: 12.0, max_gap_frames: 2, label_distance_m: 1.5}
  # also_train_on: flights outside the training split the filter learns from too. Measured with the short
  # second-day flights the classifier trains on ('2023-08-25-09-*', '2023-08-25-1[0-2]-*'; the training split's
  # drones are all 2-5 m out, of the small types): held-out second-day F1 0.61 -> 0.74, the test frames whose
  # drone cluster is kept 408 -> 764 of 808; but it also keeps a cluster at the walking person's height moving
  # to and fro 1-5 m from the rig (p 0.6-1.0), and where the drone forms no cluster the multi-target tracker
  # follows it: validation 13-26-37 0.58 -> 20.4 m, training 13-48-03 3.5 -> 32.3 m (neither recovered by
  # weight_probability 0.2 or 0, height_full_m 4, min_drone_score 0.3): not adopted. Only their passes at range
  # ('2023-08-25-*-[1245]0-00_*', no close hovers): held-out F1 0.78, validation F1 0.39 -> 0.80, 13-26-37 back
  # to 0.58 m, but validation 15-20-31 7.85 -> 18.63 m and training 11-14-40 12.52 -> 16.02 m: not adopted either
  # position: the centroid as the paper's x, y, z (xyz) or as horizontal range and height (range_height:
  # blind to azimuth). range_height measured on the demo's training and validation flights: validation F1
  # 0.39 -> 0.74, the second-day flights' held-out F1 0.61 -> 0.63, their drone-cluster frames kept by the
  # filter 358 -> 487 of 549 (the classifier's training flights; four seeds: 340-378 -> 487-513); but it keeps
  # the walking person 1-3 m from the rig at the rig's height as well, and where the drone forms no cluster the
  # multi-target smoother follows it: validation 13-26-37 0.58 -> 13.18 m, training 13-48-03 3.53 -> 15.47 m;
  # pooled over the training and validation flights (tuned settings) multi_target:tracker 8.55 -> 9.62 m,
  # :smoother 4.35 -> 8.13 m (before the Avia-count and pad fixes, keep_threshold 0.8: 9.81 / 8.09; hidden_size 8:
  # 11.21 / 10.23): not adopted
  filter: {hidden_size: 32, num_layers: 1, epochs: 40, batch_size: 64, learning_rate: 0.003,
           keep_threshold: 0.5, seed: 0, also_train_on: [], position: xyz}

train:
  epochs: 30
  batch_size: 32
  learning_rate: 0.001
  smooth_l1_beta: 1.0
  seed: 0
  device: cpu
  threads: 2
  validation_split: val  # held-out flights; the epoch with the lowest RMSE on them is kept
  scale_m: 5.0
  dropout: 0.1
  variants:
    fusion_paper: {attention: paper, modalities: fusion, loss: smooth_l1}
    fusion_rmse: {attention: paper, modalities: fusion, loss: rmse}
    lidar_only: {modalities: lidar, loss: smooth_l1}
    radar_only: {modalities: radar, loss: smooth_l1}
    # the drone-type classifier: held-out flights, every type on both sides (not the trajectories' split):
    # trained on one long flight per type and the short flights' first two draws (09:00-12:50),
    # tested on the other long flights of the types and the last two draws (13:00-16:50)
    drone_type:
      classifier:
        train_flights: [2023-08-24-11-14-40_mavic2, 2023-08-24-11-31-05_mavic3, 2023-08-24-11-52-17_phantom4,
                        2023-08-24-12-20-44_m300, '2023-08-25-09-*', '2023-08-25-1[0-2]-*']
        test_flights: [2023-08-24-13-05-12_mavic2, 2023-08-24-13-26-37_mavic3, 2023-08-24-13-48-03_phantom4,
                       2023-08-24-14-10-55_m300, 2023-08-24-14-33-21_m300, '2023-08-25-1[3-6]-*']
  # Trained only when asked for (`mmaud-pipe train data/shards data/models/<name> --variant <name>`;
  # `score` then scores every model it finds in data/models): beyond the paper's rows, and none beat
  # its own anchor or baseline, on the half-density world (2360fe1) nor on the real-density one
  # (fusion_token, fusion_nll: metrics/score.md at 0cbb104); together 62 % of the
  # demo's training time on an AMD EPYC (BENCHMARKS.md).
  on_request:
    # a learned correction of the LiDAR candidates (kept clusters, Avia median) toward the prism, applied before the
    # multi-target tracker (depth_correction:smoother / :tracker against multi_target:*); seconds on one core.
    # On request since it beat neither anchor by interval (0.83 [0.22, 1.40] vs 0.83 [0.25, 1.39] m; median
    # 0.18 vs 0.23 m: metrics/score.md at aad9f77) and stands for no paper row (issue 35 item 4)
    depth_correction: {epochs: 200, batch_size: 256, learning_rate: 0.003, threads: 1,
                       depth_correction: {hidden_size: 8}}
    # the paper's fusion with a non-degenerate attention over the other modality's point tokens
    fusion_token: {attention: token, modalities: fusion, loss: smooth_l1}
    # beyond the paper: radar Doppler and point age as inputs, a per-axis uncertainty head, and
    # only the anchor's range and elevation (nothing to memorise the training flights by)
    fusion_nll: &fusion_nll {attention: token, modalities: fusion, loss: smooth_l1, radar_motion: true,
                             uncertainty: true, reference_input: range,
                             target_within_m: 1.5, selection: median}  # docs/EVALUATION.md: which epoch
    # the headline variant trained again with another seed: how much training alone moves its figures
    fusion_nll_seed1: {<<: *fusion_nll, seed: 1}
    # learned temporal models: a GRU over per-frame encoders centred on the classical track;
    # small, dropout and random turns about the vertical: five training flights are few
    temporal_offline: {modalities: fusion, radar_motion: true, width: 64, learning_rate: 0.002, dropout: 0.3,
                       augment_yaw: true, temporal: {bidirectional: true, hidden_size: 32}}
    temporal_causal: {modalities: fusion, radar_motion: true, width: 64, learning_rate: 0.002, dropout: 0.3,
                      augment_yaw: true, temporal: {bidirectional: false, hidden_size: 32}}
    # learned association: a self-attention scorer of the frame's candidates (radar points with age and
    # Doppler, kept clusters with the LSTM probability, the Avia median) as the drone or not, whose
    # probabilities weight the smoother's and the causal tracker's candidates; the LSTM filter is its baseline
    association: {epochs: 20, learning_rate: 0.002, association: {within_m: 1.0}}

score:
  main: fusion_paper  # the paper's fusion (Table 2)
  loss_ablation: fusion_rmse  # trained with the RMSE loss (Table 3)
  ablations: [fusion_paper, fusion_token, lidar_only, radar_only]  # the report's attention / modality table
  split: test
  outlier_jump_m: 2.0
  smoothing_window: 5
  track_loss_m: 2.0
  gospa_cutoff_m: 2.0  # GOSPA's c (order 2, alpha 2); beyond it a frame is on a wrong object
  kalman: {accel_noise_mps2: 2.0, cluster_noise_m: 0.3, avia_noise_m: 0.5, gate_chi2: 11.34,
           init_velocity_std_mps: 3.0, confirm_hits: 3, confirm_frames: 5, max_coast_s: 2.0,
           nis_window: 10, nis_max: 3.0, avia_only_max_s: 1.0}
  # several tracks at once over the candidates (multi_target:tracker / :smoother); the drone score is a
  # weighted sum of per-track features in [0, 1]; set by hand on the synthetic test cases, not tuned, but for
  # min_drone_score and avia_probability: params.yaml's values before `tune` chooses them (tune.grid,
  # data/tuned/score.json)
  # velocity_decay_s: the tracks' velocity decays with this time constant (a coasting track comes to rest
  # near where it was last seen): MMAUD.md's real V1 flights, median speed / median acceleration =
  # 0.69/0.32 (M300), 0.35/0.17, 0.83/0.32, 0.71/0.31, 0.41/0.22 = 1.9-2.6 s; not tuned
  multi_target: {process_noise_mps2: 2.0, velocity_decay_s: 2.0, init_velocity_std_mps: 3.0, gate_chi2: 11.34,
                 radar_group_m: 1.0, radar_max_age_s: 0.3, confirm_hits: 3, confirm_frames: 5, max_coast_s: 4.0,
                 max_tracks: 64, stationary_radius_m: 0.5, stationary_min_s: 2.0, ground_z_m: -1.5,
                 weight_probability: 0.4, weight_cluster: 0.3, weight_persistence: 0.2, weight_height: 0.05,
                 weight_motion: 0.05, persistence_updates: 30, height_full_m: 2.0, motion_full_m: 2.0,
                 min_drone_score: 0.15, switch_margin: 0.1, switch_cost: 2.0, avia_probability: 0.0,
                 # causal: a chosen track unseen this long yields the drone to one re-confirmed (confirm_hits
                 # updates) since it was last seen (twice the M-of-N window: it no longer has the evidence
                 # that confirmed it); by hand on the synthetic cases (tests/test_multi_target.py), not on
                 # any flight
                 choice_max_coast_s: 1.0}
  bootstrap: {block_s: 2.0, replicates: 1000, seed: 0}
  classifier_flights: null  # null: the classifier's own test flights (scripts/replicate.sh scores '*')
  pools:  # test flights scored alone beside the whole pool (score.json `pools`, score.md)
    # the paper tested on one V1 rooftop flight of an M300 (ranges under ~30 m): the demo's rooftop M300 test flights
    paper_conditions: ["2023-08-24-12-20-44_m300", "2023-08-24-15-41-07_m300", "2023-08-24-16-02-44_m300",
                       "2023-08-24-16-20-19_m300", "2023-08-24-17-15-08_m300"]

tune:  # score's estimator settings, chosen by code on these flights (never the test split): data/tuned/score.json
  splits: [train, val]
  passes: 2
  grid:
    smoother.process_noise: [2.0, 4.0, 8.0, 16.0]  # m/s^2 (white acceleration)
    tracker.process_noise: [2.0, 4.0, 8.0, 16.0]
    tracker.restart_after_s: [1.0, 2.0, 4.0]
    tracker.gate_chi2: [7.81, 11.34, 16.27]  # chi-square, 3 dof: 95, 99, 99.9 %
    kalman.accel_noise_mps2: [0.5, 1.0, 2.0, 4.0]
    kalman.max_coast_s: [1.0, 2.0, 4.0]
    # the least drone score a track needs to be the drone (offline also the reward of "no track"): on the
    # training and validation flights where the drone forms no cluster the tracker otherwise takes one that is not
    multi_target.min_drone_score: [0.15, 0.3, 0.45, 0.6]
    # the drone probability an Avia update carries (the Avia has no LSTM filter): 0 left a track the Avia and
    # the radar see at most 0.6 of a drone score, so a bar above ~0.45 drops it
    multi_target.avia_probability: [0.0, 0.5, 1.0]

predict:  # new recordings in, trajectories out (`mmaud-pipe predict`); estimators as under score
  method: multi_target:smoother
  classifier: drone_type
  split: null  # every sequence of the shards
