# @package _global_
# fpjax-tune proposed cvar/tail_rms, 60 steps x 128 scenarios; held-out CVaR0.9 18.74 -> 7.438
# use: fpjax-sim --config-dir <this run dir> +tuned=<name>   (also fpjax-sweep)
defaults:
  - override /controller: proposed

controller:
  kp: 0.000718696210602269
  ki: 0.0008420390736339886
  p0: 1.369013745487478
  r: 1
  gain_rule: binomial
