name: adam
learning_rate: 0.08
kwargs: {}
schedule: cosine_decay_schedule
schedule_kwargs: {alpha: 0.1}
clip_norm: null
