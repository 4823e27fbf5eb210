# @package hydra.launcher
# SLURM clusters through submitit (pip install -e ".[slurm]"); documented, not run here.
defaults:
  - submitit_slurm
timeout_min: 240
cpus_per_task: 1
mem_gb: 4
tasks_per_node: 1
nodes: 1
partition: null
array_parallelism: 64
