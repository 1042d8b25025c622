# @package _global_
# Seed §IV-A, Case 2 (Figs. 3-5): Table II, ω_r = 700 + 100 sin(0.3 t), [4] vs [6] vs proposed.
defaults:
  - override /plant: dcmotor
  - override /reference: sine
  - override /disturbance: constant

name: paper_dcmotor_sine
T: 100.0
dt: 0.001
record_every: 10
compare: [lechappe, du, proposed]
variants:
  - label: literal r=2 p0=10          # the seed's disturbance-predictor setting
    controller: {r: 2, p0: 10.0}
  - label: stable r=1 p0=1            # documented stable setting (see notes)
    controller: {r: 1, p0: 1.0}
  - label: literal, Δb=0              # the same setting without input-gain error
    schemes: [proposed]
    controller: {r: 2, p0: 10.0}
    plant: {db_rel: 0.0}
notes: |
  Prop. 1: [4] (lechappe) tracks the delayed reference: rms_e1_tail (x - x_r(t-h)) is well below
  rms_e_tail (x - x_r(t)). Prop. 2: the proposed controller, with a stable disturbance
  predictor, tracks x_r(t) itself: rms_e_tail small, rms_e1_tail large.
  The seed's literal setting (r = 2, p0 = 10) with Δb = +0.2 b diverges: d1 contains Δb u(t-h)
  and u contains -b⁻¹ d̂1(t+h), so the predictor sees its own output one delay later scaled by
  -Δb/b; the inner loop 1 + (Δb/b) G(s) e^{-sh} has 0.2·max|G(jω)| = 6.4 > 1 (G: d1 → d̂1(t+h)),
  and the simulation grows at ~15.7 rad/s from the start. With Δb = 0 the same setting tracks.
  Stable setting r = 1, p0 = 1: 0.2·max|G| = 0.32 < 1 (inner-loop small gain), and both [6] and
  the proposed scheme stay bounded over 400 s (checked); [6]'s extra X_p3 correction loses
  stability at larger p0 (r = 1, p0 >= 2 diverges or grows), the proposed scheme alone
  tolerates r = 1, p0 = 5 (rms e ≈ 1.3 r/min).
