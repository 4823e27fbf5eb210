# @package hydra.launcher
# One machine, one job per core: python examples/train.py -m hydra/launcher=cores ...
defaults:
  - joblib
n_jobs: 2
