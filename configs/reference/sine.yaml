# Seed Fig. 3-4: 700 + 100 sin(0.3 t) r/min
name: sine
levels: [700.0]
times: []
amp: 100.0
omega: 0.3
phase: 0.0
