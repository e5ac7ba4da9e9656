# yaml-language-server: $schema=recipe.schema.json
# Demo recipe for the simulated cell (configs/sim-cell): one straight seam on the demo panel, a section
# every 10 mm from 10 to 290 mm. The world (configs/sim-cell/world.yaml) has a gap, a neck and an offset.
schema_version: 1
name: demo-panel
description: Door panel flange seam, white PU bead 8 x 3 mm
part:
  id: demo-panel-001
  part2base: [-480.0, -150.0, 0.0, 0.0, 0.0, 1.5707963267948966]   # mm, rotation vector (rad)
motion:
  speed_mm_s: 150
  accel_mm_s2: 1000
  approach_mm: 40
  retract_mm: 40
  settle_s: 0.05
capture:
  laser_power_pct: 80
  pulse_width_us: 500
  strobe_us: 800
  fetch: deferred        # move on right after the exposure; the frames are fetched while the arm moves
measure:
  min_confidence: 0.05
  max_capture_attempts: 2
  frame_timeout_s: 3.0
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
    normal: [0.0, 0.0, 1.0]
    path:
      points: [[0.0, 0.0, 0.0], [290.0, 0.0, 0.0]]
      pitch_mm: 10
      start_offset_mm: 10
