"""Console entry points: ``trgppo-train`` and ``trgppo-bandit`` (Hydra apps).

This is the only layer that knows Hydra: it composes ``configs/`` (at the repository
root; install with ``pip install -e .``), builds the TorchRL logger, and hands the
configuration to :class:`~torchrl_trgppo.trainer.Trainer` or the bandit experiments.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")


def make_logger(cfg, run_dir: str):
    """The TorchRL logger named by ``cfg.logger.backend`` (``none``: no extra logger)."""
    backend = cfg.logger.backend
    if backend == "none":
        return None
    from torchrl.record.loggers import get_logger

    name = f"{cfg.env.name}-{cfg.algo.name}-seed{cfg.seed}"
    kwargs = {}
    if backend == "wandb":
        kwargs = {"project": cfg.logger.project, "offline": cfg.logger.wandb_mode == "offline"}
    return get_logger(
        backend, logger_name=str(Path(run_dir) / "logs"), experiment_name=name, **kwargs
    )


def train(cfg) -> dict:
    """Run one training job in Hydra's output directory; print and return its summary."""
    from hydra.core.hydra_config import HydraConfig

    from torchrl_trgppo.trainer import ConfigError, Trainer

    run_dir = HydraConfig.get().runtime.output_dir
    try:
        trainer = Trainer(cfg, run_dir, logger=None)
    except ConfigError as err:
        print(f"configuration error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    trainer.logger = make_logger(cfg, run_dir)
    summary = trainer.run(progress=bool(cfg.progress))
    print(json.dumps(summary, indent=2))
    print(f"run directory: {run_dir}")
    return summary


def train_main() -> None:
    import hydra

    hydra.main(config_path=CONFIG_DIR, config_name="config", version_base=None)(train)()


def bandit_main() -> None:
    import hydra

    from torchrl_trgppo.bandit_app import run_bandits

    hydra.main(config_path=CONFIG_DIR, config_name="bandit", version_base=None)(run_bandits)()


if __name__ == "__main__":
    train_main()
