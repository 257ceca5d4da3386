# The default four-rooms run. Numbers are placeholders until measured.
description: Four rooms, pathwise gradient of the reward, about 9 minutes on two CPU cores.
env: four-rooms
estimator: pathwise
budget:
  updates: 400
  seconds: 540
