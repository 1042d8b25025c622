name: constant
d: 5.0     # Table II: 5 r/min/s
