# metrics.csv is always written; this picks the TorchRL logger that also gets every metric
backend: none
project: torchrl-trgppo
wandb_mode: offline   # offline-safe; set online to sync
