# yaml-language-server: $schema=recipe.schema.json
# Two sections of the demo seam, one on good bead (60 mm) and one in the planted gap (80 mm): the recipe of
# the committed recording tests/replay/recordings/gap-at-80mm (regenerate it with the command in
# tests/replay/test_replay_gap_at_80mm.py).
schema_version: 1
name: demo-replay
description: Demo panel, two sections around the planted gap
part:
  id: demo-panel-001
  part2base: [-480.0, -150.0, 0.0, 0.0, 0.0, 1.5707963267948966]
motion: {speed_mm_s: 200, accel_mm_s2: 1200, approach_mm: 20, retract_mm: 20, settle_s: 0.02}
capture: {laser_power_pct: 80, pulse_width_us: 500, strobe_us: 800, fetch: at_waypoint}
measure: {min_confidence: 0.05, max_capture_attempts: 2, frame_timeout_s: 5.0}
beads:
  pu-8x3:
    nominal: {width_mm: 8.0, height_mm: 3.0}
    tolerances:
      width_mm: {min: 6.8, max: 9.2}
      height_mm: {min: 2.4, max: 3.6}
      offset_mm: {min: -1.5, max: 1.5}
seams:
  - id: flange
    bead: pu-8x3
    path: {points: [[0.0, 0.0, 0.0], [80.0, 0.0, 0.0]], pitch_mm: 20, start_offset_mm: 60}
