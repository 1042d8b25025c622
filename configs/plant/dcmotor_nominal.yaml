# Table II without parametric uncertainty (Δa = Δb = 0): the exact-model case.
defaults:
  - dcmotor
  - _self_
name: dcmotor_nominal
da_rel: 0.0
db_rel: 0.0
