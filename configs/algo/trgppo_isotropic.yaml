# TRGPPO as published: the reference code's isotropic reduction and its delta formula.
name: trgppo_isotropic
loss: trgppo
clip_epsilon: 0.2
delta: auto
method: isotropic
entropy_coeff: 0.0
