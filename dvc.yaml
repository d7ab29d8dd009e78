# The pipeline graph. Values live in params.yaml (tracked at leaf keys); paths live here.
stages:
  synth:
    cmd: mmaud-pipe synth data/raw/demo --truth-dir data/world_truth/demo --quiet
    deps:
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/mapping.py
      - pipeline/records.py
      - pipeline/schema.py
      - pipeline/synth
      - pipeline/recording/codec.py
      - pipeline/recording/rosmsg.py
      - stages/__init__.py
      - stages/cli.py
      - stages/executors.py
      - stages/formats/atomic.py
      - stages/formats/bags
      - stages/formats/challenge.py
      - stages/formats/world_truth.py
      - stages/kernels.py
      - stages/params.py
      - stages/progress.py
      - stages/synth.py
    params:
      - synth
    outs:
      - data/raw/demo
      - data/world_truth/demo  # the world's exact truth: read by score only

  extract:
    cmd: mmaud-pipe extract data/raw/demo data/extracted --quiet
    deps:
      - data/raw/demo
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/mapping.py
      - pipeline/recording
      - pipeline/records.py
      - pipeline/schema.py
      - stages/__init__.py
      - stages/cli.py
      - stages/decode.py
      - stages/discover.py
      - stages/executors.py
      - stages/extract.py
      - stages/formats/atomic.py
      - stages/formats/bags
      - stages/formats/challenge.py
      - stages/formats/decoded.py
      - stages/formats/extracted.py
      - stages/kernels.py
      - stages/params.py
      - stages/progress.py
    params:
      - extract.topics
      - extract.required
      - extract.tolerance_ms
      - extract.group_pattern
      - extract.drone_pattern
      - extract.class_ids
      - extract.on_bad_message
      - extract.on_damaged_bag
      - extract.gt_mode
      - extract.gt_max_gap_ms
      - extract.radar_repeat_window_ms
      - extract.radar_repeat_match_m
    outs:
      - data/extracted

  cluster:
    cmd: mmaud-pipe cluster data/extracted data/shards --metrics metrics/cluster.json --quiet
    deps:
      - data/extracted
      - pipeline/cluster
      - pipeline/config.py
      - pipeline/dataset.py
      - pipeline/errors.py
      - pipeline/mapping.py
      - pipeline/padding.py
      - pipeline/records.py
      - pipeline/schema.py
      - pipeline/recording/align.py
      - pipeline/recording/codec.py
      - pipeline/recording/rosmsg.py
      - stages/__init__.py
      - stages/cli.py
      - stages/cluster.py
      - stages/executors.py
      - stages/formats/atomic.py
      - stages/formats/cluster_filter.py
      - stages/formats/decoded.py
      - stages/formats/extracted.py
      - stages/formats/foreground.py
      - stages/formats/shards.py
      - stages/kernels.py
      - stages/params.py
      - stages/progress.py
    params:
      - cluster.lidar_pad
      - cluster.radar_pad
      - cluster.radar_max_range_m
      - cluster.splits
      - cluster.background
      - cluster.hdbscan
      - cluster.tracklets
      - cluster.filter
    outs:
      - data/shards
    metrics:
      - metrics/cluster.json:
          cache: false

  # the test flights clustered causally (past frames only) with the filter the offline stage trained:
  # score's `<estimator>:live` rows, causal end to end; data/shards is not touched
  cluster_live:
    cmd: >-
      mmaud-pipe cluster data/extracted data/shards_live --causal --split test --filter data/shards/filter
      --metrics metrics/cluster_live.json --quiet
    deps:
      - data/extracted
      - data/shards  # its filter/
      - pipeline/cluster
      - pipeline/config.py
      - pipeline/dataset.py
      - pipeline/errors.py
      - pipeline/mapping.py
      - pipeline/padding.py
      - pipeline/records.py
      - pipeline/schema.py
      - pipeline/recording/align.py
      - pipeline/recording/codec.py
      - pipeline/recording/rosmsg.py
      - stages/__init__.py
      - stages/cli.py
      - stages/cluster.py
      - stages/executors.py
      - stages/formats/atomic.py
      - stages/formats/cluster_filter.py
      - stages/formats/decoded.py
      - stages/formats/extracted.py
      - stages/formats/foreground.py
      - stages/formats/shards.py
      - stages/kernels.py
      - stages/params.py
      - stages/progress.py
    params:
      - cluster.lidar_pad
      - cluster.radar_pad
      - cluster.radar_max_range_m
      - cluster.splits
      - cluster.background
      - cluster.hdbscan
      - cluster.tracklets
      - cluster.filter
    outs:
      - data/shards_live
    metrics:
      - metrics/cluster_live.json:
          cache: false

  train:
    foreach: ${train.variants}
    do:
      cmd: mmaud-pipe train data/shards data/models/${key} --variant ${key} --quiet
      deps:
        - data/shards
        - pipeline/config.py
        - pipeline/dataset.py
        - pipeline/errors.py
        - pipeline/learning
        - pipeline/mapping.py
        - pipeline/padding.py
        - pipeline/records.py
        - pipeline/schema.py
        - pipeline/tracking/detections.py
        - pipeline/tracking/evidence.py
        - pipeline/tracking/motion.py
        - pipeline/tracking/smoother.py
        - stages/__init__.py
        - stages/cli.py
        - stages/formats/atomic.py
        - stages/formats/models.py
        - stages/formats/shards.py
        - stages/kernels.py
        - stages/params.py
        - stages/progress.py
        - stages/render/plots.py
        - stages/train.py
      params:
        - train.epochs
        - train.batch_size
        - train.learning_rate
        - train.smooth_l1_beta
        - train.seed
        - train.device
        - train.threads
        - train.validation_split
        - train.scale_m
        - train.dropout
        - train.variants.${key}
      outs:
        - data/models/${key}

  tune:
    cmd: mmaud-pipe tune data/shards data/tuned/score.json --quiet
    deps:
      - data/shards
      - pipeline/config.py
      - pipeline/dataset.py
      - pipeline/errors.py
      - pipeline/mapping.py
      - pipeline/padding.py
      - pipeline/records.py
      - pipeline/schema.py
      - pipeline/tracking
      - pipeline/evaluation/classical.py
      - pipeline/evaluation/methods.py
      - pipeline/evaluation/metrics.py
      - pipeline/evaluation/scoring.py
      - pipeline/evaluation/tuning.py
      - pipeline/learning/model.py
      - stages/__init__.py
      - stages/cli.py
      - stages/formats/atomic.py
      - stages/formats/shards.py
      - stages/kernels.py
      - stages/params.py
      - stages/progress.py
      - stages/tune.py
    params:
      - tune
      - score  # the base values of the settings it does not tune
    outs:
      - data/tuned/score.json:
          cache: false

  score:
    cmd: >-
      mmaud-pipe score data/shards data/models data/score --metrics metrics/score.json --report metrics/score.md
      --plots-dir plots --world-truth data/world_truth/demo --tuned data/tuned/score.json --live data/shards_live
    deps:
      - data/shards
      - data/shards_live
      - data/world_truth/demo
      - data/tuned/score.json
      - data/models/fusion_paper
      - data/models/fusion_rmse
      - data/models/lidar_only
      - data/models/radar_only
      - data/models/drone_type
      - pipeline/cluster/background.py
      - pipeline/config.py
      - pipeline/dataset.py
      - pipeline/errors.py
      - pipeline/evaluation
      - pipeline/learning
      - pipeline/mapping.py
      - pipeline/padding.py
      - pipeline/records.py
      - pipeline/schema.py
      - pipeline/tracking
      - stages/__init__.py
      - stages/cli.py
      - stages/formats/atomic.py
      - stages/formats/models.py
      - stages/formats/predictions.py
      - stages/formats/shards.py
      - stages/formats/tuned.py
      - stages/formats/tum.py
      - stages/formats/world_truth.py
      - stages/kernels.py
      - stages/params.py
      - stages/render/plots.py
      - stages/render/score_markdown.py
      - stages/score.py
    params:
      - score
    outs:
      - data/score
      - plots:
          cache: false
      - metrics/score.md:
          cache: false
    metrics:
      - metrics/score.json:
          cache: false

  report:
    cmd: mmaud-pipe report metrics/score.json metrics/score.md data/score/predictions.parquet metrics/score.html
    deps:
      - metrics/score.json
      - metrics/score.md
      - data/score
      - pipeline/config.py
      - pipeline/dataset.py
      - pipeline/errors.py
      - pipeline/evaluation
      - pipeline/learning/model.py
      - pipeline/mapping.py
      - pipeline/records.py
      - pipeline/schema.py
      - pipeline/tracking
      - stages/__init__.py
      - stages/cli.py
      - stages/formats/atomic.py
      - stages/formats/predictions.py
      - stages/formats/score_page.py
      - stages/kernels.py
      - stages/report.py
    outs:
      - metrics/score.html

plots:
  - training curves:
      template: linear
      x: epoch
      y:
        data/models/fusion_paper/curve.json: val_rmse_m
        data/models/fusion_rmse/curve.json: val_rmse_m
        data/models/lidar_only/curve.json: val_rmse_m
        data/models/radar_only/curve.json: val_rmse_m
