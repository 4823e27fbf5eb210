# @package _global_
# Baselines ppo2 "atari" defaults: 8 environments x 128 steps, 4 epochs of 4 minibatches,
# Adam 2.5e-4 annealed, entropy bonus from the algo (ppo_entropy gives Baselines' 0.01),
# Nature CNN, DeepMind preprocessing, rewards clipped to their sign, 10M frames.
# Baselines anneals nothing else and uses eps 0.1; we keep the algo's eps (0.2 by default)
# so that the comparison set stays the same across tasks.
env:
  name: breakout
  id: ALE/Breakout-v5
  kind: atari
  threshold: null
  obs_norm: false
  reward_norm: false
total_frames: 10000000
checkpoint_every: 1024000
collector:
  num_envs: 8
ppo:
  frames_per_batch: 1024
  epochs: 4
  minibatch_size: 256
  lr: 2.5e-4
eval:
  every: 0  # an Atari episode of the mode can last 27k steps: off by default
