# The default qr-nav run: the four-rooms recipe (pathwise estimator, half of each replay batch
# from the newest phase, a finite-resolution latent channel). The abstraction reads the 13x13 RGB
# image through a pointwise convolutional encoder with a spatial soft-argmax; the policy reads the
# skill only (one start state). Quick checks are sparse: each fits an image posterior. As in
# four-rooms, the policy's output layer starts ten times larger (init_scale 1.0), the skill cube
# three times wider (skill_side.initial 3), and the first 200 updates' replay KL is free up to
# 2 nats, falling to 0: without them seeds 3 and 4 of 0-4 stalled (log q near 2.5 at update 250;
# 3.667 and 3.564 nats, against 5.44 to 5.99 for seeds 0-2); with them they read 6.180 and 5.754
# (docs/algorithm.md, "A stall on qr-nav"). Seeds 0-2 are not yet retrained with them.
description: RGB QR code navigation, pathwise gradient of the reward, 2,000 updates.
env: qr-nav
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
logging:
  log_every: 50
  quick_eval_every: 500
  checkpoint_every: 250
