# Seed Fig. 2: 700 -> 300 -> 500 r/min at 30 s and 60 s
name: steps
levels: [700.0, 300.0, 500.0]
times: [30.0, 60.0]
amp: 0.0
omega: 0.0
phase: 0.0
