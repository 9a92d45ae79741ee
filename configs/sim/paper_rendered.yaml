# The paper's model-tunnel survey (as paper_model_tunnel.yaml), with both cameras' frames
# rendered (issue 7) at half the real resolution (the fisheye 1440 x 1440, the registration
# camera 1360 x 765) to keep the 9,066-frame survey's rendering within ~30 min on 2 cores.
# The survey folder then holds both the simulated pixel lists and the frames, so
# `frontend.media.source: pixels` / `media` compare the two starts on the same truth.
# The registration camera starts recording 0.35 s (10.5 frames) after the measurement camera;
# the front-end finds the offset from the laser's blink.
simulation:
  seed: 7
  tunnel:
    profile: {kind: horseshoe, width: 8.8, height: 6.4}
    alignment: {radius: null, grade: 0.0}
    length: 30.0
  measurement_camera: {width: 1440, height: 1440}
  registration_camera: {width: 1360, height: 765}
  # residual calibration errors in this camera's pixels: half the full-resolution defaults,
  # the same errors in angle
  calibration_error:
    residual: {fisheye_edge_px: 0.5, fisheye_principal_point_px: 0.25, registration_edge_px: 0.5}
  flight:
    # pinned: the flight this config's numbers were measured with (absent, the hover
    # standoff, cycle and landmark places would be `tunnelgraph plan`'s)
    registration: {standoff_m: 7.0}
    cycle_length_m: 6.0
    mean_speed_mps: 0.1
    handoff_s: 8.0
    settle_s: 1.0
  landmarks: {per_cycle: 2, dictionary: DICT_4X4_50, size_m: 0.4, min_side_px: 10.0, ahead_m: 6.5, angles_deg: [-15.0, 195.0]}
  checkpoints: {start_m: 0.0, spacing_m: 5.0, count: 7}
  render: {enabled: true, registration_delay_s: 0.35}
