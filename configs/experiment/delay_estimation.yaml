# @package _global_
# Unknown, time-varying delay (Table II's DC motor, sine reference): the true delay steps
# 1.0 -> 1.3 -> 0.8 s at 30 s and 60 s. Every predictor-based scheme with the fixed model
# delay ĥ = 1.0 s, then with each online delay estimator feeding ĥ(t) to its predictor
# (fpjax.estimator). du/proposed at the stable disturbance-predictor setting r = 1, p0 = 1.
# The same with bounded jitter: plant.delay.jitter=0.05 (or the variants below).
defaults:
  - override /plant: dcmotor
  - override /reference: sine
  - override /disturbance: constant
  - override /estimator: none

name: delay_estimation
T: 100.0
dt: 0.01
h_max: 2.0
record_every: 1
compare: [lechappe, du, proposed]
controller:
  h: 1.0              # the fixed model delay, and every estimator's initial ĥ
  r: 1
  p0: 1.0
plant:
  h: 1.0
  delay:
    varying: true
    levels: [1.3, 0.8]
    times: [30.0, 60.0]
variants:
  - label: fixed ĥ=1.0
    schemes: [lechappe, du, proposed]
  - label: timestamp
    schemes: [lechappe, du, proposed]
    estimator: {name: timestamp, lag: 0.05, quantum: 0.01, h_min: 0.0, h_max: 2.0}
  - label: supertwisting
    schemes: [lechappe, du, proposed]
    estimator: {name: supertwisting, k1: 3.0, k2: 10.0, reg: 1.0e-3, h_min: 0.0, h_max: 2.0}
  - label: gradient
    schemes: [lechappe, du, proposed]
    estimator: {name: gradient, gamma: 5.0, eps: 1.0, l: 20.0, lz: 25.0, h_min: 0.0, h_max: 2.0}
  - label: bank
    schemes: [lechappe, du, proposed]
    estimator: {name: bank, candidates: 101, lam: 0.9999, mu: 0.99, hyst: 0.8, floor: 1.0e-8,
                ridge: 1.0e-10, info_min: 1.0e-6, fit_tol: 0.9, h_min: 0.0, h_max: 2.0}
notes: |
  rms_hhat_tail(_rec): RMS of ĥ - h over the last third; settle_h_after_steps: time after each
  switching time (30 and 60 s) until |ĥ - h| stays within 2 % of h up to the next switch or
  the end (null: never, or only for the last tenth of that window). The model
  delay follows an estimate at most dt per step (1 s/s), so a 0.3 s step takes >= 0.3 s.
  unexcited_tail (bank): share of the tail where the bank's least-squares information was
  below estimator.info_min (ĥ held there).
