# @package _global_
env:
  name: invertedpendulum
  id: InvertedPendulum-v5
  kind: mujoco
  threshold: 1000
  obs_norm: true
  reward_norm: true

