# The tiny test survey (tiny.yaml) with both cameras' frames rendered (issue 7), at a quarter of
# the real resolution so that tests render its 301 frames in ~15 s. The registration camera
# starts recording 0.35 s (10.5 frames) late; with a 4 s blink the sync search stays within
# +-1.5 s (half a period would be ambiguous).
simulation:
  seed: 3
  tunnel:
    length: 3.0
  measurement_camera: {width: 720, height: 720, pixel_noise_px: 0.3}
  registration_camera: {width: 680, height: 383}
  # residual calibration errors in this camera's pixels: a quarter of the full-resolution
  # defaults, the same errors in angle
  calibration_error:
    residual: {fisheye_edge_px: 0.25, fisheye_principal_point_px: 0.125, registration_edge_px: 0.25}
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
  render: {enabled: true, registration_delay_s: 0.35}
frontend:
  media: {sync_search_s: [-1.5, 1.5]}
