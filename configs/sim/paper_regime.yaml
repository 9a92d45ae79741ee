# The paper's regime: the model-tunnel survey of configs/sim/paper_model_tunnel.yaml (8.8 m x
# 6.4 m arched tunnel, no curvature, 30 m in 5 cycles of 6 m, two landmarks per cycle, 7
# checkpoint sections x 4 markers) with its calibration errors set so that the chaining alone
# (method `none`) errs like the paper's "no pose adjustment" row of Table II: largest across
# the width (675 +- 360 / 59 +- 38 / 139 +- 55 mm, x / y / z), which the paper's text
# attributes to the fisheye calibration. Chosen on the tuning seeds 7-9 only, looking at `none`
# only; the search and the reasoning per value: docs/paper_regime.md.
# A measuring config (tools/paper_tables.py, `tunnelgraph run`): no merged-cloud files are
# written (the metrics do not read them; set these back to true for deliverables), and one
# worker per stage (the outputs are byte-identical for any worker count).
frontend: {workers: 1}
solve:
  output: {cloud: false, las: false}
deliver: {e57: false}
simulation:
  seed: 7
  workers: 1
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
  checkpoints: {start_m: 0.0, spacing_m: 5.0, count: 7}
  # The error budget, every entry written out (those equal to the simulator's default say so).
  # Pixel noise (0.3 px fisheye, 0.5 px registration camera), the measurement UAV's manual-flight
  # wander and the registration UAV's hover drift stay at the defaults (datasets/README.md).
  calibration_error:
    measurement:  # Kodak PIXPRO SP360 4K, 2880 x 2880 px, 235 deg, f = 698 px/rad
      # Principal point 4 px off across the width (0.33 deg of ray direction). The ring is
      # seen 84 deg off the optical axis, near the edge of what a checkerboard calibration of a
      # 235 deg consumer lens covers, where the lens model is least constrained and an
      # unmodelled decentring acts like a principal-point shift; a few px is a common size for
      # such errors (our assumption: the paper gives no calibration residuals). Through the
      # grazing light section (~43 mm of range per mrad) it moves one wall ~0.24 m in and the
      # other out: a lopsided ring, which the registration turns into a yaw growing with depth,
      # i.e. a yaw at every joint (docs/paper_regime.md). The only value changed from the
      # paper config; its sign was chosen for the lower vertical error on seed 7.
      cx_px: -4.0
      cy_px: 0.0      # default
      focal_rel: 0.001  # default: 0.1 % focal error, a good consumer-fisheye calibration
      k1: 0.0         # default
    laser:  # 30 mW green 360 deg ring laser; its plane 0.45 m ahead of the fisheye centre
      offset_m: 0.001   # default: 1 mm plane offset
      tilt_x_deg: 0.05  # default
      tilt_y_deg: 0.05  # default
    registration:  # DJI Mini 2 camera, 2720 x 1530 px: its factory calibration, defaults
      focal_rel: 0.0
      k1: 0.0
