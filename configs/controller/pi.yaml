name: pi
h: ${plant.h}        # model delay ĥ (defaults to the true delay)
kp: null             # null: double-pole rule kp = (2 lam + a)/b
ki: null             # null: ki = lam^2 / b
lam: 1.0
r: 2                 # disturbance-predictor order (du, proposed)
p0: 10.0             # observer pole (du, proposed); the seed's literal setting is r=2, p0=10
gain_rule: binomial  # or factorial
