# The simulated cell's calibration world (read by simulators.cell only; the station never sees it): the
# same rig and start pose as world.yaml, and a ChArUco board instead of the panel, for
# `station calibrate hand-eye --config configs/sim-cell/cell-calibration.yaml --board charuco:8x6:5:3.75 --sim`.
# The board (8 x 6 squares of 5 mm, 3.75 mm markers, DICT_5X5_100, 40 x 30 mm) is centred on the rig's aim
# point, about 200 mm in front of the left camera at q0_rad (field of view about 77 x 61 mm), turned
# (3, -2, 8) deg from facing it square: cam0 = forward(ur5e, q0_rad) @ rig cam2tcp,
# board2base = cam0 @ R(3, -2, 8 deg), origin placed so the board centre lands on rig_aim_cam(rig).
rig: rig.yaml
seed: 7
cell:
  watchdog_ms: 500
  q0_rad: [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 3.1416]   # home, wrist turned down (as world.yaml)
  ambient_fullwell: 0.5          # a steady calibration lamp (fraction of full well; the glue scenes draw it)
  robot_error:                   # the arm's accuracy error, smooth over the workspace (simulators.cell.PoseError)
    translation_mm: 0.1          # RMS per axis
    rotation_deg: 0.01           # RMS per axis
    wavelength_mm: 150.0
    seed: 3
boards:
  - kind: charuco
    squares_x: 8
    squares_y: 6
    square_mm: 5.0
    marker_mm: 3.75
    dictionary: DICT_5X5_100
    board2base: [-465.7252, -192.7017, 189.4344, 0.2223883, 3.0878558, 0.4091073]   # UR pose, mm + rotvec
parts: []
