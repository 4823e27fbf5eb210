# @package _global_
env:
  name: halfcheetah
  id: HalfCheetah-v5
  kind: mujoco
  threshold: 3000
  obs_norm: true
  reward_norm: true

