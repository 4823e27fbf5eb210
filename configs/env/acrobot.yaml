# @package _global_
env:
  name: acrobot
  id: Acrobot-v1
  kind: classic
  threshold: -100
  obs_norm: true
  reward_norm: true
total_frames: 500000
checkpoint_every: 51200
