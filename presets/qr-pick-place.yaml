# The default qr-pick-place run: the four-rooms recipe (pathwise estimator, half of each replay batch
# from the newest phase, a finite-resolution latent channel). The abstraction reads the 13x13 RGB
# image through a pointwise convolutional encoder with a spatial soft-argmax; the policy reads the
# skill only (one start state). Quick checks are sparse: each fits an image posterior. The replay
# KL of Eq. 7 is warmed up over the first 200 updates, as in four-rooms-pick-place: without it
# seed 0 collapses (2.48 against 4.53 nats; docs/algorithm.md). The policy's output layer starts
# ten times larger than the default (init_scale 1.0), as in four-rooms-pick-place: seed 0 6.25
# against 4.53 nats (6.00 run alone), seed 1 3.79 against 4.36 (README). The latent channel is
# coarser than in the other presets (latent_min_log_std -3 against -4): with the larger start its
# replay KL and log q had grown to 5-6 and 10 nats; at -3, seeds 0 and 1 gave 6.73 and 4.35
# against 6.25 and 3.79 (README). The abstraction reads, beside the pointwise encoder, a 3x3
# keypoint encoder of 8 then 4 channels (reward.abstraction_keypoints): the pointwise one sees no
# neighbourhood, so it sets the black object on the QR background apart poorly; seed 1 read
# 7.197 nats with it against 5.620 without (docs/algorithm.md, "qr-pick-place"). The policy's and
# the skill side's step sizes stay constant (lr_final_fraction 1.0, against 0.1 in the other main
# presets): the first grips join slowly, and with the steps decayed to a tenth seed 2 gripped first
# in only 54% of its skills (6.034 nats against 7.345; docs/algorithm.md, "A constant step size").
description: RGB QR code pick-and-place, pathwise gradient of the reward, 2,000 updates.
env: qr-pick-place
estimator: pathwise
budget:
  updates: 2000
interaction:
  skills_per_phase: 256
  replay_capacity: 4096
  recent_fraction: 0.5
policy:
  hidden: [32]
  init_scale: 1.0
  lr: 1.0e-3
  lr_final_fraction: 1.0
  steps_per_update: 5
  batch: 256
reward:
  latent_dim: 4
  inner_steps: 40
  batch: 128
  latent_min_log_std: -3.0
  kl_warmup_steps: 8000
  abstraction_keypoints: [8, 4]
logging:
  log_every: 50
  quick_eval_every: 500
  checkpoint_every: 250
