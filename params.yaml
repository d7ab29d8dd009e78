# Values for every stage. Paths live in dvc.yaml; DVC tracks these at leaf keys.
synth:
  preset: demo
  seed: 0
  format: ros1
  compression: bz2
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
  workers: 2
