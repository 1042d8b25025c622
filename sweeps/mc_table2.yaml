# Monte-Carlo over Table II's uncertainty: Δa/a, Δb/b ~ U(-0.3, 0.3), d ~ U(0, 10),
# h ~ U(0.5, 1.5) s (the controller knows the delay: ĥ = h; add controller.h=1.0 for a fixed
# nominal model delay), 10^4 draws × 100 s at dt = 1 ms. Both references, one controller each:
#   fpjax-sweep study=mc_table2 -m reference=sine,steps
#   fpjax-sweep study=mc_table2 -m controller=lechappe,du,proposed reference=sine,steps
#   fpjax-report multirun/sweep/mc_table2
# du/proposed run at the documented stable r = 1, p0 = 1 (at p0 = 2 [6]'s
# X_p3 loop grows slowly on Table II: bounded for 100 s, unbounded over 400 s) (override controller.r / controller.p0).
defaults:
  - sweep
  - _self_

T: 100.0
dt: 0.001
h_max: 1.5
controller:
  r: 1
  p0: 1.0
sweep:
  name: mc_table2
  samples: 10000
  seed: 0
  chunk: 500
  axes:
    plant:
      da_rel: [uniform, -0.3, 0.3]
      db_rel: [uniform, -0.3, 0.3]
      h: [uniform, 0.5, 1.5]
    disturbance:
      d: [uniform, 0.0, 10.0]
report:
  metric: rms_e_tail
  trajectories: 64
  worst: 6
