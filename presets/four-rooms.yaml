# The default four-rooms run: the pathwise estimator (one shared set of reward functions, the
# skillset moved by the autodiff gradient of its reward), which measures best within ten minutes
# on two CPU cores. Half of every replay batch comes from the newest phase, and the latent
# channel has a finite resolution (reward.latent_min_log_std): both keep the KL term honest.
description: Four rooms, pathwise gradient of the reward, under 10 minutes on 2 CPU cores.
env: four-rooms
estimator: pathwise
budget:
  updates: 2000
  seconds: 540
interaction:
  skills_per_phase: 256
  replay_capacity: 4096
  recent_fraction: 0.5
policy:
  hidden: [32]
  lr: 1.0e-3
  lr_final_fraction: 0.1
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
