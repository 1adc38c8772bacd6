# smoke-chunked: the smoke crossing cut into 6 s chunks (video.chunk_s), so that the chunk jobs
# (detect_chunk, track_chunk) and the stitching run on a tiny clip, e.g. under profiles/slurm
crossing: smoke-chunked
clips: [cam1]
description: 'smoke crossing in 6 s chunks: 16 s, two braking-to-stop cars (synthetic, lib.simulate)'
scene:
  name: smoke-chunked
  seed: 7
  duration_s: 16
  fps: 25
  resolution: [640, 360]
  camera: {height_m: 26.0, distance_m: 18.0, yaw_deg: 112.0, pitch_deg: null, focal_px: 280.0, k1: 0.0}
  road: {length_m: 200.0, lanes_per_direction: 1, lane_width_m: 3.5, sidewalk_m: 3.0, zebra_x_m: 23.5,
    stop_line_x_m: 20.5, cross_x_m: null, n_markers: 8}
  vehicles: []
  braking_study:
    n: 2
    decel_mean_ms2: 2.89
    decel_sd_ms2: 0.22
    v0_kmh: [40, 45]
    lane: 0
    start_s: -1.0
    stop_gap_m: 1.0
    wait_s: [0.5, 0.8]
    accel_ms2: [2.5, 3.0]
    min_gap_m: 3.0
    cruise_before_s: 2.0
    opposite_per_min: 0.0
    other_lane_per_min: 0.0
    cross_per_min: 0.0
calibration: {points_file: calibration/points.csv, world: xy, n_monte_carlo: 50}
sweep:
  grid:
    rts:
      jerk_ms3: [1.0]
      robust_jerk: [2.0]
video: {chunk_s: 6.0, overlap_s: 2.0, warmup_s: 2.0}
