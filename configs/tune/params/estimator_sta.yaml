# Tune the super-twisting delay estimator's gains with the PI gains fixed (use with
# estimator=supertwisting and a time-varying true delay, e.g. experiment-like plant.delay).
estimator:
  k1: {transform: log, init: null, low: null, high: null}
  k2: {transform: log, init: null, low: null, high: null}
