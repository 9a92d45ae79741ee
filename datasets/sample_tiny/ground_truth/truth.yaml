note: simulator ground truth; solvers must not read this folder
cameras:
  measurement:
    model: opencv_fisheye
    width: 1440
    height: 1440
    fx: 348.9085964925488
    fy: 348.9085964925488
    cx: 719.5
    cy: 719.5
    k: [0.012, -0.0025, 0.0, 0.0]
    fov_deg: 235.0
  registration:
    model: opencv_pinhole
    width: 1360
    height: 765
    fx: 810.3924429640629
    fy: 810.3924429640629
    cx: 679.5
    cy: 382.0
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
