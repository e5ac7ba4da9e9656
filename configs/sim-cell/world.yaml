# The simulated cell's world (read by simulators.cell only; the station never sees it).
# A flat panel with a 300 mm straight seam along base +y and a white bead of 8 x 3 mm, with three planted
# defects: a gap (no glue), a neck (thin stretch) and a stretch offset from the path.
rig: rig.yaml
seed: 7
cell:
  watchdog_ms: 500
  q0_rad: [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 3.1416]   # home, wrist turned towards the panel
parts:
  - name: demo-panel
    part2base: [-480.0, -150.0, 0.0, 0.0, 0.0, 1.5707963267948966]
    substrate: {kind: plane, albedo: 0.42, gloss: 0.05, texture_contrast: 0.08, texture_seed: 5}
    seam:
      - line: [[0.0, 0.0], [300.0, 0.0]]
    bead:
      glue: white
      family: parabolic
      width_mm: 8.0
      height_mm: 3.0
      width_variation: [[0.02, 140.0, 0.5]]
      height_variation: [[0.02, 90.0, 1.0]]
      lateral_offset_mm: 0.0
      defects:
        - {kind: gap, s_mm: 80.0, length_mm: 26.0}                   # no bead from 67 to 93 mm
        - {kind: neck, s_mm: 160.0, length_mm: 40.0, magnitude: 0.5}  # thin from about 148 to 172 mm
        - {kind: offset, s_mm: 235.0, length_mm: 40.0, magnitude: 3.0}  # up to 3 mm off the path
