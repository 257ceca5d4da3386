# OPEB on Gymnasium's MountainCarContinuous-v0 from its start state (reset seed 0): each skill is
# 60 steps of open-loop force, executed in a vector environment on the host; the skill cube is 2-d
# over what a skill can reach of (position, velocity). Each step's force gets Gaussian noise of 0.1
# (a tenth of its bound): the task is deterministic, and without noise the nats of a one-to-one
# skillset would be unbounded. The pathwise estimator, as for four-rooms,
# with a budget that trains in a few minutes on two CPU cores. The policy starts with larger
# actions (init_scale 1) so the first phase already spreads the car and the abstraction's
# standardisation of s_n is not fitted to a point. A policy step size of 3e-3 (decaying to 0.3 of
# it) reached 4.2 quick nats by update 250 where four-rooms' 1e-3 (to 0.1) had 1.6 (README).
description: Gymnasium MountainCarContinuous-v0, 60 steps per skill, pathwise, a few minutes.
env: gym:MountainCarContinuous-v0?n=60&skill_dim=2&action_noise=0.1
estimator: pathwise
budget:
  updates: 1000
  seconds: 600
interaction:
  skills_per_phase: 256
  replay_capacity: 4096
  recent_fraction: 0.5
policy:
  hidden: [32]
  init_scale: 1.0
  lr: 3.0e-3
  lr_final_fraction: 0.3
  steps_per_update: 5
  batch: 256
reward:
  inner_steps: 40
  batch: 128
  latent_min_log_std: -4.0
logging:
  log_every: 50
  quick_eval_every: 250
  checkpoint_every: 250
