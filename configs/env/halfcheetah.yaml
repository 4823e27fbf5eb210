# @package _global_
env:
  name: halfcheetah
  id: HalfCheetah-v5
  kind: mujoco
  threshold: 3000
  obs_norm: true
  reward_norm: true
  paper_log_std_init: -1.34  # the authors' run.py:56-58, read by protocol=paper
