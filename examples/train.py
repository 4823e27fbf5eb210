"""Train TRGPPO or a PPO baseline with the paper's settings (Hydra app, configs/ at the root).

    python examples/train.py                                  # TRGPPO on Hopper-v5, 1M frames
    python examples/train.py env=halfcheetah algo=ppo seed=3
    python examples/train.py total_frames=200000 stop_at_frames=40960   # stop early ...
    python examples/train.py total_frames=200000 resume=true            # ... and carry on
    python examples/train.py -m hydra/launcher=cores env=hopper,walker2d algo=ppo,trgppo seed=0,1,2

Each run writes to ``runs/<protocol>/<env>/<algo>/seed<k>`` (``hydra.run.dir`` to change it):
``metrics.csv``, ``summary.json``, ``learning_curve.png`` and ``checkpoint.pt``.
"""

from torchrl_trgppo.experiments.cli import train_main

if __name__ == "__main__":
    train_main()
