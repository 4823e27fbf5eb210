# @package _global_
env:
  name: cartpole
  id: CartPole-v1
  kind: classic
  threshold: 500
  obs_norm: true
  reward_norm: true
# classic control: Baselines' MuJoCo settings, fewer frames
total_frames: 200000
checkpoint_every: 20480
