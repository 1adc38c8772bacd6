# The camera-geometry sweep of benchmarks/stop_sweep.py: one row per braking scene.
# Each row becomes a params mapping through lib.simulate.sweep.scene_params (camera distance and
# stop-line position solved so that a car at the stop is `stop_px` tall with its approach in view).
#   height_m, focal_px, yaw_deg, roll_deg: the camera (yaw 0 = looking along the travel direction,
#     cars drive away; 90 = perpendicular; > 90 = cars come towards the camera)
#   resolution [w, h]; fps (fractional allowed) and drop (probability of a dropped frame)
#   stop_px: box height (px) of a car standing at the stop line (25 = far, 150 = near)
#   beside: none | stop (a second lane where vehicles stop side by side) | traffic (moving
#     vehicles pass in the lane beside the stops)
#   law: constant | ramp (deceleration builds up at 3-8 m/s^3) | ease (the driver eases off over
#     the last 0.6-1.5 s to 30-70 % of the level) | ramp_ease
#   seed: the scene's random stream
defaults:
  approach_s: 2.0          # time in view before the onset at the highest approach speed, s
  lane_width_m: 3.5
  road_length_m: 400.0
  noise: {sensor_sigma: 2.0, blur_px: 0.0, click_sigma_px: 0.5, gnss_sigma_m: 0.015,
          gnss_clock_offset_s: 0.0, crf: 20}
  braking_study: {n: 12, decel_mean_ms2: 3.0, decel_sd_ms2: 0.4, v0_kmh: [35, 55], lane: 0,
                  start_s: -6.0, stop_gap_m: 1.0, wait_s: [1.0, 2.5], accel_ms2: [2.0, 3.0],
                  min_gap_m: 6.0, cruise_before_s: 2.5, opposite_per_min: 4.0,
                  cross_per_min: 0.0, traffic_v_kmh: [35, 55], van_share: 0.1, bus_share: 0.03}
scenes:
  - {name: sweep-01, height_m: 6,  focal_px: 700,  yaw_deg: 150, resolution: [1280, 720],  stop_px: 120, fps: 25,    drop: 0.00, beside: none,    law: constant,  seed: 1201}
  - {name: sweep-02, height_m: 8,  focal_px: 1000, yaw_deg: 10,  resolution: [1920, 1080], stop_px: 38,  fps: 29.97, drop: 0.03, beside: none,    law: ramp,      seed: 1202}
  - {name: sweep-03, height_m: 10, focal_px: 1200, yaw_deg: 30,  resolution: [1920, 1080], stop_px: 30,  fps: 30,    drop: 0.01, beside: stop,    law: ease,      seed: 1203}
  - {name: sweep-04, height_m: 8, focal_px: 900,  yaw_deg: 145,  resolution: [1280, 720],  stop_px: 60,  fps: 50,    drop: 0.05, beside: none,    law: ramp_ease, seed: 1204, roll_deg: 3}
  - {name: sweep-05, height_m: 15, focal_px: 1500, yaw_deg: 60,  resolution: [1920, 1080], stop_px: 35,  fps: 25,    drop: 0.02, beside: traffic, law: constant,  seed: 1205}
  - {name: sweep-06, height_m: 18, focal_px: 800,  yaw_deg: 75,  resolution: [1280, 720],  stop_px: 40,  fps: 29.97, drop: 0.00, beside: none,    law: ease,      seed: 1206}
  - {name: sweep-07, height_m: 20, focal_px: 1800, yaw_deg: 90,  resolution: [1920, 1080], stop_px: 28,  fps: 30,    drop: 0.03, beside: none,    law: ramp,      seed: 1207}
  - {name: sweep-08, height_m: 25, focal_px: 1100, yaw_deg: 120, resolution: [1920, 1080], stop_px: 80,  fps: 50,    drop: 0.01, beside: stop,    law: ramp_ease, seed: 1208}
  - {name: sweep-09, height_m: 6,  focal_px: 1600, yaw_deg: 20,  resolution: [1920, 1080], stop_px: 30,  fps: 25,    drop: 0.05, beside: none,    law: ease,      seed: 1209, roll_deg: -2}
  - {name: sweep-10, height_m: 8,  focal_px: 600,  yaw_deg: 135, resolution: [1280, 720],  stop_px: 100, fps: 30,    drop: 0.02, beside: traffic, law: ramp,      seed: 1210}
  - {name: sweep-11, height_m: 10, focal_px: 1400, yaw_deg: 90,  resolution: [1920, 1080], stop_px: 40,  fps: 29.97, drop: 0.01, beside: none,    law: constant,  seed: 1211}
  - {name: sweep-12, height_m: 12, focal_px: 1800, yaw_deg: 0,   resolution: [1920, 1080], stop_px: 55,  fps: 25,    drop: 0.03, beside: stop,    law: ramp_ease, seed: 1212}
  - {name: sweep-13, height_m: 15, focal_px: 700,  yaw_deg: 160, resolution: [1280, 720],  stop_px: 150, fps: 50,    drop: 0.00, beside: none,    law: ease,      seed: 1213}
  - {name: sweep-14, height_m: 10, focal_px: 1300, yaw_deg: 160,  resolution: [1920, 1080], stop_px: 70,  fps: 30,    drop: 0.05, beside: none,    law: ramp,      seed: 1214, roll_deg: 4}
  - {name: sweep-15, height_m: 20, focal_px: 1000, yaw_deg: 60,  resolution: [1920, 1080], stop_px: 25,  fps: 29.97, drop: 0.02, beside: stop,    law: constant,  seed: 1215}
  - {name: sweep-16, height_m: 25, focal_px: 1600, yaw_deg: 45,  resolution: [1920, 1080], stop_px: 45,  fps: 25,    drop: 0.01, beside: none,    law: ramp_ease, seed: 1216}
  - {name: sweep-17, height_m: 7,  focal_px: 900,  yaw_deg: 80,  resolution: [1280, 720],  stop_px: 35,  fps: 50,    drop: 0.03, beside: traffic, law: ramp,      seed: 1217}
  - {name: sweep-18, height_m: 9,  focal_px: 1700, yaw_deg: 170, resolution: [1920, 1080], stop_px: 130, fps: 29.97, drop: 0.05, beside: stop,    law: constant,  seed: 1218}
  - {name: sweep-19, height_m: 11, focal_px: 1100, yaw_deg: 15,  resolution: [1280, 720],  stop_px: 30,  fps: 30,    drop: 0.00, beside: none,    law: ease,      seed: 1219}
  - {name: sweep-20, height_m: 14, focal_px: 600,  yaw_deg: 100, resolution: [1280, 720],  stop_px: 45,  fps: 25,    drop: 0.04, beside: stop,    law: ramp_ease, seed: 1220, roll_deg: -3}
  - {name: sweep-21, height_m: 16, focal_px: 1200, yaw_deg: 140, resolution: [1920, 1080], stop_px: 60,  fps: 29.97, drop: 0.01, beside: none,    law: ramp,      seed: 1221}
  - {name: sweep-22, height_m: 22, focal_px: 800,  yaw_deg: 50,  resolution: [1280, 720],  stop_px: 35,  fps: 30,    drop: 0.02, beside: traffic, law: constant,  seed: 1222}
  - {name: sweep-23, height_m: 12, focal_px: 1500, yaw_deg: 165,  resolution: [1920, 1080], stop_px: 110, fps: 50,    drop: 0.03, beside: stop,    law: ease,      seed: 1223}
  - {name: sweep-24, height_m: 13, focal_px: 1000, yaw_deg: 65,  resolution: [1920, 1080], stop_px: 40,  fps: 25,    drop: 0.00, beside: none,    law: ramp,      seed: 1224}
