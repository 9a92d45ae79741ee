# A tiny survey for tests: 2 cycles of 1.5 m, half-resolution images, 240 laser points per ring.
simulation:
  seed: 3
  tunnel:
    length: 3.0
  measurement_camera: {width: 1440, height: 1440, pixel_noise_px: 0.3}
  registration_camera: {width: 1360, height: 765}
  # residual calibration errors in this camera's pixels: half the full-resolution defaults,
  # the same errors in angle
  calibration_error:
    residual: {fisheye_edge_px: 0.5, fisheye_principal_point_px: 0.25, registration_edge_px: 0.5}
  laser: {points_per_ring: 240, blink: {period_s: 4.0, off_s: 0.2}}
  flight:
    # pinned: the flight this config's numbers were measured with (absent, the hover
    # standoff, cycle and landmark places would be `tunnelgraph plan`'s)
    registration: {standoff_m: 7.0}
    cycle_length_m: 1.5
    mean_speed_mps: 0.5
    handoff_s: 2.0
    settle_s: 0.5
  landmarks: {min_side_px: 10.0, ahead_m: 6.5, angles_deg: [-15.0, 195.0]}
  checkpoints: {spacing_m: 1.5}
  workers: 1
