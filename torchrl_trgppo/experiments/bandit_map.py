"""Where PPO's exploration trap appears on the paper's bandits, and whether TRGPPO escapes it.

The paper (Section 6.1) reports PPO trapped on its bandits and TRGPPO almost never, but not
the setting; the authors released no bandit code. This module maps the trap rate over the
settings that decide it: actions sampled per iteration (the paper's Algorithm 1 samples
one), the initial policy, the step size, the epochs of Adam per iteration, the batch-mean
baseline, and the algorithm (PG, PPO, TRGPPO with delta from eps or a fixed delta).

Every cell of the map and every seed of a cell is one row of one tensor program: the
policies' parameters are ``[rows, ...]`` tensors, the algorithms differ only by each row's
clipping range (unbounded for PG, PPO's constant one, TRGPPO's per-sample one), and Adam is
written out with a learning rate and a number of steps per row, because
``torch.optim.Adam`` takes one learning rate per parameter group, not per row. Only the
number of actions per iteration (a tensor shape) is looped over.
"""

from __future__ import annotations

import csv
import itertools
import math
from pathlib import Path

import torch

from torchrl_trgppo.experiments.bandit import (
    DISCRETE_REWARDS,
    continuous_reward,
    wilson_interval,
)
from torchrl_trgppo.kl2clip import (
    discrete_delta_from_epsilon,
    discrete_log_bounds,
    gaussian_delta_from_epsilon,
    gaussian_log_bounds,
    truncate_log_bounds,
)

__all__ = [
    "CONTINUOUS_INITS",
    "CSV_FIELDS",
    "DISCRETE_INITS",
    "map_figure_name",
    "plot_maps",
    "read_csv",
    "redraw",
    "run_map",
    "trapped_cells",
    "write_csv",
]

_EPS = 0.2
CSV_FIELDS = ["bandit", "algo", "actions_per_iteration", "init", "lr", "epochs", "baseline",
              "delta", "seeds", "trap_rate", "ci_low", "ci_high"]  # fmt: skip
# initial policies: the logits (discrete) or the mean of N(mu, 1) (continuous)
DISCRETE_INITS = {
    "uniform": (0.0, 0.0, 0.0),
    "random": None,  # logits ~ N(0, 1) per seed, as the paper's commented-out text says
    "suboptimal": tuple(math.log(p) for p in (0.2, 0.6, 0.2)),  # Example 1's pi_0
}
CONTINUOUS_INITS = {
    "below": 0.0,  # below the sub-optimal interval (1, 2)
    "at": 1.5,  # inside it
    "above": 2.25,  # between it and the optimal interval (2.5, 5)
}
# (name, delta): "auto" is the epsilon-matched rule, a number a fixed delta
ALGOS = (("pg", None), ("ppo", None), ("trgppo", "auto"), ("trgppo", 0.03))


def _cells(inits, lrs, epochs, baselines):
    return [
        {"init": i, "lr": lr, "epochs": ep, "baseline": b, "algo": a, "delta": d}
        for i, lr, ep, b, (a, d) in itertools.product(inits, lrs, epochs, baselines, ALGOS)
    ]


def _adam(params, grads, state, lr, active, beta1=0.9, beta2=0.999, eps=1e-8):
    """Adam (torch.optim.Adam's arithmetic) with a learning rate and an on/off per row."""
    mask = active.to(grads[0].dtype)
    state["t"] = state["t"] + active.to(state["t"].dtype)
    t = state["t"].clamp_min(1)
    bias1, bias2 = 1 - beta1**t, 1 - beta2**t
    for k, (p, g) in enumerate(zip(params, grads)):
        m, v = state["m"][k], state["v"][k]
        shape = (-1,) + (1,) * (g.ndim - 1)
        on = mask.view(shape)
        m.copy_(torch.where(on > 0, beta1 * m + (1 - beta1) * g, m))
        v.copy_(torch.where(on > 0, beta2 * v + (1 - beta2) * g * g, v))
        denom = v.sqrt() / bias2.sqrt().view(shape) + eps
        step = (lr / bias1).view(shape) * m / denom
        p.sub_(on * step)


def _gaussian_bounds_shared(noise, seeds: int, delta_rows):
    """TRGPPO's Gaussian bounds when every cell of a seed draws the same whitened actions:
    solved once per seed and distinct delta (a few thousand samples), then gathered."""
    values = sorted(set(delta_rows[:, 0].tolist()))
    z = noise[:seeds, :, None]
    solved = [truncate_log_bounds(*gaussian_log_bounds(z, v, validate=False), _EPS)
              for v in values]  # fmt: skip
    low_k = torch.stack([lo for lo, _ in solved])  # [K, seeds, actions]
    high_k = torch.stack([hi for _, hi in solved])
    which = torch.bucketize(delta_rows[:, 0], torch.tensor(values, dtype=delta_rows.dtype))
    seed_of = torch.arange(len(delta_rows)) % seeds
    return low_k[which, seed_of], high_k[which, seed_of]


def _bounds(algo_id, delta_rows, log_p_or_z, adv, discrete: bool, seeds: int = 0):
    """Each row's clipping range: PG unbounded, PPO constant, TRGPPO per sample."""
    lp = log_p_or_z
    if discrete:
        auto = discrete_delta_from_epsilon(lp, adv, _EPS, dim=-1)
        delta = torch.where(torch.isnan(delta_rows), auto, delta_rows)
        low, high = truncate_log_bounds(*discrete_log_bounds(lp, delta, validate=False), _EPS)
    else:
        low, high = _gaussian_bounds_shared(lp, seeds, delta_rows)
    inf = torch.full_like(low, math.inf)
    ppo_low = torch.full_like(low, math.log1p(-_EPS))
    ppo_high = torch.full_like(low, math.log1p(_EPS))
    is_pg, is_ppo = algo_id == 0, algo_id == 1
    low = torch.where(is_pg, -inf, torch.where(is_ppo, ppo_low, low))
    high = torch.where(is_pg, inf, torch.where(is_ppo, ppo_high, high))
    return low, high


def _surrogate_weight(log_ratio, adv, low, high):
    """``d/dtheta min(r A, clip(r, l, u) A) = w * dlog pi/dtheta`` with ``w = r A`` where the
    unclipped branch is the one taken, else 0 (the clipped branch has no gradient)."""
    ratio = log_ratio.exp()
    frozen = ((adv > 0) & (log_ratio > high)) | ((adv < 0) & (log_ratio < low))
    return torch.where(frozen, torch.zeros_like(ratio), ratio * adv)


def _run_cells(problem, cells, actions, seeds, iterations, seed):
    """Trap rate of every cell: one tensor program over cells x seeds.

    The surrogate's gradient is written out (:func:`_surrogate_weight` times the score
    function), which at a million samples per step is several times cheaper than
    autograd. The discrete bandit's rewards depend on the arm alone, so its samples are
    counted per arm: the objective, the advantages and the per-batch delta rule only see
    (arm, count).
    """
    n = len(cells) * seeds
    g = torch.Generator().manual_seed(seed)
    dt = torch.float64

    def per_row(values):
        return torch.tensor(values, dtype=dt).repeat_interleave(seeds)

    lr = per_row([c["lr"] for c in cells])
    epochs = per_row([c["epochs"] for c in cells])
    baseline = per_row([float(c["baseline"]) for c in cells])[:, None]
    algo_id = per_row([{"pg": 0, "ppo": 1, "trgppo": 2}[c["algo"]] for c in cells])[:, None]
    auto = gaussian_delta_from_epsilon(_EPS, 1, side="lower")  # as results/bandit's main runs
    deltas = []
    for c in cells:
        if c["delta"] == "auto":
            deltas.append(math.nan if problem == "discrete" else auto)
        else:  # a fixed delta (PG and PPO rows: any, their range is replaced)
            deltas.append(float(c["delta"]) if c["delta"] is not None else 0.01)
    delta_rows = per_row(deltas)[:, None]
    # the same seeds (initial draws, samples) in every cell: paired comparisons
    if problem == "discrete":
        random_logits = torch.randn(seeds, 3, generator=g, dtype=dt).repeat(len(cells), 1)
        fixed = torch.tensor(
            [DISCRETE_INITS[c["init"]] or (0.0, 0.0, 0.0) for c in cells], dtype=dt
        ).repeat_interleave(seeds, 0)
        is_random = per_row([float(DISCRETE_INITS[c["init"]] is None) for c in cells])[:, None]
        params = [torch.where(is_random > 0, random_logits, fixed)]
    else:
        params = [
            per_row([CONTINUOUS_INITS[c["init"]] for c in cells])[:, None],
            torch.zeros(n, 1, dtype=dt),
        ]
    state = {
        "t": torch.zeros(n, dtype=dt),
        "m": [torch.zeros_like(p) for p in params],
        "v": [torch.zeros_like(p) for p in params],
    }
    rewards = torch.tensor(DISCRETE_REWARDS, dtype=dt).expand(n, 3)
    max_epochs = int(epochs.max())
    for _ in range(iterations):
        if problem == "discrete":
            old_logp = torch.log_softmax(params[0], -1)
            # one uniform per sample shared by all cells of a seed, inverted per row
            u = torch.rand(seeds, actions, generator=g, dtype=dt).repeat(len(cells), 1)
            cdf = old_logp.exp().cumsum(-1)
            act = (u[..., None] > cdf[:, None, :-1]).sum(-1)
            counts = torch.nn.functional.one_hot(act, 3).sum(1).to(dt)  # [n, 3]
            weight = counts / actions
            mean_r = (weight * rewards).sum(-1, keepdim=True)
            adv = rewards - baseline * mean_r  # per arm
            present = counts > 0
            # the per-batch rule over the arms that were sampled (an absent arm: A = 0)
            low, high = _bounds(algo_id, delta_rows, old_logp, torch.where(present, adv, 0),
                                discrete=True)  # fmt: skip
        else:
            noise = torch.randn(seeds, actions, generator=g, dtype=dt).repeat(len(cells), 1)
            mu, sigma = params[0], params[1].exp()
            act = mu + sigma * noise
            r = continuous_reward(act)
            adv = r - baseline * r.mean(-1, keepdim=True)
            old_lp = -0.5 * noise * noise - params[1]  # up to a constant
            low, high = _bounds(algo_id, delta_rows, noise, adv, discrete=False, seeds=seeds)
        for e in range(max_epochs):
            active = epochs > e
            if problem == "discrete":
                logp = torch.log_softmax(params[0], -1)
                w = weight * _surrogate_weight(logp - old_logp, adv, low, high)
                # d log pi_a / d theta_j = [a = j] - pi_j, summed over arms with weights w
                grad = w - w.sum(-1, keepdim=True) * logp.exp()
                grads = [-grad]
            else:
                mu, log_sigma = params
                z = (act - mu) / log_sigma.exp()
                lp = -0.5 * z * z - log_sigma
                w = _surrogate_weight(lp - old_lp, adv, low, high) / actions
                grads = [
                    -(w * z / log_sigma.exp()).sum(-1, keepdim=True),
                    -(w * (z * z - 1)).sum(-1, keepdim=True),
                ]
            _adam(params, grads, state, lr, active)
    if problem == "discrete":
        # not escaped unless the optimal arm is strictly the most probable (a uniform
        # policy that never moved is trapped, not saved by argmax's first index)
        trapped = params[0][:, 0] <= params[0][:, 1:].amax(-1)
    else:
        m = params[0][:, 0]
        trapped = (m <= 2.5) | (m >= 5.0)
    return trapped.view(len(cells), seeds).to(dt).mean(-1)


def run_map(
    problem: str,
    actions_per_iteration=(1, 4, 16, 64),
    inits=None,
    lrs=(0.01, 0.03, 0.1),
    epochs=(1, 4, 10),
    baselines=(False, True),
    seeds: int = 100,
    iterations: int = 300,
    seed: int = 0,
) -> list[dict]:
    """The trap-rate map of one bandit: one row (:data:`CSV_FIELDS`) per cell.

    Args:
        problem: ``"discrete"`` (arms with rewards 1, 0.5, -50) or ``"continuous"``.
        actions_per_iteration: actions sampled per iteration (Algorithm 1: one).
        inits: initial policies, names of :data:`DISCRETE_INITS` / :data:`CONTINUOUS_INITS`.
        lrs, epochs, baselines: Adam's step size, Adam steps per iteration, and whether the
            advantage is the reward minus the batch mean (with one action that is 0).
        seeds: seeds per cell; a seed is trapped when, after ``iterations``, its most
            probable arm is not strictly the best (discrete) or its mean lies outside
            (2.5, 5).
        iterations: iterations per run.
        seed: the generator's seed; every cell sees the same initial draws and samples.

    Example:
        >>> rows = run_map("discrete", actions_per_iteration=(4,), inits=("suboptimal",),
        ...                lrs=(0.1,), epochs=(4,), baselines=(False,), seeds=8,
        ...                iterations=5)
        >>> sorted({(r["algo"], r["delta"]) for r in rows})
        [('pg', ''), ('ppo', ''), ('trgppo', '0.03'), ('trgppo', 'auto')]
    """
    if problem not in ("discrete", "continuous"):
        raise ValueError(f"problem must be 'discrete' or 'continuous', got {problem!r}.")
    known = DISCRETE_INITS if problem == "discrete" else CONTINUOUS_INITS
    inits = tuple(known) if inits is None else tuple(inits)
    for name in inits:
        if name not in known:
            raise ValueError(f"init must be one of {tuple(known)} for {problem}, got {name!r}.")
    for name, values in (("actions_per_iteration", actions_per_iteration), ("epochs", epochs)):
        if any(int(v) != v or v < 1 for v in values):
            raise ValueError(f"{name} must be positive integers, got {tuple(values)}.")
    if any(not (lr > 0) for lr in lrs) or seeds < 1 or iterations < 1:
        raise ValueError("lrs must be positive and seeds, iterations at least 1.")
    rows = []
    cells = _cells(inits, lrs, epochs, baselines)
    for actions in actions_per_iteration:
        rates = _run_cells(problem, cells, int(actions), seeds, iterations, seed)
        for c, rate in zip(cells, rates.tolist()):
            lo, hi = wilson_interval(rate * seeds, seeds)
            rows.append({
                "bandit": problem, "algo": c["algo"], "actions_per_iteration": int(actions),
                "init": c["init"], "lr": c["lr"], "epochs": c["epochs"],
                "baseline": c["baseline"], "delta": "" if c["delta"] is None else str(c["delta"]),
                "seeds": seeds, "trap_rate": rate, "ci_low": lo, "ci_high": hi,
            })  # fmt: skip
    return rows


def write_csv(rows: list[dict], path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.4f}" if isinstance(r[k], float) and k != "lr" else r[k])
                        for k in CSV_FIELDS})  # fmt: skip


def _setting(r):
    return (r["bandit"], r["actions_per_iteration"], r["init"], r["lr"], r["epochs"],
            r["baseline"])  # fmt: skip


def trapped_cells(rows: list[dict], threshold: float = 0.2) -> list[dict]:
    """The settings where PPO's trap rate is at least ``threshold``, every algorithm's beside.

    Cells with one action per iteration and the batch-mean baseline are left out: their
    advantage is 0, nothing moves, and "trapped" only describes the initial policy.
    """
    by = {}
    for r in rows:
        if r["actions_per_iteration"] == 1 and r["baseline"]:
            continue
        name = r["algo"] if not r["delta"] else f"{r['algo']} ({r['delta']})"
        by.setdefault(_setting(r), {})[name] = r
    out = []
    for key, algos in by.items():
        if algos["ppo"]["trap_rate"] >= threshold:
            rates = {k: v["trap_rate"] for k, v in algos.items()}
            ci = {k: (v["ci_low"], v["ci_high"]) for k, v in algos.items()}
            out.append({"setting": key, **rates, "ci": ci})
    return out


def read_csv(path) -> list[dict]:
    """The rows :func:`write_csv` wrote, with their types back (to redraw the figures
    without running the map again)."""
    ints, floats = ("actions_per_iteration", "epochs", "seeds"), ("lr", "trap_rate", "ci_low",
                                                                   "ci_high")  # fmt: skip
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            row = dict(r)
            for k in ints:
                row[k] = int(row[k])
            for k in floats:
                row[k] = float(row[k])
            row["baseline"] = row["baseline"] == "True"
            rows.append(row)
    return rows


def map_figure_name(problem: str, baseline: bool) -> str:
    """The file of one map figure: one per bandit and baseline setting."""
    return f"sensitivity_{problem}_{'baseline' if baseline else 'no_baseline'}.png"


def plot_maps(rows: list[dict], out_dir, problem: str) -> list[Path]:
    """PPO's trap rate and PPO minus TRGPPO (delta from eps) per cell, as heatmaps: one
    figure per baseline setting (:func:`map_figure_name`), written into ``out_dir``.

    A figure has a row per initial policy and two panels a row (PPO's trap rate, then
    PPO's minus TRGPPO's); inside a panel, actions per iteration across and step size x
    epochs down. Red: TRGPPO trapped less often than PPO. Drawn to be read at a page's
    width: 8 inches at 110 dpi, labels of 8 points and more.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r["bandit"] == problem]
    acts = sorted({r["actions_per_iteration"] for r in rows})
    inits = list(dict.fromkeys(r["init"] for r in rows))
    lrs = sorted({r["lr"] for r in rows})
    eps_list = sorted({r["epochs"] for r in rows})
    ys = list(itertools.product(lrs, eps_list))
    index = {(_setting(r), r["algo"], r["delta"]): r["trap_rate"] for r in rows}
    written = []
    for baseline in sorted({r["baseline"] for r in rows}):
        fig, axes = plt.subplots(len(inits), 2, figsize=(8.0, 0.4 + 3.4 * len(inits)),
                                 dpi=110, squeeze=False)  # fmt: skip
        for ii, init in enumerate(inits):
            ppo = torch.full((len(ys), len(acts)), math.nan)
            diff = torch.full_like(ppo, math.nan)
            for yi, (lr, ep) in enumerate(ys):
                for xi, a in enumerate(acts):
                    key = (problem, a, init, lr, ep, baseline)
                    p, t = index.get((key, "ppo", "")), index.get((key, "trgppo", "auto"))
                    if p is not None and t is not None:
                        ppo[yi, xi], diff[yi, xi] = p, p - t
            for k, (data, cmap, vmin, title) in enumerate((
                (ppo, "viridis", 0.0, "PPO trap rate"),
                (diff, "RdBu_r", -1.0, "PPO - TRGPPO"),
            )):  # fmt: skip
                ax = axes[ii][k]
                im = ax.imshow(data.numpy(), cmap=cmap, vmin=vmin, vmax=1.0, aspect="auto")
                for (yi, xi), v in zip(itertools.product(range(len(ys)), range(len(acts))),
                                       data.flatten().tolist()):  # fmt: skip
                    if not math.isnan(v):
                        # dark text on the light cells, light on the dark ones
                        light = (v > 0.5) if k == 0 else (abs(v) < 0.5)
                        ax.text(xi, yi, f"{v:.2f}", ha="center", va="center", fontsize=8,
                                color="black" if light else "white")  # fmt: skip
                ax.set_xticks(range(len(acts)), [str(a) for a in acts], fontsize=8)
                ax.set_yticks(range(len(ys)), [f"lr {lr}, {ep} ep" for lr, ep in ys],
                              fontsize=8)  # fmt: skip
                ax.set_title(f"{title}, init {init}", fontsize=9)
                ax.set_xlabel("actions per iteration", fontsize=8)
                bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
                bar.ax.tick_params(labelsize=8)
        with_or_not = "with the batch-mean baseline" if baseline else "no baseline"
        fig.suptitle(f"{problem} bandit, {with_or_not}: where PPO is trapped, and "
                     f"TRGPPO's difference", fontsize=10)  # fmt: skip
        fig.tight_layout()
        path = Path(out_dir) / map_figure_name(problem, baseline)
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    return written


def main(out_dir="results/bandit", seeds: int = 100, iterations: int = 300) -> list[dict]:
    """Both maps: ``sensitivity.csv`` and the heatmap figures (:func:`plot_maps`) in
    ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for problem in ("discrete", "continuous"):
        rows += run_map(problem, seeds=seeds, iterations=iterations)
        plot_maps(rows, out, problem)
    write_csv(rows, out / "sensitivity.csv")
    return rows


def redraw(out_dir) -> list[Path]:
    """The map's figures again from ``out_dir/sensitivity.csv`` (no run)."""
    rows = read_csv(Path(out_dir) / "sensitivity.csv")
    return [p for problem in dict.fromkeys(r["bandit"] for r in rows)
            for p in plot_maps(rows, out_dir, problem)]  # fmt: skip


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(
        description="Redraw the bandit sensitivity map's figures from a run folder's "
        "sensitivity.csv (python examples/bandit.py writes both)."
    )
    parser.add_argument("run_dir", help="the folder holding sensitivity.csv")
    for path in redraw(parser.parse_args().run_dir):
        print(f"wrote {path}")
