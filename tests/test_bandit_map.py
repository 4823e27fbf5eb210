"""The bandit sensitivity map: batched cells are independent runs, and its parts are exact."""

from __future__ import annotations

import csv
import math

import pytest
import torch

from torchrl_trgppo.experiments import bandit_map as M


def small(problem, **kw):
    args = dict(actions_per_iteration=(4,), lrs=(0.1,), epochs=(4,), baselines=(False,),
                seeds=16, iterations=30)  # fmt: skip
    args.update(kw)
    return M.run_map(problem, **args)


@pytest.mark.parametrize("problem", ["discrete", "continuous"])
def test_cells_batched_together_equal_cells_run_alone(problem):
    """No cross-talk: a cell's trap rate does not depend on the other cells in the tensor."""
    inits = list(M.DISCRETE_INITS if problem == "discrete" else M.CONTINUOUS_INITS)
    together = small(problem, inits=inits, lrs=(0.03, 0.1), epochs=(1, 4))
    for init in inits:
        alone = small(problem, inits=(init,), lrs=(0.1,), epochs=(4,))
        for row in alone:
            match = [r for r in together if (r["init"], r["lr"], r["epochs"], r["algo"],
                                             r["delta"]) == (init, 0.1, 4, row["algo"],
                                                             row["delta"])]  # fmt: skip
            assert len(match) == 1 and match[0]["trap_rate"] == row["trap_rate"]


def test_the_map_separates_settings():
    rows = small("continuous", inits=("below",), lrs=(0.01, 0.1), epochs=(10,), iterations=60)
    rate = {(r["lr"], r["algo"], r["delta"]): r["trap_rate"] for r in rows}
    # PG with a large step collapses onto the sub-optimal interval; a small step has not
    # left the start yet after 60 iterations: trapped too (the mean is outside (2.5, 5))
    assert rate[(0.1, "pg", "")] >= 0.8
    assert all(0 <= v <= 1 for v in rate.values())
    assert len({round(v, 3) for v in rate.values()}) > 1  # the cells differ


def test_one_action_with_a_baseline_learns_nothing():
    rows = small("discrete", inits=("uniform",), baselines=(True,), actions_per_iteration=(1,))
    # advantage = reward - mean of one reward = 0: the uniform policy stays tied, trapped
    assert all(r["trap_rate"] == 1.0 for r in rows)


def test_written_out_gradient_equals_autograd():
    torch.manual_seed(0)
    theta = torch.randn(5, 3, dtype=torch.float64, requires_grad=True)
    old = torch.log_softmax(theta.detach() + 0.3 * torch.randn(5, 3, dtype=torch.float64), -1)
    weight = torch.rand(5, 3, dtype=torch.float64)
    adv = torch.randn(5, 3, dtype=torch.float64)
    low = torch.full((5, 3), math.log(0.8), dtype=torch.float64)
    high = torch.full((5, 3), math.log(1.2), dtype=torch.float64)
    logp = torch.log_softmax(theta, -1)
    lr = logp - old
    obj = (weight * torch.minimum(lr.exp() * adv,
                                  lr.clamp(low, high).exp() * adv)).sum()  # fmt: skip
    (auto,) = torch.autograd.grad(obj, theta)
    w = weight * M._surrogate_weight(lr.detach(), adv, low, high)
    mine = w - w.sum(-1, keepdim=True) * logp.detach().exp()
    torch.testing.assert_close(mine, auto)


def test_rowwise_adam_equals_torch_adam():
    torch.manual_seed(0)
    p0 = torch.randn(3, 2, dtype=torch.float64)
    lrs = torch.tensor([0.1, 0.01, 0.05], dtype=torch.float64)
    mine = [p0.clone()]
    state = {"t": torch.zeros(3, dtype=torch.float64), "m": [torch.zeros_like(p0)],
             "v": [torch.zeros_like(p0)]}  # fmt: skip
    refs = [p0[i].clone().requires_grad_() for i in range(3)]
    opts = [torch.optim.Adam([refs[i]], lr=float(lrs[i])) for i in range(3)]
    for step in range(5):
        g = torch.randn(3, 2, dtype=torch.float64)
        active = torch.tensor([True, step < 2, True])
        M._adam(mine, [g], state, lrs, active)
        for i in range(3):
            if bool(active[i]):
                refs[i].grad = g[i].clone()
                opts[i].step()
    torch.testing.assert_close(mine[0], torch.stack([r.detach() for r in refs]))


def test_csv_columns_and_bad_settings(tmp_path):
    rows = small("discrete", inits=("suboptimal",), iterations=3)
    M.write_csv(rows, tmp_path / "s.csv")
    with open(tmp_path / "s.csv") as f:
        got = list(csv.DictReader(f))
    assert list(got[0]) == [
        "bandit", "algo", "actions_per_iteration", "init", "lr", "epochs", "baseline", "delta",
        "seeds", "trap_rate", "ci_low", "ci_high",
    ]  # fmt: skip
    assert len(got) == 4 and {r["algo"] for r in got} == {"pg", "ppo", "trgppo"}
    with pytest.raises(ValueError, match="init"):
        M.run_map("discrete", inits=("below",))
    with pytest.raises(ValueError, match="problem"):
        M.run_map("ternary")
    with pytest.raises(ValueError, match="actions_per_iteration"):
        M.run_map("discrete", actions_per_iteration=(0,))


def test_the_csv_reads_back_and_redraws_one_figure_per_bandit_and_baseline(tmp_path):
    """write_csv then read_csv gives the rows back, types and all (up to the CSV's four
    decimals); redraw writes one figure per bandit and baseline setting, two panels a
    row (8 inches wide at 110 dpi), a row per initial policy."""
    from PIL import Image

    rows = small("discrete", inits=("uniform", "suboptimal"), baselines=(False, True),
                 iterations=10, seeds=4)  # fmt: skip
    rows += small("continuous", inits=("below",), iterations=10, seeds=4)
    M.write_csv(rows, tmp_path / "sensitivity.csv")
    back = M.read_csv(tmp_path / "sensitivity.csv")
    assert len(back) == len(rows)
    for got, want in zip(back, rows):
        for key in M.CSV_FIELDS:
            if isinstance(want[key], float):
                assert got[key] == pytest.approx(want[key], abs=5e-5), key
            else:
                assert got[key] == want[key] and type(got[key]) is type(want[key]), key
    paths = M.redraw(tmp_path)
    names = sorted(p.name for p in paths)
    assert names == sorted([
        M.map_figure_name("discrete", False), M.map_figure_name("discrete", True),
        M.map_figure_name("continuous", False),
    ])  # fmt: skip
    for path in paths:
        width, height = Image.open(path).size
        assert width == 880
        inits = 2 if "discrete" in path.name else 1
        assert height == round(110 * (0.4 + 3.4 * inits))
