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
