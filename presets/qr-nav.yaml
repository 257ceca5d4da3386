# The default qr-nav run: the four-rooms recipe (pathwise estimator, half of each replay batch
# from the newest phase, a finite-resolution latent channel). The abstraction reads the 13x13 RGB
# image through a pointwise convolutional encoder with a spatial soft-argmax; the policy reads the
# skill only (one start state). Quick checks are sparse: each fits an image posterior.
description: RGB QR code navigation, pathwise gradient of the reward, 2,000 updates.
env: qr-nav
estimator: pathwise
budget:
  updates: 2000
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
  quick_eval_every: 500
  checkpoint_every: 250
