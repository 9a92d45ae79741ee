# A curved alignment: the paper's model tunnel (8.8 m x 6.4 m arch, 6 m cycles, two landmarks
# per cycle) on a 150 m horizontal radius (5.7 deg of turn per cycle, 11.5 deg over 30 m) with
# a 2 % grade. The joint-linearity family, if switched on, must use its constant-curvature
# variant here, or it bends the tunnel straight at every joint.
simulation:
  seed: 7
  tunnel:
    profile: {kind: horseshoe, width: 8.8, height: 6.4}
    alignment: {radius: 150.0, grade: 0.02}
    length: 30.0
  flight:
    # pinned: the flight this config's numbers were measured with (absent, the hover
    # standoff, cycle and landmark places would be `tunnelgraph plan`'s)
    registration: {standoff_m: 7.0}
    cycle_length_m: 6.0
    mean_speed_mps: 0.1
    handoff_s: 8.0
    settle_s: 1.0
  landmarks: {per_cycle: 2, dictionary: DICT_4X4_50, size_m: 0.4, ahead_m: 6.5, angles_deg: [-15.0, 195.0]}
  checkpoints: {start_m: 0.0, spacing_m: 5.0, count: 7}
solve:
  graph:
    joint_linearity: {mode: constant_curvature}
