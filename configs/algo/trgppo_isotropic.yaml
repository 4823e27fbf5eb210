# TRGPPO with the isotropic reduction as the paper's TEXT states it: KL(old || new),
# truncated to PPO's range, delta from eps = 0.2 at the mode (upper side by default).
# The released code differs (reverse KL, no truncation): that is algo=trgppo_paper.
defaults:
  - schema_trgppo  # the schema (experiments/schema.py) this file fills
  - _self_
name: trgppo_isotropic
loss: trgppo
clip_epsilon: 0.2
delta: auto
method: isotropic
delta_side: upper       # or lower: l(0) = 1 - eps, a larger delta
truncate: null
discrete_variant: text
entropy_coeff: 0.0
