# qr-nav, the paper estimator (appendices C and D as written): an inner actor f_lambda(l) that
# outputs theta, an outer actor f_psi for l, one persistent copy of the latent model,
# abstraction, posterior and KL critic per policy parameter (426 of them) trained on its own
# candidates (l~, theta~_i), inner critics Q_kappa_i(l~, theta~_i) and an outer critic Q_nu(l~).
# See docs/algorithm.md, "The paper estimator". Seeds 0 to 4 read 5.57 ± 0.40 nats by the
# default fit, worst 5.005 (docs/results.md, "Seeds 0 to 4 of `qr-nav-paper`").
# The budget is in updates: 389, estimated before the task was measured as what
# 1,680 s buy (the per-parameter preset's seconds per update times 1.29, the paper-to-
# per-parameter cost ratio on four-rooms: 483 against 374 updates in the same time);
# seed 0 then took 1,813 s.
description: RGB QR code navigation, the paper's nested bandits with 426 persistent copies (estimator paper), 389 updates (14 to 30 minutes on 2 CPU cores, five seeds measured).
env: qr-nav
estimator: paper
budget:
  updates: 389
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
  quick_eval_every: 200
  checkpoint_every: 25
