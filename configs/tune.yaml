# fpjax-tune: gradient-based tuning of controller / predictor parameters through the whole
# delayed closed loop (lax.scan), with optax, over a batch of Monte-Carlo scenarios.
# Same plant / controller / reference / disturbance groups as sim.yaml.
defaults:
  - plant: dcmotor
  - controller: proposed
  - reference: sine
  - disturbance: constant
  - estimator: none
  - tune/params: gains            # which knobs are tuned (gains: kp, ki; gains_observer: + p0)
  - tune/uncertainty: table2      # the Monte-Carlo uncertainty the objective averages over
  - tune/optimizer: adam
  - _self_
  - optional tune/plant: ${plant}   # a plant's own tuning preset (tune/plant/uav.yaml, servo.yaml, ...)
  - experiment: null

dt: 0.01             # training step [s] (structural); held-out evaluation uses eval.dt
T: 60.0              # training horizon [s]
h_max: 2.0           # delay-buffer capacity [s]; must cover the sampled plant.h / controller.h
dtype: float64
cache_dir: null      # compilation cache root (default: FPJAX_CACHE_DIR or ~/.cache/fpjax; off: no cache)
plots: true
mode: tune           # tune | evaluate (evaluate: return the training objective at the config's
                     # values, no gradient: the task function of the Optuna baseline)
controller:          # start the observer-based controllers from a stable setting: the paper's
  r: 1               # literal r=2, p0=10 diverges on Table II (override controller.r=2 ...)
  p0: 2.0
sim:
  bound: 1.0e4       # divergence bound of the held-out evaluation (as fpjax-sim)
  tail_fraction: 0.3333333333333333
  block: auto        # training delay lines in blocks of D steps (every delay training can reach
                     # >= (D+1) dt; a tuned delay needs a low bound); 0: per step

tune:
  steps: 60          # optimiser steps
  batch: 128         # training scenarios per step
  seed: 0
  fresh: true        # new scenarios every step; false: common random numbers (one fixed batch)
  cost: tail_rms     # ise | iae | tail_rms   (of e = x - x_r(t))
  risk: cvar         # mean | cvar | lse
  alpha: 0.9         # cvar: mean of the worst (1 - alpha) fraction; also the reported CVaR level
  tau: null          # lse temperature in cost units (null: 0.1 x median initial cost)
  effort_weight: 0.0 # + effort_weight * ∫u² dt / T
  sigma_weight: 0.0  # + sigma_weight * σ (growth rate, 1/s, measured in training; needs
                     # tune.T >= 8 x the largest delay): maximises the robust stability margin
  sigma_margin: 0.0  # σ below -sigma_margin is not rewarded further (1/s)
  cap: null          # soft cap of the per-scenario cost (null: cap_factor x median initial cost)
  cap_factor: 100.0
  div_weight: 1.0    # barrier for a scenario that still reaches train_bound (multiples of cap)
  train_bound: null  # divergence bound while tuning (null: 1e100 in float64, 1e15 in float32)
  grad_mode: auto       # reverse (remat; auto) | forward (one JVP lane per knob: memory flat
                        # in T, cost grows with the number of knobs)
  checkpoint_every: 0   # reverse mode: remat block in steps (rounded to a multiple of the
                        # delay block D in block mode; 0: auto, balancing the stored
                        # carries, which hold the delay buffers, against per-step residuals)
  scenario_chunk: 0     # >0: scenarios per checkpointed chunk (memory of one chunk at a time)
  log_every: 10
  name: tuned        # the tuned values go to <run dir>/tuned/<name>.yaml

eval:                # held-out Monte-Carlo set (fresh seed), before vs after
  n: 256
  seed: 1000003
  dt: ${dt}
  T: ${T}
  chunk: 256

hydra:
  run:
    dir: outputs/tune/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/tune/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
