"""The paper's didactic bandits: PPO's exploration trap and TRGPPO's way out (Section 6.1).

Two problems, batched over seeds (every seed is an independent row of the parameters):

* **discrete**: three arms with rewards ``(1, 0.5, -50)`` (optimal, sub-optimal, worst),
  a Gibbs policy ``pi(a) ~ exp(theta_a)`` with ``theta ~ N(0, 1)``;
* **continuous**: reward 0.5 on (1, 2), 1 on (2.5, 5), 0 elsewhere; a Gaussian policy
  ``N(mu, sigma)`` with ``mu ~ N(0, 1)`` and ``sigma = 1`` at the start.

Three algorithms share one iteration: sample ``batch`` actions from the current policy,
take ``advantage = reward - mean(reward)`` (a batch baseline), then ``epochs`` Adam steps
of ``lr`` on the surrogate

* ``pg``: vanilla policy gradient, the unclipped ratio ``r * A``;
* ``ppo``: ``min(r A, clip(r, 1-eps, 1+eps) A)`` with eps = 0.2;
* ``trgppo``: the same with each sample's own range from
  :func:`~torchrl_trgppo.discrete_log_bounds` / :func:`~torchrl_trgppo.gaussian_log_bounds`,
  truncated with eps.

The paper does not say how each iteration optimises the surrogate, and the outcome
depends on it; :mod:`torchrl_trgppo.experiments.bandit_map` maps that dependence.
:func:`example1_delta` computes the exploration measure of the paper's Algorithm 1 /
Example 1 exactly.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from torchrl_trgppo.kl2clip import (
    bernoulli_kl,
    discrete_delta_from_epsilon,
    discrete_log_bounds,
    gaussian_delta_from_epsilon,
    gaussian_log_bounds,
    truncate_log_bounds,
)

__all__ = [
    "ALGORITHMS",
    "DISCRETE_REWARDS",
    "continuous_expected_reward",
    "continuous_reward",
    "example1_delta",
    "plot_curves",
    "run_continuous",
    "run_discrete",
    "summarize_run",
    "summary_lines",
    "wilson_interval",
    "write_readme",
]

ALGORITHMS = ("pg", "ppo", "trgppo")
DISCRETE_REWARDS = (1.0, 0.5, -50.0)
_EPS = 0.2


def continuous_reward(a: torch.Tensor) -> torch.Tensor:
    """0.5 on (1, 2), 1 on (2.5, 5), 0 elsewhere."""
    return 0.5 * ((a > 1) & (a < 2)).to(a.dtype) + ((a > 2.5) & (a < 5)).to(a.dtype)


def continuous_expected_reward(mu: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """E[reward] under N(mu, sigma), in closed form."""
    cdf = torch.distributions.Normal(mu, sigma).cdf
    return 0.5 * (cdf(torch.full_like(mu, 2.0)) - cdf(torch.full_like(mu, 1.0))) + (
        cdf(torch.full_like(mu, 5.0)) - cdf(torch.full_like(mu, 2.5))
    )


def _surrogate(log_ratio, adv, algo, log_low=None, log_high=None):
    """Per-sample objective to maximise (PPO's Eq. 1 with constant or per-sample range)."""
    ratio = log_ratio.exp()
    if algo == "pg":
        return ratio * adv
    clipped = torch.minimum(torch.maximum(log_ratio, log_low), log_high).exp()
    return torch.minimum(ratio * adv, clipped * adv)


def _const_bounds(like):
    return (
        torch.full_like(like, math.log1p(-_EPS)),
        torch.full_like(like, math.log1p(_EPS)),
    )


def run_discrete(
    algo: str,
    seeds: int = 100,
    iterations: int = 1000,
    batch: int = 8,
    epochs: int = 10,
    lr: float = 0.01,
    delta: float | str = "auto",
    seed: int = 0,
    baseline: bool = True,
) -> dict:
    """Train on the three-armed bandit for every seed at once.

    Returns:
        A dict with ``trap_rate``, ``seeds``, ``expected_reward`` (shape
        ``[iterations + 1, seeds]``) and ``final_probs`` (``[seeds, 3]``); a seed is
        trapped when its most probable arm at the end is not the optimal one.
    """
    _check_algo(algo)
    g = torch.Generator().manual_seed(seed)
    rewards = torch.tensor(DISCRETE_REWARDS, dtype=torch.float64)
    theta = torch.randn(seeds, 3, generator=g, dtype=torch.float64).requires_grad_()
    opt = torch.optim.Adam([theta], lr=lr)
    curve = [torch.softmax(theta.detach(), -1) @ rewards]
    for _ in range(iterations):
        with torch.no_grad():
            old_logp = torch.log_softmax(theta, -1)
            actions = torch.multinomial(old_logp.exp(), batch, replacement=True, generator=g)
            r = rewards[actions]
            adv = r - r.mean(-1, keepdim=True) if baseline else r
            old_lp_a = old_logp.gather(-1, actions)
            log_low = log_high = None
            if algo == "ppo":
                log_low, log_high = _const_bounds(old_lp_a)
            elif algo == "trgppo":
                d = delta
                if d == "auto":  # the paper's per-batch rule, one batch per seed
                    d = discrete_delta_from_epsilon(old_lp_a, adv, _EPS, dim=-1)
                log_low, log_high = truncate_log_bounds(
                    *discrete_log_bounds(old_lp_a, d, validate=False), _EPS
                )
        for _ in range(epochs):
            lp_a = torch.log_softmax(theta, -1).gather(-1, actions)
            obj = _surrogate(lp_a - old_lp_a, adv, algo, log_low, log_high).mean(-1)
            opt.zero_grad()
            (-obj.sum()).backward()
            opt.step()
        curve.append(torch.softmax(theta.detach(), -1) @ rewards)
    probs = torch.softmax(theta.detach(), -1)
    trapped = probs.argmax(-1) != 0
    return {
        "trap_rate": trapped.double().mean().item(),
        "seeds": seeds,
        "expected_reward": torch.stack(curve),
        "final_probs": probs,
    }


def run_continuous(
    algo: str,
    seeds: int = 100,
    iterations: int = 1000,
    batch: int = 8,
    epochs: int = 10,
    lr: float = 0.01,
    delta: float | str = "auto",
    seed: int = 0,
    baseline: bool = True,
) -> dict:
    """Train on the continuous bandit for every seed at once.

    Returns:
        A dict with ``trap_rate``, ``seeds``, ``expected_reward`` (shape
        ``[iterations + 1, seeds]``), ``final_mu`` and ``final_sigma``; a seed is trapped
        when its final mean lies outside (2.5, 5), the optimal interval.
    """
    _check_algo(algo)
    g = torch.Generator().manual_seed(seed + 1)
    mu = torch.randn(seeds, 1, generator=g, dtype=torch.float64).requires_grad_()
    log_sigma = torch.zeros(seeds, 1, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([mu, log_sigma], lr=lr)
    # the lower side (0.0431), as the committed results/bandit were made; the upper
    # side, now the library default, gives 0.0377
    auto = gaussian_delta_from_epsilon(_EPS, 1, side="lower")
    d = auto if delta == "auto" else delta
    curve = [continuous_expected_reward(mu.detach(), log_sigma.detach().exp())[:, 0]]
    for _ in range(iterations):
        with torch.no_grad():
            sigma = log_sigma.exp()
            noise = torch.randn(seeds, batch, generator=g, dtype=torch.float64)
            actions = mu + sigma * noise
            r = continuous_reward(actions)
            adv = r - r.mean(-1, keepdim=True) if baseline else r
            old_dist = torch.distributions.Normal(mu, sigma)
            old_lp = old_dist.log_prob(actions)
            log_low = log_high = None
            if algo == "ppo":
                log_low, log_high = _const_bounds(old_lp)
            elif algo == "trgppo":
                z = noise[..., None]  # (a - mu) / sigma, one action dimension
                log_low, log_high = truncate_log_bounds(
                    *gaussian_log_bounds(z, d, validate=False), _EPS
                )
        for _ in range(epochs):
            lp = torch.distributions.Normal(mu, log_sigma.exp()).log_prob(actions)
            obj = _surrogate(lp - old_lp, adv, algo, log_low, log_high).mean(-1)
            opt.zero_grad()
            (-obj.sum()).backward()
            opt.step()
        curve.append(continuous_expected_reward(mu.detach(), log_sigma.detach().exp())[:, 0])
    final_mu = mu.detach()[:, 0]
    trapped = (final_mu <= 2.5) | (final_mu >= 5.0)
    return {
        "trap_rate": trapped.double().mean().item(),
        "seeds": seeds,
        "expected_reward": torch.stack(curve),
        "final_mu": final_mu,
        "final_sigma": log_sigma.detach().exp()[:, 0],
    }


def _check_algo(algo: str) -> None:
    if algo not in ALGORITHMS:
        raise ValueError(f"algo must be one of {ALGORITHMS}, got {algo!r}.")


# ------------------------------------------------------------------------------ Example 1


def _algorithm1_step(pi: torch.Tensor, a: int, rewards, algo: str, eps: float = _EPS):
    """One step of the paper's Algorithm 1 (its Eq. for pi_new) after sampling arm ``a``.

    PPO uses ``(1-eps, 1+eps)``; TRGPPO the truncated bounds of
    :func:`~torchrl_trgppo.discrete_log_bounds` with the largest delta the paper's
    exploration theorem allows, ``delta = g(max_{a in A_subopt} pi(a), 1+eps)``, so that its
    range on the sub-optimal arm is PPO's and wider on the rarer ones (where
    ``pi(a_subopt) (1+eps) >= 1`` no policy reaches ``1+eps`` there and the range is PPO's).

    Normalisation (the paper leaves it open): the update moves mass between arms and
    keeps the sum at 1; a probability pushed below 0 is set to 0 and the vector
    renormalised.
    """
    n = len(pi)
    p = pi[a]
    if algo == "ppo":
        low, high = 1 - eps, 1 + eps
    else:
        p_sub = pi[1]
        if p_sub * (1 + eps) < 1:
            delta = bernoulli_kl(p_sub.log(), (p_sub * (1 + eps)).log())
        else:  # 1+eps is out of reach on that arm: PPO's range (as the per-batch rule does)
            delta = torch.tensor(1e-12, dtype=pi.dtype)
        log_low, log_high = truncate_log_bounds(
            *discrete_log_bounds(p.log().reshape(1), delta.reshape(1)), eps
        )
        low, high = log_low.exp()[0], log_high.exp()[0]
    new = pi.clone()
    if rewards[a] > 0:
        gain = p * high - p
        new = new - gain / (n - 1)
        new[a] = p * high
    elif rewards[a] < 0:
        loss = p * (1 - low)
        new = new + loss / (n - 1)
        new[a] = p * low
    new = new.clamp_min(0)
    return new / new.sum()


def example1_delta(steps: int = 6, algo: str = "ppo", pi0=(0.2, 0.6, 0.2)) -> list[float]:
    """``Delta_t = 1 - E[pi_t(a_opt)]`` of the paper's Example 1, exactly, ``t = 0..steps``.

    Enumerates every sequence of sampled arms (3^t of them) with its probability.

    Example:
        >>> [round(x, 3) for x in example1_delta(1, "ppo")]
        [0.8, 0.824]
    """
    if algo not in ("ppo", "trgppo"):
        raise ValueError(f"algo must be 'ppo' or 'trgppo', got {algo!r}.")
    rewards = DISCRETE_REWARDS
    frontier = [(1.0, torch.tensor(pi0, dtype=torch.float64))]
    out = [1.0 - float(frontier[0][1][0])]
    for _ in range(steps):
        nxt = []
        for w, pi in frontier:
            for a in range(3):
                if pi[a] > 0:
                    nxt.append((w * float(pi[a]), _algorithm1_step(pi, a, rewards, algo)))
        frontier = nxt
        out.append(1.0 - sum(w * float(pi[0]) for w, pi in frontier))
    return out


# ------------------------------------------------------------------------------ reporting


def wilson_interval(successes: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a proportion (the spread of a trap rate over seeds)."""
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize_run(out: dict) -> dict:
    """JSON-ready numbers of one :func:`run_discrete` / :func:`run_continuous` result."""
    n = out["seeds"]
    final = out["expected_reward"][-1]
    lo, hi = wilson_interval(out["trap_rate"] * n, n)
    return {
        "trap_rate": out["trap_rate"],
        "trap_rate_ci95": [lo, hi],
        "seeds": n,
        "final_expected_reward_mean": final.mean().item(),
        "final_expected_reward_std": final.std().item(),
    }


def summary_lines(summary: dict, out_dir, seconds: float) -> list[str]:
    """The bandit app's last lines, in words: each bandit's trap rates with their 95%
    intervals, Example 1's last exploration measure, the map's count of cells where PPO
    is trapped (and in how many of them TRGPPO is not), the wall time and what was
    written where (the numbers are in ``summary.json``)."""
    s = summary["settings"]

    def rate(r):
        lo, hi = r["trap_rate_ci95"]
        return f"{r['trap_rate']:.2f} [{lo:.2f}, {hi:.2f}]"

    lines = [f"bandits: {s['seeds']} seeds, {s['iterations']} iterations, {s['batch']} "
             f"actions per iteration, {s['epochs']} Adam steps of {s['lr']}, delta "
             f"{s['delta']}; trap rate [95% interval]:"]  # fmt: skip
    for problem in ("discrete", "continuous"):
        results = summary.get(problem, {})
        parts = [f"{name.replace('_delta', ' delta=')} {rate(r)}" for name, r in results.items()]
        lines.append(f"  {problem:10s} " + ", ".join(parts))
    ex = summary.get("example1")
    if ex:
        last = len(ex["ppo"]) - 1
        lines.append(f"  Example 1: Delta_{last} PPO {ex['ppo'][-1]:.3f}, TRGPPO "
                     f"{ex['trgppo'][-1]:.3f}")  # fmt: skip
    cells = summary.get("map", {}).get("trapped_cells")
    if cells is not None:
        escaped = sum(c.get("trgppo (auto)", 1.0) < 0.2 for c in cells)
        lines.append(f"  sensitivity map: PPO trapped on at least 20% of the seeds in "
                     f"{len(cells)} cells; TRGPPO (delta from eps) below 20% in {escaped} "
                     f"of them")  # fmt: skip
    lines.append(f"  wall time {seconds / 60:.1f} min")
    lines.append(f"  wrote summary.json, README.md, sensitivity.csv and the figures to {out_dir}")
    return lines


def plot_curves(curves: dict, out_png, title: str) -> None:
    """Expected reward during training: mean over seeds, shaded 25-75% quantiles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    for name, curve in curves.items():
        x = torch.arange(curve.shape[0])
        q = torch.quantile(curve, torch.tensor([0.25, 0.75], dtype=curve.dtype), dim=1)
        ax.plot(x, curve.mean(1), label=name, lw=1.4)
        ax.fill_between(x, q[0], q[1], alpha=0.2)
    ax.set_xlabel("iteration")
    ax.set_ylabel("expected reward")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)


def write_readme(summary: dict, path, command: str) -> str:
    """``results/bandit/README.md``: the trap rates, Example 1 and the grid as tables."""
    s = summary["settings"]
    lines = [
        "# The paper's bandits, measured",
        "",
        f"Command: `{command}`",
        "",
        f"Setting: {s['seeds']} seeds, {s['iterations']} iterations, {s['batch']} actions per "
        f"iteration, {s['epochs']} Adam steps of {s['lr']} per iteration, "
        f"{'reward minus batch mean' if s['baseline'] else 'raw reward'} as advantage, "
        f"eps = 0.2, delta = {s['delta']} (discrete: the paper's per-batch rule; continuous: "
        "the mode-matched rule, 0.0431).",
        "",
        "| bandit | algorithm | trap rate | 95% interval | final expected reward (mean ± std) |",
        "|---|---|---|---|---|",
    ]
    for problem in ("discrete", "continuous"):
        for algo, r in summary[problem].items():
            lo, hi = r["trap_rate_ci95"]
            lines.append(
                f"| {problem} | {algo} | {r['trap_rate']:.2f} | [{lo:.2f}, {hi:.2f}] | "
                f"{r['final_expected_reward_mean']:.3f} ± {r['final_expected_reward_std']:.3f} |"
            )
    lines += [
        "",
        "The paper reports PPO trapped on 30% (discrete) and 20% (continuous) of 10 trials and",
        "TRGPPO on almost none.",
        "",
        "## Example 1, exactly",
        "",
        "`Delta_t = 1 - E[pi_t(a_opt)]` of Algorithm 1 from `pi_0 = (0.2, 0.6, 0.2)`, every",
        "sequence of sampled arms enumerated. Normalisation: a probability pushed below 0 is",
        "set to 0 and the vector renormalised. TRGPPO uses the largest delta the paper's",
        "exploration theorem allows, `g(pi_t(a_subopt), 1 + eps)`.",
        "",
        "| t | " + " | ".join(str(t) for t in range(len(summary["example1"]["ppo"]))) + " |",
        "|---|" + "---|" * len(summary["example1"]["ppo"]),
    ]
    for algo in ("ppo", "trgppo"):
        vals = " | ".join(f"{v:.4f}" for v in summary["example1"][algo])
        lines.append(f"| {algo} | {vals} |")
    lines += [
        "",
        "The paper: PPO `Delta_0 = 0.8`, `Delta_1 = 0.824`, ..., `Delta_6 ~ 0.999`.",
        "",
        "## Where PPO is trapped: the sensitivity map",
        "",
        *_map_section(summary["map"]),
    ]
    text = "\n".join(lines) + "\n"
    notes = Path(path).with_name("NOTES.md")  # hand-written observations survive reruns
    if notes.is_file():
        text += "\n" + notes.read_text()
    with open(path, "w") as f:
        f.write(text)
    return text


def _map_section(m: dict) -> list[str]:
    st = m["settings"]
    lines = [
        f"Every combination of actions per iteration {st['actions_per_iteration']}, step "
        f"size {st['lrs']}, epochs {st['epochs']}, baseline {st['baselines']} and initial "
        "policy (discrete: uniform, random N(0, 1) logits, Example 1's (0.2, 0.6, 0.2); "
        "continuous: mean 0, 1.5, 2.25 with sigma 1, i.e. below, at and above the "
        f"sub-optimal interval), {st['seeds']} seeds per cell, {st['iterations']} "
        "iterations, for PG, PPO and TRGPPO (delta from eps; and delta 0.03, the paper's "
        "draft). A seed is trapped when the optimal arm is not strictly the most probable "
        "(discrete) or the mean is outside (2.5, 5) (continuous) at the end; with a "
        "baseline and one action per iteration the advantage is 0 and nothing moves. One "
        "row per cell in `sensitivity.csv`; one figure per bandit and baseline setting "
        "(`sensitivity_{bandit}_{no_baseline,baseline}.png`, redrawn from the CSV by "
        "`python -m torchrl_trgppo.experiments.bandit_map RUN_DIR`) shows PPO's trap rate "
        "and PPO's minus TRGPPO's, a row per initial policy.",
        "",
        *(
            f"![{problem} map, {'baseline' if b else 'no baseline'}]"
            f"({'sensitivity_' + problem + ('_baseline' if b else '_no_baseline')}.png)"
            for problem in ("discrete", "continuous")
            for b in (False, True)
        ),
        "",
        f"Cells where PPO is trapped on at least 20% of the seeds ({len(m['trapped_cells'])}; "
        "without the degenerate one-action-with-baseline cells), with the other algorithms' "
        "rates (95% Wilson intervals for PPO and TRGPPO). With one epoch per iteration the "
        "ratio is 1 where the gradient is taken and PG, PPO and TRGPPO coincide exactly.",
        "",
        "| bandit | actions | init | lr | epochs | baseline | PG | PPO | TRGPPO (auto) "
        "| TRGPPO (0.03) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in m["trapped_cells"]:
        b, a, init, lr, ep, base = c["setting"]
        ci = c["ci"]
        lines.append(
            f"| {b} | {a} | {init} | {lr} | {ep} | {base} | {c['pg']:.2f} | {c['ppo']:.2f} "
            f"[{ci['ppo'][0]:.2f}, {ci['ppo'][1]:.2f}] | {c['trgppo (auto)']:.2f} "
            f"[{ci['trgppo (auto)'][0]:.2f}, {ci['trgppo (auto)'][1]:.2f}] | "
            f"{c['trgppo (0.03)']:.2f} |"
        )
    return lines
