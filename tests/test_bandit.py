"""The bandit experiments, on few seeds: they can fail."""

from __future__ import annotations

import pytest

from torchrl_trgppo.experiments import bandit


def test_example1_exact_values():
    ppo = bandit.example1_delta(2, "ppo")
    trg = bandit.example1_delta(2, "trgppo")
    assert ppo[0] == pytest.approx(0.8) and ppo[1] == pytest.approx(0.824, abs=1e-12)
    # the paper's exploration theorem: TRGPPO's Delta_t never above PPO's
    assert trg[0] == pytest.approx(0.8) and trg[1] < ppo[1] and trg[2] < ppo[2]
    # PPO drifts away from the optimum (Example 1): Delta increases
    assert ppo[2] > ppo[1] > ppo[0]


@pytest.mark.slow
def test_discrete_bandit_learns_the_optimal_arm():
    for algo in bandit.ALGORITHMS:
        out = bandit.run_discrete(algo, seeds=20, iterations=300, batch=16, epochs=10, lr=0.03)
        assert out["trap_rate"] <= 0.2, algo
        assert out["expected_reward"][-1].median() > 0.9, algo


def test_continuous_bandit_trgppo_escapes_where_pg_is_trapped():
    common = dict(seeds=20, iterations=300, batch=16, epochs=10, lr=0.1, baseline=False)
    pg = bandit.run_continuous("pg", **common)["trap_rate"]
    ppo = bandit.run_continuous("ppo", **common)["trap_rate"]
    trg = bandit.run_continuous("trgppo", **common)["trap_rate"]
    assert pg >= 0.8  # the unconstrained gradient collapses onto the first reward it finds
    assert trg < pg and trg <= ppo


def test_bad_algo_is_named():
    with pytest.raises(ValueError, match="algo"):
        bandit.run_discrete("sac", seeds=2, iterations=2)


@pytest.mark.parametrize(
    "override,named",
    [
        ("+bogus=1", "bogus is not a setting"),
        ("lr=-1", "lr must be a positive"),
        ("map.lrs=[]", "map.lrs must be a non-empty list"),
        ("fixed_deltas=[0]", "fixed_deltas[0]"),
        ("lr=abc", "lr=abc"),  # refused by Hydra's composition: exit 2 all the same
    ],
)
def test_the_bandit_app_refuses_a_setting_before_any_work(tmp_path, override, named):
    """Every bandit setting is checked before the first run: one line naming it, exit
    status 2, nothing written in the run folder."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, str(root / "examples" / "bandit.py"), override,
         f"hydra.run.dir={tmp_path / 'run'}"],
        capture_output=True, text=True, timeout=120, cwd=root,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr[-2000:]
    assert named in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "run" / "summary.json").exists()
    assert not list((tmp_path / "run").glob("*.png"))


def test_the_bandit_app_ends_in_words(tmp_path):
    """Its last lines: each bandit's trap rates with 95% intervals, Example 1, the map's
    count, the wall time and the folder."""
    from torchrl_trgppo.experiments.bandit import summary_lines

    rate = {"trap_rate": 0.25, "trap_rate_ci95": [0.1, 0.5], "seeds": 4}
    summary = {
        "settings": {"seeds": 4, "iterations": 20, "batch": 16, "epochs": 10, "lr": 0.1,
                     "delta": "auto"},
        "discrete": {"ppo": rate, "trgppo_delta0.01": rate},
        "continuous": {"ppo": rate},
        "example1": {"ppo": [0.8, 0.9], "trgppo": [0.8, 0.95]},
        "map": {"trapped_cells": [{"ppo": 0.5, "trgppo (auto)": 0.1}]},
    }  # fmt: skip
    lines = summary_lines(summary, tmp_path, 90.0)
    text = "\n".join(lines)
    assert "ppo 0.25 [0.10, 0.50]" in text and "trgppo delta=0.01" in text
    assert "Delta_1 PPO 0.900, TRGPPO 0.950" in text
    assert "in 1 cells; TRGPPO (delta from eps) below 20% in 1 of them" in text
    assert "wall time 1.5 min" in text and str(tmp_path) in lines[-1]
    assert "{" not in text  # no JSON
