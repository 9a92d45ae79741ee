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
residual_errors:
  fisheye_k1: -0.0013602032075716963
  fisheye_cx_px: -0.12074148441558823
  fisheye_cy_px: -0.10498822924149068
  registration_focal_rel: 0.0007522241363441209
  registration_k1: 0.0013361172769544255
  laser_cone_deg: -0.008313743908040629
  mount_p: [-0.08046041879557558, -0.1370599366854261, 0.05487533056561048, 0.003764883583605658, 0.002991930699084391,
    -0.0002991642221539472]
  mount_q: [-0.011837963135276255, 0.09985760180839753, 0.09564955380187955, -0.0005917389874774227, -0.00045296436682209986,
    0.001973897811924774]
  jitter_sigma_s: 0.001
arrays: [bumps, checkpoint_chainage, checkpoint_points, landmark_corners, landmark_ids, landmark_wTm,
  profile_rho, wTp, wTq]
