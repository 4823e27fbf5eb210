# @package _global_
env:
  name: reacher
  id: Reacher-v5
  kind: mujoco
  threshold: -5
  obs_norm: true
  reward_norm: true

