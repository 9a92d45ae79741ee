note: simulator ground truth; solvers must not read this folder
cameras:
  measurement:
    model: opencv_fisheye
    width: 720
    height: 720
    fx: 174.4542982462744
    fy: 174.4542982462744
    cx: 359.5
    cy: 359.5
    k: [0.012, -0.0025, 0.0, 0.0]
    fov_deg: 235.0
  registration:
    model: opencv_pinhole
    width: 680
    height: 383
    fx: 405.19622148203143
    fy: 405.19622148203143
    cx: 339.5
    cy: 191.0
    dist: [-0.09, 0.07, 0.0, 0.0, 0.0]
laser_plane:
  normal: [0.0, 0.0, 1.0]
  offset: 0.45
profile_center: [0.0, 2.0]
alignment: {radius: null, grade: 0.0}
clock_offset_s: {measurement: 153.25, registration: 87.7}
tunnel_heading_rad: 0.6457718232379019
arrays: [bumps, checkpoint_chainage, checkpoint_points, landmark_corners, landmark_ids, landmark_wTm,
  profile_rho, wTp, wTq]
