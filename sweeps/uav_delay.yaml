# UAV tracking error vs input delay: the seed's §IV-B vehicle on the figure eight with its
# constant disturbances, true delay h = 0 … 2 s, model delay ĥ = h (controller.h = ${plant.h}).
# One job per controller (the proposed (19), r = 2, p0 = 10, and the [7] baseline):
#   fpjax-sweep study=uav_delay -m controller.name=proposed,sanz2017
#   fpjax-report multirun/sweep/uav_delay
# Metrics are per position axis (rms_e_tail.x, .y, .z in results.csv).
defaults:
  - sweep
  - override plant: uav
  - override controller: proposed
  - _self_

dt: 0.01
T: 80.0
h_max: 2.0
sim:
  bound: 1.0e3
reference:
  name: figure-eight (plant.reference)   # the UAV reads its reference from plant.reference
sweep:
  name: uav_delay
  axes:
    plant:
      h: [linspace, 0.0, 2.0, 41]
  notes: >-
    Tracking error of the position (x, y, z) against the true input delay, ĥ = h. The proposed
    controller previews the reference by ĥ, so its error stays small while the loop is stable;
    the [7] baseline tracks p_d(t - h) and its error grows like the reference's motion over h.
report:
  metric: rms_e_tail
  trajectories: 8
  worst: 4
