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
grid:
  seeds: 30
  lrs:
  - 0.01
  - 0.1
  epochs:
  - 1
  - 10
  baseline:
  - false
  - true
