# Tuned knobs, nested by config path: <group>.<key>: {transform, init, low, high}.
# transform: log (positive, default) | softplus (positive) | sigmoid (needs low < init < high)
#            | identity. init: null = the value the config gives (PI gains: double-pole rule).
controller:
  kp: {transform: log, init: null, low: null, high: null}
  ki: {transform: log, init: null, low: null, high: null}
