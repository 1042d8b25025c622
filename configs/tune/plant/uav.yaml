# @package _global_
# fpjax-tune plant=uav picks this (tune.yaml's `optional tune/plant: ${plant}`, composed after
# tune.yaml itself): the UAV's position and attitude gains of (19), K1 = [k1p I, k1d I],
# K2 = [k2p I, k2d I], over the UAV's uncertainty, on the seed's §IV-B setting (proposed, r = 2,
# p0 = 10, dt = 10 ms, divergence bound 1e3). A null entry removes a scalar plant's knob of
# tune/params or tune/uncertainty. The command line overrides any of it as usual, e.g.
#   fpjax-tune plant=uav +tune.params.controller.p0={}        # the observer's pole too
dt: 0.01
T: 40.0                 # two x periods of the figure eight; the cost is over the last third
controller:
  r: 2
  p0: 10.0
sim:
  bound: 1.0e3
tune:
  params:
    controller: null    # the scalar PI gains: not the UAV's
    plant:
      control:
        k1p: {transform: log, init: null, low: null, high: null}
        k1d: {transform: log, init: null, low: null, high: null}
        k2p: {transform: log, init: null, low: null, high: null}
        k2d: {transform: log, init: null, low: null, high: null}
  uncertainty:
    hhat_follows_h: true
    ranges:
      plant:
        da_rel: null
        db_rel: null
        h: [0.8, 1.2]               # true delay [s]
        # true mass and inertias = (1 + *_rel) x nominal. With the seed's gains the loop
        # diverges within T = 40 s at a 5 % mass or inertia error (1 % does not): wider ranges
        # leave most training scenarios diverged and nothing for the gradient to follow
        mass_rel: [-0.01, 0.01]
        inertia_rel: [-0.01, 0.01]
        disturbance:
          scale: [0.0, 2.0]         # multiplies the six constant disturbances
      disturbance: null
