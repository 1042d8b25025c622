# The baseline a user would reach for: Hydra's Optuna sweeper (TPE) over the same knobs and the
# same objective as fpjax-tune. Each trial runs fpjax-tune in mode=evaluate, which returns the
# training objective (risk of the cost over tune.batch scenarios drawn from tune.seed, the same
# soft cap and barrier) at the trial's values; the compiled objective is reused across trials.
#   fpjax-tune --config-name tune_optuna -m
#   fpjax-tune --config-name tune_optuna -m hydra.sweeper.n_trials=100 controller=lechappe \
#       tune/params=gains '~hydra.sweeper.params.controller.p0'
defaults:
  - tune
  - override tune/params: gains_observer
  - override hydra/sweeper: optuna
  - override hydra/sweeper/sampler: tpe
  - _self_

mode: evaluate
tune:
  fresh: false       # one fixed batch: the objective is a deterministic function of the knobs
  cap: 3000.0        # the same soft cap for every trial (fpjax-tune: pass tune.cap=3000 to compare)
  tau: 3.0

hydra:
  sweeper:
    direction: minimize
    study_name: fpjax_tune
    n_trials: 60
    n_jobs: 1
    sampler:
      seed: 0
    params:
      controller.kp: tag(log, interval(1.0e-5, 6.0e-3))
      controller.ki: tag(log, interval(1.0e-4, 5.0e-3))
      controller.p0: tag(log, interval(0.3, 5.0))
  sweep:
    dir: multirun/tune_optuna/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
