# @package _global_
# The paper's MuJoCo protocol, as the authors' released code runs it (wangyuhuix/TRGPPO
# at 36a73a9; file:line on each line, see ../shared/design/reference-code.md). Everything
# not listed is as in protocol=modern.
protocol:
  name: paper
  clip_action: false           # run.py + ppo2.py: the raw Gaussian action goes to the env
  reset_return_at_done: false  # vec_normalize.py:49-56: the running return is never reset
  time_limit_terminal: true    # ppo2.py Runner: dones from the env, time limits included
  # run.py:56-58: log-std 0, and -1.34 on HalfCheetah for every algorithm
  log_std_init: ${env.paper_log_std_init}  # 0 unless the env file sets one
ppo:
  lr: 3.0e-4
  anneal_lr: false                  # run.py:44, 373-374: constant learning rate
  advantage_normalization: batch    # ppo2.py:430-431: once over the whole batch
  frames_per_batch: 2048            # run.py:40-41: 2 environments x 1024 steps
  minibatch_size: 64                # run.py: 32 minibatches
  epochs: 10                        # run.py: 10 epochs
collector:
  num_envs: 2                       # run.py:40-41
eval:
  # ppo2.py:581-589, 684-735: one deterministic episode after every update (Table 1's
  # returns, most likely; ../shared/design/reference-code.md)
  every: 1
  episodes: 1
