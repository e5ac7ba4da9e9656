note: Simulated inspection head (simulators.optics). Regenerate with `python -m simulators.optics
  write-config --out configs/sim-cell`.
rig:
  left:
    focal_mm: 16.0
    pixel_pitch_um: 4.8
    image_size: [1280, 1024]
    aspect: 1.0005
    principal_offset_px: [4.3, -3.1]
    dist: [-0.11, 0.14, 0.0002, -0.00015, -0.04]
    f_number: 5.6
    focus_distance_mm: 200.0
    mount_error_deg: [0.0, 0.0, 0.0]
    full_well_e: 10500.0
    read_noise_e: 9.0
    black_level_dn: 3.0
    prnu: 0.01
    dsnu_dn: 0.4
    psf_sigma_px: 0.55
    noise_seed: 11
  right:
    focal_mm: 16.02
    pixel_pitch_um: 4.8
    image_size: [1280, 1024]
    aspect: 1.0005
    principal_offset_px: [-2.7, 5.2]
    dist: [-0.104, 0.128, -0.00012, 0.00021, -0.03]
    f_number: 5.6
    focus_distance_mm: 200.0
    mount_error_deg: [0.25, -0.4, 0.3]
    full_well_e: 10500.0
    read_noise_e: 9.0
    black_level_dn: 3.0
    prnu: 0.01
    dsnu_dn: 0.4
    psf_sigma_px: 0.55
    noise_seed: 23
  laser: {wavelength_nm: 660.0, fan_angle_deg: 30.0, sheet_waist_mm: 0.09, sheet_focus_mm: 200.0,
    rayleigh_mm: 35.0, line_falloff: 0.25}
  geometry: {stand_off_mm: 200.0, camera_distance_mm: 200.0, camera_tilt_deg: 18.0}
  head2tcp_translation_mm: [42.0, -6.5, 96.0]
  head2tcp_rotvec_rad: [0.004, -0.006, 1.5708]
