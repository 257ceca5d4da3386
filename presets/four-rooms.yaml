# The default four-rooms run: the pathwise estimator (one shared set of reward functions, the
# skillset moved by the autodiff gradient of its reward). Half of every replay batch comes from
# the newest phase, and the latent channel has a finite resolution (reward.latent_min_log_std):
# both keep the KL term honest. Two settings keep every seed learning (docs/algorithm.md, "Why
# some seeds stall"): the policy's output layer starts ten times larger (init_scale 1.0) and the
# skill cube three times wider (skill_side.initial 3), so the first phases already vary along
# both skill dimensions; and the first 200 updates' replay KL is free up to 2 nats, falling to 0
# (reward.kl_free_nats over kl_free_steps), so the latent model can carry information about the
# actions before the abstraction has learned to follow it. A draw whose skill map stays folded
# still stalls (log q near 1 nat); 250 updates in, such a run draws its policy and reward
# functions afresh, at most twice (restart.*; docs/algorithm.md, "A folded skill map").
description: Four rooms, pathwise gradient of the reward, 2,000 updates (a few minutes on a CPU core).
env: four-rooms
estimator: pathwise
budget:
  updates: 2000
interaction:
  skills_per_phase: 256
  replay_capacity: 4096
  recent_fraction: 0.5
skill_side:
  initial: 3.0
policy:
  hidden: [32]
  init_scale: 1.0
  lr: 1.0e-3
  lr_final_fraction: 0.1
  steps_per_update: 5
  batch: 256
reward:
  inner_steps: 40
  batch: 128
  latent_min_log_std: -4.0
  kl_free_nats: 2.0
  kl_free_steps: 8000
restart:
  below: 2.5
  after: 250
  max: 2
logging:
  log_every: 50
  quick_eval_every: 250
  checkpoint_every: 250
