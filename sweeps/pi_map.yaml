# The classic delay-margin picture: the "pi" scheme (no predictor) over true delay h × kp
# (ki from the double-pole rule, λ = 1), Table II plant, sine. The dashed curve is the delay
# margin of the continuous PI loop on the true plant; beyond it the loop is unstable.
#   fpjax-sweep study=pi_map
defaults:
  - sweep
  - override controller: pi
  - _self_

T: 30.0
h_max: 2.0
sweep:
  name: pi_map
  axes:
    plant:
      h: [linspace, 0.05, 2.0, 40]
    controller:
      kp: [logspace, 3.0e-4, 3.0e-2, 25]
report:
  metric: rms_e_tail
  overlay: delay_margin
  trajectories: 16
  worst: 4
