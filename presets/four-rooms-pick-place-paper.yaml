# four-rooms-pick-place, the paper estimator (appendices C and D as written): an inner actor f_lambda(l) that
# outputs theta, an outer actor f_psi for l, one persistent copy of the latent model,
# abstraction, posterior and KL critic per policy parameter (783 of them) trained on its own
# candidates (l~, theta~_i), inner critics Q_kappa_i(l~, theta~_i) and an outer critic Q_nu(l~).
# See docs/algorithm.md, "The paper estimator". Seeds 0-4 read 4.246 / 4.208 / 5.465 / 5.666 /
# 2.910 nats by the default fit, 4.50 ± 1.11, below the per-parameter preset on each (5.34 ± 1.67)
# (docs/results.md, "`four-rooms-pick-place`, training seeds side by side").
# The four-rooms-pick-place preset's recipe (skill_side.initial 3, policy.init_scale 1, a
# KL warm-up) lowered seed 0 to 3.537 (docs/results.md, "`four-rooms-pick-place`: the pathwise
# recipe does not carry over"), so it is not here.
# The budget is in updates: 245, estimated before the task was measured as what
# 1,680 s buy (the per-parameter preset's seconds per update times 1.29, the paper-to-
# per-parameter cost ratio on four-rooms: 483 against 374 updates in the same time);
# seed 0 then took 2,586 s.
description: Four rooms pick-and-place, the paper's nested bandits with 783 persistent copies (estimator paper), 245 updates (24 minutes on 2 CPU cores beside another training, 43 beside evaluation fits).
env: four-rooms-pick-place
estimator: paper
budget:
  updates: 245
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
