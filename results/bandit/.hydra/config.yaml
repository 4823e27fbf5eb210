seeds: 100
iterations: 1000
batch: 16
epochs: 10
lr: 0.1
baseline: false
delta: auto
fixed_deltas:
- 0.01
- 0.1
example1_steps: 6
map:
  seeds: 100
  iterations: 300
  actions_per_iteration:
  - 1
  - 4
  - 16
  - 64
  lrs:
  - 0.01
  - 0.03
  - 0.1
  epochs:
  - 1
  - 4
  - 10
  baselines:
  - false
  - true
