# TRGPPO as the authors' released code runs it (wangyuhuix/TRGPPO, see
# ../shared/design/reference-code.md): Gaussian bounds by the isotropic reduction solved
# for the reverse KL(new || old) (KL2Clip_reduce.py:169-175), delta from eps = 0.2 by its
# cliprange2delta on the upper side, u(0) = 1 + eps (KL2Clip_reduce.py:85-93), and no
# truncation to PPO's range (ppo2.py:466-489, adaptive_range='').
defaults:
  - schema_trgppo  # the schema (experiments/schema.py) this file fills
  - _self_
name: trgppo_paper
loss: trgppo
clip_epsilon: 0.2
delta: auto
method: reference
delta_side: upper
truncate: null          # null: the method's default (off for method=reference)
# Categorical policies: "text", the paper's per-batch delta rule with its truncation; or
# "released_atari", the released code's Atari runs: delta 0.001 (run.py:158-160), bounds
# annealed linearly with the remaining training (ppo2.py:499-500), no truncation.
discrete_variant: text
entropy_coeff: 0.0
