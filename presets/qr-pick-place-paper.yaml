# qr-pick-place, the paper estimator (appendices C and D as written): an inner actor f_lambda(l) that
# outputs theta, an outer actor f_psi for l, one persistent copy of the latent model,
# abstraction, posterior and KL critic per policy parameter (655 of them) trained on its own
# candidates (l~, theta~_i), inner critics Q_kappa_i(l~, theta~_i) and an outer critic Q_nu(l~).
# See docs/algorithm.md, "The paper estimator". It carries the qr-pick-place preset's recipe
# for this task: the reward's 3x3 keypoint encoder (reward.abstraction_keypoints), the policy's
# output ten times larger at the start (policy.init_scale), the latent floor and the KL warm-up.
# Seeds 0-4 read 6.20 +- 1.13 nats by the default fit (worst 4.669), 4.29 +- 0.86 without the
# recipe, whose skills left coordinate 0 unused on every seed (docs/results.md, "The
# qr-pick-place recipe in the paper preset").
# The budget is in updates: 285, estimated before the task was measured as what
# 1,680 s buy (the per-parameter preset's seconds per update times 1.29, the paper-to-
# per-parameter cost ratio on four-rooms: 483 against 374 updates in the same time);
# 4.2 to 6.4 s an update measured since (alone / beside another training).
description: RGB QR code pick-and-place, the paper's nested bandits with 655 persistent copies (estimator paper) and the task's keypoint reward encoder, 285 updates (20 minutes on 2 CPU cores alone, 26 to 30 beside another training; five seeds measured).
env: qr-pick-place
estimator: paper
budget:
  updates: 285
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
  lr: 3.0e-3
reward:
  latent_dim: 4
  inner_steps: 40
  kl_critics: 1
  latent_min_log_std: -3.0
  kl_warmup_steps: 8000
  abstraction_keypoints: [8, 4]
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
