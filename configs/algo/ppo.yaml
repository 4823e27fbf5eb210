defaults:
  - schema_ppo  # the schema (experiments/schema.py) this file fills
  - _self_
name: ppo
loss: ppo
clip_epsilon: 0.2
entropy_coeff: 0.0
