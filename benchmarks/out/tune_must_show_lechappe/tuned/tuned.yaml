# @package _global_
# fpjax-tune lechappe cvar/tail_rms, 60 steps x 128 scenarios; held-out CVaR0.9 42.15 -> 35.87
# use: fpjax-sim --config-dir <this run dir> +tuned=<name>   (also fpjax-sweep)
defaults:
  - override /controller: lechappe

controller:
  kp: 0.006307573314315857
  ki: 0.010648371892242225
  r: 2
  gain_rule: binomial
