# TRGPPO, exact Gaussian bounds; delta from eps = 0.2 as the paper does ("auto": the
# per-batch rule for categorical policies, for Gaussian ones the mode-matched rule on
# delta_side: upper, u(0) = 1 + eps, the side the authors chose; lower: l(0) = 1 - eps).
defaults:
  - schema_trgppo  # the schema (experiments/schema.py) this file fills
  - _self_
name: trgppo
loss: trgppo
clip_epsilon: 0.2
delta: auto
method: exact
delta_side: upper
truncate: null
discrete_variant: text
entropy_coeff: 0.0
