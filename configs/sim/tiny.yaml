# A tiny survey for tests: 2 cycles of 1.5 m, low resolution, few points. Simulates in ~1 s.
simulation:
  seed: 3
  tunnel:
    length: 3.0
  measurement_camera: {width: 720, height: 720, pixel_noise_px: 0.3}
  registration_camera: {width: 680, height: 383}
  laser: {points_per_ring: 90, blink: {period_s: 4.0, off_s: 0.2}}
  flight:
    cycle_length_m: 1.5
    mean_speed_mps: 0.5
    handoff_s: 2.0
    settle_s: 0.5
  landmarks: {min_side_px: 6.0}
  checkpoints: {spacing_m: 1.5}
  workers: 1
