# @package _global_
# Today's defaults (OpenAI Baselines' ppo2 "mujoco" settings, see config.yaml). Each key
# here is one that protocol=paper changes.
protocol:
  name: modern
  clip_action: true            # the env sees the Gaussian action clipped to its bounds
  reset_return_at_done: true   # reward scaling's running return restarts with each episode
  time_limit_terminal: false   # a time-limit truncation bootstraps from the value
  log_std_init: 0.0
ppo:
  anneal_lr: true
  advantage_normalization: minibatch
collector:
  num_envs: 1
eval:
  # as Stable-Baselines3's EvalCallback evaluates (5 episodes every 10,000 steps by
  # default): 5 deterministic episodes, side by side, after every 10th update (20,480 frames)
  every: 10
  episodes: 5
