# Delay mismatch: model delay ĥ = ratio · h, ratio 0.5 … 1.5, true delay h 0.2 … 2 s, Table II
# plant (Δa = -0.2a, Δb = +0.2b, d = 5), sine reference. One job per controller:
#   fpjax-sweep study=mismatch -m controller=pi,fsa,lechappe,du,proposed
#   fpjax-report multirun/sweep/mismatch        # all controllers side by side, one figure
# The observer-based schemes (du, proposed) use the documented stable setting r = 1, p0 = 1 here (the seed's
# r = 2, p0 = 10 diverges even at ĥ = h: see study=dp_map); override with controller.r=...
defaults:
  - sweep
  - _self_

T: 60.0
h_max: 3.0            # ĥ reaches 1.5 × 2 s
controller:
  r: 1
  p0: 1.0
sweep:
  name: mismatch
  axes:
    controller:
      h_ratio: [linspace, 0.5, 1.5, 21]
    plant:
      h: [linspace, 0.2, 2.0, 19]
  notes: >-
    Each panel: one controller; x = ĥ/h, y = h. Grey cells with a red × diverged within T.
    The last panel overlays every controller's stability boundary, and the table below it gives,
    per true delay, the range of ĥ/h each controller tolerates.
report:
  metric: rms_e_tail
  trajectories: 16
  worst: 4
