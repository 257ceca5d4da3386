# A tiny run for tests and first checks: seconds on a CPU, not a result.
description: Tiny four-rooms run for tests and smoke checks (seconds on a CPU).
env: four-rooms
estimator: pathwise
budget:
  updates: 30
interaction:
  skills_per_phase: 64
policy:
  hidden: [16]
reward:
  inner_steps: 10
  batch: 64
logging:
  log_every: 5
  checkpoint_every: 10
  quick_eval_every: 1000
