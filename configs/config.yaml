# torchrl-trgppo training app. Defaults are the paper's MuJoCo settings, which are OpenAI
# Baselines' ppo2 "mujoco" defaults: 2048 frames per batch, 10 epochs of minibatches of 64,
# Adam 3e-4 annealed linearly to 0, gamma 0.99, GAE lambda 0.95, eps 0.2, separate 64-64
# tanh MLPs, observation normalisation, 1M frames. Where the paper is silent we follow
# Baselines, as noted on each line.
defaults:
  - train_schema     # experiments/schema.py: every setting's type; unknown keys refused
  - _self_
  - protocol: modern   # or paper: the authors' released training protocol
  - env: hopper
  - algo: trgppo
  - logger: csv
  - override hydra/job_logging: stdout  # no log file in the run folder (the app prints)

seed: 0
num_seeds: 1            # train seeds seed..seed+num_seeds-1 in this process, stacked (MLP policies)
total_frames: 1000000
stop_at_frames: null    # end early with a checkpoint; schedules still follow total_frames
resume: false           # continue the run in hydra.run.dir from its checkpoint
checkpoint_every: 102400  # frames (a multiple of the batch keeps the interval exact)
threads: 1              # torch threads; 1 is as fast for 64-unit MLPs and lets 2 runs share 2 cores
compile: null           # the update's minibatch step as one compiled graph: null for the TRGPPO algorithms
                        # (with a C++ compiler; the PPO baselines eager), true, or false (eager; see README)
progress: true          # tqdm progress bar
print_json: false       # also print the summary.json fields on stdout (the run always ends in words)

collector:
  # fast: GymCollector (lean, in-process, checkpointed normalisation);
  # torchrl: TorchRL's Collector over GymWrapper envs (in-process, checkpointed);
  # multisync: TorchRL's MultiSyncCollector over num_workers processes (not resumable)
  kind: fast
  num_envs: 1           # environments per batch (per worker); the paper and SB3 use 1 on MuJoCo
  num_workers: 2        # processes for kind=multisync

ppo:
  frames_per_batch: 2048
  epochs: 10
  minibatch_size: 64
  lr: 3.0e-4
  anneal_lr: true         # Baselines ppo2: lr = 3e-4 * (1 - progress)
  gamma: 0.99
  gae_lambda: 0.95
  critic_coeff: 0.25      # Baselines: vf_coef 0.5 times its 0.5 * MSE
  clip_value: true        # Baselines ppo2 clips the value update with eps
  normalize_advantage: true  # Baselines: per minibatch (see the protocol's setting)
  advantage_normalization: minibatch  # minibatch (the loss's) or batch (once after GAE)
  max_grad_norm: 0.5      # Baselines ppo2
  hidden: [64, 64]

eval:
  # deterministic episodes (the policy's mode), side by side, after every `every` updates
  # on environments of their own with the run's observation statistics: metrics.csv's
  # eval_return (NaN between evaluations). The protocol sets them: modern every 10th
  # update, 5 episodes (SB3's EvalCallback); paper after every update, 1 episode. 0: off
  every: 1
  episodes: 1

hydra:
  # the app writes .hydra/ itself once the settings and the run folder are accepted
  # (cli.write_hydra_record), so a refused resume leaves the run's record as it was
  output_subdir: null
  run:
    dir: runs/${protocol.name}/${env.name}/${algo.name}/${seed_dir:${seed},${num_seeds}}
  sweep:
    dir: runs/sweep
    subdir: ${protocol.name}/${env.name}/${algo.name}/${seed_dir:${seed},${num_seeds}}
  job:
    chdir: false
