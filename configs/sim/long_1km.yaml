# A real long survey (issue 15): 1 km of the paper's model-tunnel profile (8.8 m x 6.4 m arch,
# 6 m cycles, two landmarks per cycle, paper flight) on a gentle curve (2 km horizontal radius,
# 28.6 deg of turn over the kilometre) with a 0.5 % grade. Simulated and solved end to end
# (simulate -> frontend -> compare); the README gives its stage times and accuracy.
# Both cameras record at 10 fps instead of the paper's 30: a section every 1 cm at the paper's
# 0.1 m/s (3 mm at 30 fps), and 117 k frame pairs instead of 350 k, which keeps the pixel lists
# (~80 B per laser point) and the front-end (~1 h at 30 fps on 2 cores) within a working session.
simulation:
  seed: 7
  tunnel:
    profile: {kind: horseshoe, width: 8.8, height: 6.4}
    alignment: {radius: 2000.0, grade: 0.005}
    length: 1000.0
  measurement_camera: {fps: 10.0}
  flight:
    registration: {standoff_m: 7.0}
    cycle_length_m: 6.0
    mean_speed_mps: 0.1
    handoff_s: 8.0
    settle_s: 1.0
  # 167 cycles x 2 markers need more ids than DICT_4X4_50 has
  landmarks: {per_cycle: 2, dictionary: DICT_4X4_1000, size_m: 0.4, ahead_m: 6.5, angles_deg: [-15.0, 195.0]}
  # a checkpoint section every 50 m (the paper's 7 sections x 4 markers are over 30 m)
  checkpoints: {start_m: 0.0, spacing_m: 50.0, count: 20}
solve:
  graph:
    # the relinearised fisheye passes (2 by default) each re-run the whole front-end: ~1.5 h
    # per pass on 2 cores at this length, so this survey is solved without them
    calibration: {relinearize: {passes: 0}}
