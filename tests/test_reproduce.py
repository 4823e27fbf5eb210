"""The committed seed-0 MuJoCo runs are reproducible from their command (issue: results).

Re-running ``python examples/train.py env=<env> algo=<algo> seed=0 stop_at_frames=4096
compile=false eval.every=1 eval.episodes=1`` (the committed runs are eager and evaluated
after every update, the defaults of their day) gives the first rows of the committed
``results/mujoco/<env>/<algo>/seed0/metrics.csv``.
On the machine that produced them the rows are identical; the tolerance only absorbs
floating-point differences of another CPU of the same kind.
"""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from torchrl_trgppo.experiments.cli import register_configs
from torchrl_trgppo.experiments.config import CONFIG_DIR
from torchrl_trgppo.experiments.trainer import Trainer

register_configs()  # configs/' schema in Hydra's ConfigStore, as the app has it

RESULTS = Path(__file__).resolve().parents[1] / "results" / "mujoco"
TIMING = {"fps", "time_s", "collect_s", "prepare_s", "update_s", "eval_s"}
COMMITTED = sorted(RESULTS.glob("hopper/*/seed0/metrics.csv"))


@pytest.mark.skipif(not COMMITTED, reason="no committed hopper seed-0 runs")
@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: p.parts[-3])
def test_committed_seed0_first_rows(tmp_path, path):
    algo = path.parts[-3]
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        cfg = compose("config", overrides=["env=hopper", f"algo={algo}", "seed=0", "compile=false",
                                           "eval.every=1", "eval.episodes=1",
                                           "stop_at_frames=4096", "logger=none"])  # fmt: skip
    Trainer(cfg, tmp_path).run(progress=False)
    with open(tmp_path / "metrics.csv") as f:
        ours = list(csv.DictReader(f))
    with open(path) as f:
        committed = list(csv.DictReader(f))[: len(ours)]
    assert len(ours) == 2
    for a, b in zip(ours, committed):
        for key in a:
            if key in TIMING or key not in b:  # columns added since (eval_return)
                continue
            assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-4, abs=1e-7, nan_ok=True), (
                key
            )
