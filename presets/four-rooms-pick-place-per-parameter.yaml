# four-rooms-pick-place, the paper's estimator (appendix D): one copy of the latent model, abstraction, posterior, KL
# critic and inner critic per policy parameter (783 of them, plus one for the skill side), all
# vmapped. Copies are warm-started from the shared reward functions at every update and
# fine-tuned with a small Adam step (larger steps drown the finite differences in noise: see the
# notes on the per-parameter estimator in docs/estimators.md).
# The budget is in updates (212, what its earlier 1,140-s budget reached in the run of
# docs/results.md, 1,130 s), so a loaded machine changes no result.
# Neither the four-rooms-pick-place preset's recipe (seed 0: 3.745) nor a 600-update schedule
# (seed 0 peaked by update 100, then lost 1.4 nats by 400) helped (docs/results.md,
# "`four-rooms-pick-place`: the pathwise recipe does not carry over"). Seeds 0-4 read 5.34 ± 1.67
# (worst 3.438), above the paper preset on each seed; SGD on theta in place of Adam
# read 4.28 ± 1.98 over seeds 0-2, and Adam's first-moment decay at 0.97 (policy.adam_beta1)
# 5.23 ± 1.13, and SGD with its estimate's norm held at 8 (policy.max_grad_norm) 4.371 / 2.821
# on seeds 0 / 2; twice the candidates' spread (per_parameter.noise 0.1) 5.45 ± 2.39 over seeds
# 0-3, half of it (0.025) 4.647 / 5.450 on seeds 0 / 1; the pathwise preset's policy.init_scale
# 1.0 alone 3.02 ± 0.77 over seeds 0-3; 600 updates 5.26 ± 1.72 over seeds 0-4, since a run's
# used skill coordinates are settled by update 200 (docs/results.md, "`four-rooms-pick-place`,
# training seeds side by side" and the section after it).
description: Four rooms pick-and-place, the paper's per-parameter estimator (783 copies), 212 updates (about 17 minutes on 2 CPU cores beside another training).
env: four-rooms-pick-place
estimator: per-parameter
budget:
  updates: 212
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
  latent_dim: 4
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
