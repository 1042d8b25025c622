# PI gains and the finite-time disturbance predictor's gain scale L (du, proposed with
# controller.disturbance=finite_time).
controller:
  kp: {transform: log, init: null, low: null, high: null}
  ki: {transform: log, init: null, low: null, high: null}
  ft:
    L: {transform: log, init: null, low: null, high: null}
