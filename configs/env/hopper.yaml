# @package _global_
env:
  name: hopper
  id: Hopper-v5
  kind: mujoco
  threshold: 3000
  obs_norm: true
  reward_norm: true

