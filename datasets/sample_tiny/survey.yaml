format_version: 1
name: tiny
units: {length: m, angle: rad, time: s}
frames_convention: {camera: 'OpenCV: x right, y down, z forward', body: 'MAVLink FRD: x forward, y right,
    z down', pose: aTb maps points from frame b to frame a}
fps: 30.0
cameras:
  measurement:
    model: opencv_fisheye
    width: 1440
    height: 1440
    fx: 349.2575050890413
    fy: 349.2575050890413
    cx: 719.3792585155844
    cy: 719.3950117707585
    k: [0.010639796792428304, -0.0025, 0.0, 0.0]
    fov_deg: 235.0
  registration:
    model: opencv_pinhole
    width: 1360
    height: 765
    fx: 811.0020397195713
    fy: 811.0020397195713
    cx: 679.5
    cy: 382.0
    dist: [-0.08866388272304557, 0.07, 0.0, 0.0, 0.0]
laser_plane:
  frame: measurement camera
  normal: [0.0008726645152351496, -0.0008726641829491544, 0.9999992384566438]
  offset: 0.451
extrinsics:
  bTp:
  - [0.0, 0.0, 1.0, 0.25]
  - [1.0, 0.0, 0.0, 0.0]
  - [0.0, 1.0, 0.0, 0.15]
  - [0.0, 0.0, 0.0, 1.0]
  bTq:
  - [0.0, 0.052335956242943835, 0.9986295347545738, 0.1]
  - [1.0, 0.0, 0.0, 0.0]
  - [0.0, 0.9986295347545738, -0.052335956242943835, 0.05]
  - [0.0, 0.0, 0.0, 1.0]
landmarks: {dictionary: DICT_4X4_50, marker_size: 0.4}
cycles:
- {index: 1, first_frame: 0, last_frame: 119, handoff_first: -1, handoff_last: -1}
- {index: 2, first_frame: 180, last_frame: 300, handoff_first: 120, handoff_last: 179}
files:
  frames: frames.npz
  telemetry: {measurement: telemetry/measurement.tlog, registration: telemetry/registration.tlog}
telemetry_clock_offset_s: {measurement: null, registration: null}
