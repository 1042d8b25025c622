# No uncertainty: every scenario is the config's nominal one (deterministic objective).
hhat_follows_h: true
ranges: {}
