# four-rooms, the paper estimator (appendices C and D as written): an inner actor f_lambda(l) that
# outputs theta, an outer actor f_psi for l, one persistent copy of the latent model,
# abstraction, posterior and KL critic per policy parameter (490 of them) trained on its own
# candidates (l~, theta~_i), inner critics Q_kappa_i(l~, theta~_i) and an outer critic Q_nu(l~).
# See docs/algorithm.md, "The paper estimator". The budget is in updates: 374, what its earlier
# 1,680-s budget reached beside a per-parameter run. It carries the four-rooms preset's cure for
# stalled seeds (a skill cube three times wider and a policy output ten times larger at the start,
# 2 free nats of replay KL over the first 200 updates; docs/algorithm.md, "Why some seeds stall"):
# without it seeds 1 and 2 collapsed (2.578 and 3.584 nats), with it they read 4.887 and 5.444
# (docs/results.md, "Three estimators on four-rooms"). The restart is left out: at 374 updates a
# run restarted at update 250 would have too little budget left.
description: Four rooms, the paper's nested bandits with 490 persistent copies (estimator paper), 374 updates (about 28 minutes on 2 CPU cores beside another training).
env: four-rooms
estimator: paper
budget:
  updates: 374
  seconds: null
interaction:
  skills_per_phase: 256
  replay_capacity: 4096
  recent_fraction: 0.5
policy:
  hidden: [32]
  init_scale: 1.0
  lr: 3.0e-3
  lr_final_fraction: 0.3
skill_side:
  initial: 3.0
  lr: 3.0e-3
reward:
  inner_steps: 40
  kl_critics: 1
  kl_free_nats: 2.0
  kl_free_steps: 8000
paper:
  noise: 0.05
  candidates: 1
  inner_steps: 10
  batch: 32
  copy_lr: 2.0e-3
  critic_lr: 0.5
  outer_critic_lr: 0.5
  outer_candidates: 8
  outer_steps: 5
  l_conditioned: true
logging:
  log_every: 10
  quick_eval_every: 50
  checkpoint_every: 25
