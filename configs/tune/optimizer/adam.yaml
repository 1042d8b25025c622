# Any optax optimiser by name: optax.<name>(learning_rate=<schedule>, **kwargs).
# The tuned coordinates are log/logit-scaled around the initial values, so learning_rate is
# roughly the relative change per step.
name: adam
learning_rate: 0.05
kwargs: {}
schedule: constant          # or any optax schedule, e.g. cosine_decay_schedule, exponential_decay
schedule_kwargs: {}         # init_value / peak_value / decay_steps default to learning_rate / steps
clip_norm: null             # optional optax.clip_by_global_norm
