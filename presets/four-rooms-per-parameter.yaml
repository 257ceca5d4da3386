# The paper's estimator (appendix D): one copy of the latent model, abstraction, posterior, KL
# critic and inner critic per policy parameter (490 of them, plus one for the skill side), all
# vmapped. Copies are warm-started from the shared reward functions at every update and
# fine-tuned with a small Adam step (larger steps drown the finite differences in noise: see the
# notes on the per-parameter estimator in docs/estimators.md).
# The budget is in updates (483, what its earlier 1,680-s budget reached beside a paper run,
# docs/results.md), so a loaded machine changes no result.
# Seeds 0 to 4 read 5.86 ± 0.36 nats by the default fit, worst 5.347 (docs/results.md, "Seeds 0
# to 4 of `four-rooms-per-parameter`").
description: Four rooms, the paper's per-parameter estimator (490 copies), 483 updates (about 28 minutes on 2 CPU cores beside another training).
env: four-rooms
estimator: per-parameter
budget:
  updates: 483
  seconds: null
interaction:
  skills_per_phase: 256
  replay_capacity: 4096
  recent_fraction: 0.5
policy:
  hidden: [32]
  lr: 3.0e-3
  lr_final_fraction: 0.3
skill_side:
  lr: 3.0e-3
reward:
  inner_steps: 40
  kl_critics: 1
per_parameter:
  noise: 0.05
  candidates: 1
  inner_steps: 5
  batch: 64
  copy_lr: 1.0e-5
  copy_optimizer: adam
  critic_lr: 0.05
logging:
  log_every: 10
  quick_eval_every: 50
  checkpoint_every: 25
