# The paper's model-tunnel experiment (Igaue et al.): 8.8 m x 6.4 m arched tunnel with no
# curvature, ~30 m in 5 cycles of 6 m, two landmarks per cycle, checkpoint markers in 7
# sections x 4. Every other value is the simulator's physically motivated default
# (`tunnelgraph dump-config` lists them; datasets/README.md explains them).
simulation:
  seed: 7
  tunnel:
    profile: {kind: horseshoe, width: 8.8, height: 6.4}
    alignment: {radius: null, grade: 0.0}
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
  # The paper evaluates 7 sections x 4 markers over the ~30 m; 7 sections fit in 30 m at 5 m.
  checkpoints: {start_m: 0.0, spacing_m: 5.0, count: 7}
