# @package _global_
env:
  name: humanoid
  id: Humanoid-v5
  kind: mujoco
  threshold: 5000
  obs_norm: true
  reward_norm: true
# the paper trains Humanoid for 20M frames
total_frames: 20000000
checkpoint_every: 1024000
