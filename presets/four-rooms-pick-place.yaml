# The default four-rooms pick-and-place run: the four-rooms recipe (pathwise estimator, half of
# each replay batch from the newest phase, a finite-resolution latent channel) with a
# four-dimensional latent z_n for the four-dimensional abstract state (agent and object offsets),
# and a warm-up of the replay KL in Eq. 7 over the first 200 updates (8,000 steps of the shared
# reward networks): without it some seeds collapse to about 3 nats (docs/algorithm.md). The
# policy's output layer starts ten times larger than the default (init_scale 1.0), so that the
# first phases' grips differ between skills and the reward functions can see what a grip does,
# and the skill cube starts three times wider (skill_side.initial 3), so that mixed grips survive
# the first updates' contraction of the skillset: every training seed 0-5 then carries the object
# (README, docs/algorithm.md). Seeds outside them can still settle without carrying (docs/algorithm.md,
# "Seeds that never grip both ways"); such a run's quick evaluation reads under 4.8 nats at update
# 300, so it then draws its policy and reward functions afresh from an empty replay buffer, at
# most twice (restart.*; a replay kept from the stalled draw made both redraws measured stall).
description: Four rooms pick-and-place, pathwise gradient of the reward, 2,000 updates.
env: four-rooms-pick-place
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
  latent_dim: 4
  inner_steps: 40
  batch: 128
  latent_min_log_std: -4.0
  kl_warmup_steps: 8000
restart:
  metric: quick_nats
  below: 4.8
  after: 300
  max: 2
  keep_replay: false
  # The restart's 4.8 nats were read by the Gaussian `short` fit on 14 seeds; opeb eval's default
  # (truncated) fit reads higher, most where the object coordinates carry nothing, which is this
  # stall, so the check evaluates by the fit it was calibrated on (docs/evaluation.md), and the
  # quick checks (quick_nats) by opeb eval's default.
  fit: short
logging:
  log_every: 50
  quick_eval_every: 300
  checkpoint_every: 250
