# @package _global_
# fpjax-tune plant=dcmotor_ss picks this (tune.yaml's `optional tune/plant: ${plant}`): the DC
# motor written as a one-state state-space plant tunes its pole-placement rate λ
# (controller.lam; the gains are 1 × 1 matrices, controller.kp.0.0 and controller.ki.0.0, from
# λ by the double-pole rule), over tune/uncertainty's Table II ranges, which this plant
# shares with the scalar DC motor (plant.da_rel, plant.db_rel, plant.h, disturbance.d).
tune:
  params:
    controller:
      kp: null
      ki: null
      lam: {transform: log, init: null, low: null, high: null}
