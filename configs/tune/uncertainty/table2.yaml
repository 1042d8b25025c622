# Monte-Carlo uncertainty around Table II: uniform ranges, nested by config path.
# hhat_follows_h: the model delay equals the sampled true delay (the paper's known delay);
# set it false (or sample controller.h) for delay mismatch.
hhat_follows_h: true
ranges:
  plant:
    da_rel: [-0.3, 0.3]      # Δa / a
    db_rel: [-0.3, 0.3]      # Δb / b
    h: [0.5, 1.5]            # true delay [s]
  disturbance:
    d: [0.0, 10.0]           # constant disturbance [r/min/s]
