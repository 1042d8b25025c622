name: sgd
learning_rate: 0.01
kwargs: {momentum: 0.9}
schedule: constant
schedule_kwargs: {}
clip_norm: 1.0
