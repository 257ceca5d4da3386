# A tiny run for tests and first checks: seconds on a CPU, not a result.
description: Tiny four-rooms run for tests and smoke checks (under a minute on a CPU).
env: four-rooms
estimator: pathwise
budget:
  updates: 150
interaction:
  skills_per_phase: 64
  replay_capacity: 2048
  recent_fraction: 0.5
policy:
  hidden: [16]
  lr: 3.0e-3
skill_side:
  learn: false
reward:
  inner_steps: 20
  batch: 64
per_parameter:
  inner_steps: 2
  batch: 16
logging:
  log_every: 10
  checkpoint_every: 50
  quick_eval_every: 75    # two quick checks (updates 75 and 150), for the learning curve
  quick_eval_samples: 2000
