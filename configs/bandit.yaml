defaults:
  - bandit_schema    # experiments/schema.py: every setting's type
  - _self_
# The paper's bandit experiments (Section 6.1). The paper does not say how each iteration
# optimises the surrogate; this is our main setting, and `map` measures how much the
# trap rates depend on it. The advantage is the raw reward (no baseline), as in the
# paper's analysis of Algorithm 1, where both positive-reward arms are pushed up.
seeds: 100
iterations: 1000
batch: 16          # actions sampled per iteration
epochs: 10         # Adam steps on the surrogate per iteration
lr: 0.1
baseline: false
delta: auto        # discrete: the paper's per-batch rule; continuous: mode-matched (0.0431)
fixed_deltas: [0.01, 0.1]
example1_steps: 6
# The map of where PPO is trapped (torchrl_trgppo/bandit_map.py): every combination of
# these, x {pg, ppo, trgppo (delta from eps), trgppo (delta 0.03)} x each bandit's three
# initial policies, `seeds` seeds per cell, all in one tensor program per action count.
map:
  seeds: 100
  iterations: 300
  actions_per_iteration: [1, 4, 16, 64]   # Algorithm 1 samples one
  lrs: [0.01, 0.03, 0.1]
  epochs: [1, 4, 10]
  baselines: [false, true]

hydra:
  run:
    dir: runs/bandit
  job:
    chdir: false
