# TRGPPO, exact Gaussian bounds; delta from eps = 0.2 as the paper does ("auto": the
# per-batch rule for categorical policies, the mode-matched rule for Gaussian ones).
name: trgppo
loss: trgppo
clip_epsilon: 0.2
delta: auto
method: exact
entropy_coeff: 0.0
