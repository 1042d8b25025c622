# @package _global_
# fpjax-tune plant=servo picks this (tune.yaml's `optional tune/plant: ${plant}`): the position
# servo's pole-placement rate λ (controller.lam: every pole of the delay-free predicted loop at
# -λ, the gains kp, ki from it) over study=servo_mc's uncertainty: 1/τ (plant.dA_rel.1.1) and
# K/τ (plant.dB_rel.1.0) each ±30 %, the true delay h ~ U(0.03, 0.07) s against ĥ = 0.05 s; a
# unit step of the angle at 0.5 s, no disturbance, dt = 1 ms, T = 3 s. A null entry removes a
# scalar plant's knob of tune/params or tune/uncertainty. Tune other knobs by their keys:
#   fpjax-tune plant=servo +tune.params.controller.p0={}          # the observer's pole too
dt: 0.001
T: 3.0
h_max: 0.2
controller:
  h: 0.05
  lam: 20.0
  r: 1
  p0: 20.0
reference:
  name: steps
  levels: [0.0, 1.0]
  times: [0.5]
  amp: 0.0
  omega: 0.0
disturbance:
  name: none
  d: 0.0
tune:
  params:
    controller:
      kp: null          # the scalar plants' PI gains: here from λ by pole placement
      ki: null
      lam: {transform: log, init: null, low: null, high: null}
  uncertainty:
    hhat_follows_h: false
    ranges:
      plant:
        da_rel: null
        db_rel: null
        h: [0.03, 0.07]
        dA_rel:
          "1":
            "1": [-0.3, 0.3]
        dB_rel:
          "1":
            "0": [-0.3, 0.3]
      disturbance: null
