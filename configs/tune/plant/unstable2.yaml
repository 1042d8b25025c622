# @package _global_
# fpjax-tune plant=unstable2 picks this (tune.yaml's `optional tune/plant: ${plant}`): the
# inverted pendulum's pole-placement rate λ (controller.lam) over study=unstable_mc's
# uncertainty: g/l (plant.dA_rel.1.0) and the input gain (plant.dB_rel.1.0) each ±30 %, the
# true delay h ~ U(0.08, 0.12) s against ĥ = 0.1 s; a 0.2 rad step at 1 s, no disturbance,
# dt = 1 ms, T = 10 s (proposed, r = 1, p0 = 10). A null entry removes a scalar plant's knob.
dt: 0.001
T: 10.0
h_max: 0.3
controller:
  h: 0.1
  lam: 5.0
  r: 1
  p0: 10.0
reference:
  name: steps
  levels: [0.0, 0.2]
  times: [1.0]
  amp: 0.0
  omega: 0.0
disturbance:
  name: none
  d: 0.0
tune:
  params:
    controller:
      kp: null
      ki: null
      lam: {transform: log, init: null, low: null, high: null}
  uncertainty:
    hhat_follows_h: false
    ranges:
      plant:
        da_rel: null
        db_rel: null
        h: [0.08, 0.12]
        dA_rel:
          "1":
            "0": [-0.3, 0.3]
        dB_rel:
          "1":
            "0": [-0.3, 0.3]
      disturbance: null
