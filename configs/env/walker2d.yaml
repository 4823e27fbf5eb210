# @package _global_
env:
  name: walker2d
  id: Walker2d-v5
  kind: mujoco
  threshold: 3000
  obs_norm: true
  reward_norm: true

