# PPO with a wider constant range, the paper's "larger clipping range" baseline
defaults:
  - schema_ppo  # the schema (experiments/schema.py) this file fills
  - _self_
name: ppo_wide
loss: ppo
clip_epsilon: 0.6
entropy_coeff: 0.0
