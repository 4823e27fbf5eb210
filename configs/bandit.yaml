# The paper's bandit experiments (Section 6.1). The paper does not say how each iteration
# optimises the surrogate; this is our main setting, and `grid` measures how much the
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
grid:
  seeds: 30
  lrs: [0.01, 0.1]
  epochs: [1, 10]
  baseline: [false, true]

hydra:
  run:
    dir: runs/bandit
  job:
    chdir: false
