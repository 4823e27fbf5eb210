# @package _global_
env:
  name: swimmer
  id: Swimmer-v5
  kind: mujoco
  threshold: 90
  obs_norm: true
  reward_norm: true

