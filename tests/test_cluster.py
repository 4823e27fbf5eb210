"""The cluster path: a multirun through Hydra's submitit launcher (issue 28, item 5).

``hydra/launcher=submitit_local`` runs each job through submitit's local executor, the code
path ``hydra/launcher=slurm`` takes on a SLURM cluster (pickled task function, a fresh
process per job that composes the typed configuration again)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_a_two_job_multirun_through_submitit(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    cmd = [sys.executable, str(ROOT / "examples" / "train.py"), "-m",
           "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10",
           "hydra.launcher.cpus_per_task=1", f"hydra.sweep.dir={tmp_path}", "env=cartpole",
           "seed=0,1", "total_frames=512", "ppo.frames_per_batch=256", "progress=false",
           "logger=none", "compile=false"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    for seed in (0, 1):
        run = tmp_path / "modern" / "cartpole" / "trgppo" / f"seed{seed}"
        summary = json.loads((run / "summary.json").read_text())
        assert (summary["seed"], summary["status"], summary["frames"]) == (seed, "complete", 512)
        with open(run / "metrics.csv") as f:
            assert [int(r["iteration"]) for r in csv.DictReader(f)] == [1, 2]
        assert (run / ".hydra" / "config.yaml").is_file() and (run / "checkpoint.pt").is_file()
    assert list(tmp_path.glob(".submitit/*"))  # the jobs went through submitit
