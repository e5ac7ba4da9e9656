format: glue-station-recording
format_version: 1
started_at: '2026-12-14T04:12:49.992+00:00'
run_id: 3
recipe:
  source: recipes/demo-replay.yaml
  sha256: e8231b216ea5379a4fe4b38f5d0b6525cab9939a95d36ba236eb64dec12112e7
  text: "# yaml-language-server: $schema=recipe.schema.json\n# Two sections of the\
    \ demo seam, one on good bead (60 mm) and one in the planted gap (80 mm): the\
    \ recipe of\n# the committed recording tests/replay/recordings/gap-at-80mm (regenerate\
    \ it with the command in\n# tests/replay/test_replay_gap_at_80mm.py).\nschema_version:\
    \ 1\nname: demo-replay\ndescription: Demo panel, two sections around the planted\
    \ gap\npart:\n  id: demo-panel-001\n  part2base: [-480.0, -150.0, 0.0, 0.0, 0.0,\
    \ 1.5707963267948966]\nmotion: {speed_mm_s: 200, accel_mm_s2: 1200, approach_mm:\
    \ 20, retract_mm: 20, settle_s: 0.02}\ncapture: {laser_power_pct: 80, pulse_width_us:\
    \ 500, strobe_us: 800, fetch: at_waypoint}\nmeasure: {min_confidence: 0.05, max_capture_attempts:\
    \ 2, frame_timeout_s: 5.0}\nbeads:\n  pu-8x3:\n    nominal: {width_mm: 8.0, height_mm:\
    \ 3.0}\n    tolerances:\n      width_mm: {min: 6.8, max: 9.2}\n      height_mm:\
    \ {min: 2.4, max: 3.6}\n      offset_mm: {min: -1.5, max: 1.5}\nseams:\n  - id:\
    \ flange\n    bead: pu-8x3\n    path: {points: [[0.0, 0.0, 0.0], [80.0, 0.0, 0.0]],\
    \ pitch_mm: 20, start_offset_mm: 60}\n"
config:
  file: configs/sim-cell/cell.yaml
  config:
    schema_version: 1
    name: sim-cell
    devices:
      robot:
        backend: ur
        params:
          host: 127.0.6.46
          model: ur5e
          frequency_hz: 500.0
      io_board:
        backend: serial
        params:
          url: socket://127.0.0.1:43369
          timeout_s: 0.3
          max_attempts: 3
          heartbeat_ms: 100
          watchdog_ms: 500
      camera:
        backend: net
        params:
          url: tcp://127.0.0.1:34903
          timeout_s: 5.0
    robot:
      model: ur5e
      tcp2flange:
      - 0
      - 0
      - 0
      - 0
      - 0
      - 0
    calibration:
      stereo: stereo.yaml
      hand_eye: hand_eye.yaml
    limits:
      workspace_min_mm:
      - -850
      - -700
      - -50
      workspace_max_mm:
      - 200
      - 700
      - 800
      max_speed_mm_s: 250
      max_accel_mm_s2: 1500
    view:
      point_cam_mm:
      - 0.0
      - 0.0
      - 200.0
      seam_direction_cam:
      - 0.0
      - 0.95105652
      - 0.30901699
      surface_normal_cam:
      - 0.0
      - 0.30901699
      - -0.95105652
    measure:
      queue_size: 4
      model_dir: null
      params:
        method: ours
      capture_overhead_s: 0.03
    outputs:
      part_ok: part_ok
      part_nok: part_nok
      busy: busy
    simulator:
      module: simulators.cell
      args:
      - --world
      - world.yaml
      start_timeout_s: 90
  devices:
    robot:
      backend: ur
      class: drivers.ur:URRobot
      params:
        host: 127.0.6.46
        model: ur5e
        frequency_hz: 500.0
    io_board:
      backend: serial
      class: drivers.io_board:SerialIOBoard
      params:
        url: socket://127.0.0.1:43369
        timeout_s: 0.3
        max_attempts: 3
        heartbeat_ms: 100
        watchdog_ms: 500
    camera:
      backend: net
      class: drivers.camera.net:NetStereoCamera
      params:
        url: tcp://127.0.0.1:34903
        timeout_s: 5.0
calibration:
  stereo: calibration/stereo.yaml
  hand_eye: calibration/hand_eye.yaml
versions:
  station: 0.1.0
  python: 3.11.7
  numpy: 2.4.6
  scipy: 1.17.1
  opencv: 5.1.0
  onnxruntime: 1.32.0
  machine: x86_64
  models:
    dir: /work/main/station/measure/models
    sha256:
      lnet.onnx: f1e7e401c31eb0dd
      onet.onnx: f31e7cd1a107835a
      pnet.onnx: 85b2c07e68f8dbea
      rnet.onnx: 36552ff77a00cc58
