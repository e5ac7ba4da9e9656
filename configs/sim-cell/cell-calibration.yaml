# Cell config of the simulated calibration cell: cell.yaml with the world swapped for
# world-calibration.yaml (a ChArUco board in view at the start pose, no panel). Used by
# `station calibrate hand-eye --config configs/sim-cell/cell-calibration.yaml --board charuco:8x6:5:3.75 --sim`.
schema_version: 1
name: sim-cell-calibration
devices:
  robot:
    backend: ur
    params: {host: 127.0.0.1, model: ur5e, frequency_hz: 500.0}
  io_board:
    backend: serial
    params: {url: "socket://127.0.0.1:9", timeout_s: 0.3, max_attempts: 3, heartbeat_ms: 100, watchdog_ms: 500}
  camera:
    backend: net
    params: {url: "tcp://127.0.0.1:9", timeout_s: 5.0}
robot:
  model: ur5e
  tcp2flange: [0, 0, 0, 0, 0, 0]   # zero TCP: the hand-eye cam2tcp is relative to the flange
calibration:
  stereo: stereo.yaml              # written by the optics simulator: the rig's true calibration
  hand_eye: hand_eye.yaml
limits:
  workspace_min_mm: [-850, -700, -50]
  workspace_max_mm: [200, 700, 800]
  max_speed_mm_s: 250
  max_accel_mm_s2: 1500
view:                              # where the seam sits in the left camera frame (the rig design)
  point_cam_mm: [0.0, 0.0, 200.0]  # the laser line at the 200 mm stand-off, on the left optical axis
  seam_direction_cam: [0.0, 0.95105652, 0.30901699]   # the laser plane normal (cameras tilted 18 deg)
  surface_normal_cam: [0.0, 0.30901699, -0.95105652]  # towards the head, along the central laser ray
measure:
  queue_size: 4
  model_dir: null                  # the shipped models (station/measure/models)
  params: {method: ours}
  capture_overhead_s: 0.03
outputs: {part_ok: part_ok, part_nok: part_nok, busy: busy}
simulator:
  module: simulators.cell
  args: [--world, world-calibration.yaml]
  start_timeout_s: 90
