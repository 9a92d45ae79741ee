frontend:
  lightsection: {max_range_m: 30.0, median_window: 15, max_radius_dev_m: 0.15, smooth_window: 9}
  registration: {method: data_to_model, robust_scale_px: 3.0, max_iterations: 40, tol: 0.0001, max_rays: 400,
    min_points: 40, min_inlier_ratio: 0.4, max_rms_px: 6.0, max_rot_sigma_deg: 1.0, max_trans_sigma_m: 0.5,
    min_coverage: 0.25, shape_harmonics: 8, degenerate_sigma_deg: 0.3, free_sigma_deg: 10.0}
  tracking: {chunk_frames: 512, max_jump_m: 0.3, max_jump_deg: 5.0, reinit_after: 15}
  stabilization: {enabled: true, about: origin, max_ref_delay: 0}
  direction: {ell_m: 0.1, pair_distance: along_track, window_m: 1.0, m_points: 1000, n_points: 100, k: 3,
    max_angle_rad: 0.3, w: 0.0, max_pairs_per_window: 100}
  telemetry:
    enabled: true
    clock_offset_s: {measurement: null, registration: null, search_s: null, span_margin_s: 1.0}
    roll_pitch_noise_deg: 0.2
    roll_pitch_bias_deg: 0.3
    yaw_drift_deg_per_min: 0.5
    flow_velocity_noise_mps: 0.02
    flow_scale_error: 0.02
    range_noise_m: 0.01
  media:
    source: auto
    method: barycentre
    rays: 720
    min_score_dn: 12.0
    min_area_px: 6
    max_width_px: 12.0
    blink_background_s: 0.0
    marker_refine: edges
    marker_search: frame
    laser_on_fraction: 0.3
    sync_search_s: [-4.0, 4.0]
    registration_offset_s: null
  workers: 2
  executor: processes
  scheduler: null
  scheduler_timeout_s: 10.0
solve:
  methods: [none, sequential, graph]
  sequential: {stabilization: true, pose_adjustment: true, joint_translation: cpd, joint_direction: mean}
  graph:
    registration: {enabled: true, sigma_scale: 3.0}
    telemetry_odometry: {enabled: true, sigma_scale: 1.0}
    hover: {enabled: true, sigma_m_per_sqrt_s: 0.01, sigma_deg_per_sqrt_s: 0.05}
    handoff: {enabled: true, sigma_m: 0.03, sigma_deg: 0.5}
    gravity: {enabled: true, sigma_deg: 0.1, every_s: 1.0, reference: own}
    section_bias: {enabled: true, sigma_deg: 3.0, sigma_m: 0.001}
    section_scale: {enabled: true, sigma: 0.05}
    fisheye: {enabled: true, sigma_focal: 0.003, sigma_principal_px: 2.0, sigma_k1: 0.003}
    registration_focal: {enabled: true, sigma: 0.005}
    registration_distortion: {enabled: false, sigma: 0.002}
    odometry_scale: {enabled: true, sigma: 0.05}
    joint_linearity: {enabled: false, mode: straight, length_m: 1.0, step_m: 0.25, sigma_deg: 0.1, sigma_m: 0.005,
      axial_sigma_m: 0.02}
    travel: {enabled: false, every: 30, sigma_m: 0.003, points: 300}
    landmarks: {enabled: true, every: 10, size_sigma_m: 0.0005}
    fisheye_markers: {enabled: true, every: 10}
    calibration:
      stride: 30
      cycles: 5
      propagate: true
      relinearize: {passes: 2, damping: 0.5, tolerance: 0.1}
    robust:
      loss: huber
      k: 1.345
      gnc:
        loss: tls
        reject: [registration, landmark_corners]
        probability: 0.99
        max_iterations: 100
        calibration_loss: screened
    noise: {estimate: false, iterations: 6, tolerance: 0.05, probes: 48, min_redundancy: 20.0, self_check: true,
      correlated: false}
    frame_stride: 1
    keyframe_every: 1
    max_iterations: 100
    relative_tolerance: 0.0001
    optimizer: lm
    init: chunked
    chunk_cycles: 5
    chunk_tolerance: 0.01
    marginals: all
    marginals_every: 10
    incremental: {relinearize_rotation: 0.001, relinearize_translation: 0.0003, updates: 4, final_pass: true}
  output: {cloud: true, cloud_every: 1, las: true}
evaluation: {relative_length_m: 6.0, max_checkpoint_distance_m: 0.05, cloud_points: 200000}
deliver:
  frame: tunnel
  e57: true
  design: {profile: null, radius: fitted, grade: fitted, start_chainage_m: 0.0}
  control: {path: null, crs: null, fixed_scale: false, alpha: 0.001}
  deformation:
    enabled: true
    methods: [graph]
    cell_m: 0.1
    cell_deg: 1.0
    ring_shift: true
    systematic_m: 20.0
    background_m: 3.0
    threshold_mm: 10.0
    min_area_m2: 0.2
    fit_window_m: 1.5
    tolerance_mm: 50.0
    station_every_m: 1.0
    station_half_width_m: 0.05
    chords_deg:
    - [0.0, 180.0]
    - [45.0, 135.0]
    - [-90.0, 90.0]
  sections:
    at: []
    every_m: null
    half_width_m: 0.05
simulation:
  seed: 3
  tunnel:
    profile: {kind: horseshoe, width: 8.8, height: 6.4, diameter: 8.0, path: null, samples: 7200}
    alignment: {radius: null, grade: 0.0}
    length: 3.0
    deformations: []
  measurement_camera:
    width: 1440
    height: 1440
    fov_deg: 235.0
    k: [0.012, -0.0025, 0.0, 0.0]
    fx: null
    fps: 30.0
    pixel_noise_px: 0.3
    spurious_fraction: 0.01
    body_occlusion:
    - {center_deg: 45.0, width_deg: 6.0}
    - {center_deg: 135.0, width_deg: 6.0}
    - {center_deg: 225.0, width_deg: 6.0}
    - {center_deg: 315.0, width_deg: 6.0}
    lever_arm_m: [0.25, 0.0, 0.15]
  registration_camera:
    width: 1360
    height: 765
    hfov_deg: 80.0
    dist: [-0.09, 0.07, 0.0, 0.0, 0.0]
    fx: null
    pixel_noise_px: 0.5
    spurious_fraction: 0.03
    occlusion: {arcs_per_frame: 0.3, min_deg: 3.0, max_deg: 20.0}
    pitch_deg: 3.0
    faults:
      fraction: 0.0
      burst_frames: 1
      ghost_axial_m: [0.1, 0.25]
      ghost_lateral_m: 0.0
      ghost_visible: 1.0
      occluded_deg: [180.0, 270.0]
  laser:
    offset_m: 0.45
    points_per_ring: 240
    blink: {period_s: 4.0, off_s: 0.2}
  calibration_error:
    measurement: {focal_rel: 0.001, k1: 0.0, cx_px: 0.0, cy_px: 0.0}
    laser: {offset_m: 0.001, tilt_x_deg: 0.05, tilt_y_deg: 0.05}
    registration: {focal_rel: 0.0, k1: 0.0}
    residual: {enabled: true, fisheye_edge_px: 0.5, fisheye_principal_point_px: 0.25, registration_focal_rel: 0.002,
      registration_edge_px: 0.5, laser_cone_deg: 0.02, mounting_deg: 0.1, mounting_m: 0.002, frame_time_jitter_s: 0.001}
  flight:
    cycle_length_m: 1.5
    start_chainage_m: 0.0
    mean_speed_mps: 0.5
    handoff_s: 2.0
    settle_s: 0.5
    measurement:
      height_m: 3.0
      lateral_m: 0.0
      wander: {position_sigma_m: 0.03, position_tau_s: 8.0, roll_pitch_sigma_deg: 0.5, yaw_sigma_deg: 1.0,
        attitude_tau_s: 10.0, oscillation_m: 0.0, oscillation_period_s: 4.0}
    registration:
      standoff_m: 7.0
      height_m: 3.2
      lateral_m: 0.0
      drift: {position_sigma_m: 0.03, position_tau_s: 20.0, roll_pitch_sigma_deg: 0.1, yaw_sigma_deg: 0.15,
        attitude_tau_s: 15.0, oscillation_m: 0.01, oscillation_period_s: 4.0}
  landmarks:
    dictionary: DICT_4X4_50
    size_m: 0.4
    per_cycle: 2
    ahead_m: 6.5
    angles_deg: [-15.0, 195.0]
    corner_noise_px: 0.3
    min_side_px: 10.0
    detection_rate: 0.98
    measurement_camera: true
  checkpoints:
    start_m: 0.0
    spacing_m: 1.5
    count: null
    angles_deg: [-10.0, 45.0, 135.0, 190.0]
    detection: {enabled: true, pixel_noise_px: 0.5, window_m: 0.05}
  telemetry:
    attitude_hz: 25.0
    position_hz: 10.0
    distance_hz: 10.0
    system_time_hz: 2.0
    heartbeat_hz: 1.0
    clock_offset_s: {measurement: 153.25, registration: 87.7}
    boot_unix_s: 1700000000.0
    tunnel_heading_deg: 37.0
    yaw_drift_deg_per_min: 0.5
    roll_pitch_noise_deg: 0.2
    roll_pitch_bias_deg: 0.3
    flow_velocity_noise_mps: 0.02
    flow_scale_error: 0.02
    range_noise_m: 0.01
    range_max_m: 12.0
  render: {enabled: false, format: video, codec: mjpg, jpeg_quality: 92, chapter_frames: 128, registration_delay_s: 0.0,
    exposure_s: 0.008, ring_points: 1440, laser_peak_dn: 2500.0, line_thickness_m: 0.01, lining_albedo: 0.35,
    texture_contrast: 0.25, ambient_dn: 8.0, lamp_spacing_m: 10.0, lamp_angle_deg: 25.0, lamp_power: 2500.0,
    sign_spacing_m: 7.0, blur_px: 0.7, read_noise_dn: 1.5, shot_gain: 0.08, grid_px: 24}
  workers: 1
survey: null
