defaults:
  - llm_schema    # experiments/schema.py: every setting's type
  - _self_
# GRPO, DAPO (clip-higher) and TRG-GRPO on the digit-sum task (experiments/llm_digits.py):
# a tiny Qwen2 taught the answer's format by supervised steps, then trained by RL to
# answer "sum T" with digits summing to T. Rerunning the command keeps finished runs
# and resumes stopped ones from their checkpoints.
algos: [grpo, dapo, trg_grpo]
seeds: 10
workers: 2          # runs at a time, one process and one thread each
stop_at_iteration: null   # stop every run there, with a checkpoint (a chunk); rerun to go on
run:
  iterations: 80
  digits: 2         # the answer: this many digits summing to the prompt's target
  prompts: 8        # prompts per iteration
  group: 8          # answers per prompt (GRPO's group)
  epochs: 4         # Adam steps per batch
  lr: 1.0e-3
  sft_steps: 100
  sft_batch: 32
  sft_lr: 3.0e-3
  temperature: 1.0
  hidden: 64
  layers: 2
  clip_epsilon: 0.2
  dapo_epsilon_high: 0.28   # DAPO's clip-higher: [1 - 0.2, 1 + 0.28]
  delta: auto       # TRG-GRPO: the paper's per-batch rule over the answers' tokens
  checkpoint_every: 20

hydra:
  run:
    dir: runs/llm
  job:
    chdir: false
