# The paper's parameter-specific estimator on four rooms. Numbers are placeholders until measured.
description: Four rooms, the paper's per-parameter estimator, about 28 minutes on two CPU cores.
env: four-rooms
estimator: per-parameter
budget:
  seconds: 1700
