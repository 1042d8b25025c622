# PI gains and the disturbance-predictor pole p0 (du, proposed).
controller:
  kp: {transform: log, init: null, low: null, high: null}
  ki: {transform: log, init: null, low: null, high: null}
  p0: {transform: log, init: null, low: null, high: null}
