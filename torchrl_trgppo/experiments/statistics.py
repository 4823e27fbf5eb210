"""Statistics over seeds and tasks with ``rliable`` (Agarwal et al., NeurIPS 2021).

Per task and algorithm: the IQM and the mean of the runs' scores with stratified-bootstrap
95% intervals; per task and over tasks: the probability that an algorithm's run beats a
PPO run (and that a run with this project's exact bounds beats one with the authors'
released bounds); performance profiles. A run's score is its average return over the last 40% of
its training episodes (the per-seed metric of the report). Over tasks, scores are
normalised per task as ``(score - random) / (ppo - random)``: 0 is a uniform random
policy's return, 1 the mean of PPO's runs on that task, so "1" means "as good as PPO".

Everything here is ``rliable``'s own code (``library.get_interval_estimates``,
``metrics.aggregate_iqm``, ``metrics.probability_of_improvement``,
``library.create_performance_profile``, ``plot_utils``); this module only arranges the
runs into its score matrices (runs x tasks).
"""

from __future__ import annotations

import contextlib
import json
import math
import warnings
import zlib
from pathlib import Path

import numpy as np

__all__ = ["plot_statistics", "random_policy_return", "rliable_statistics"]

BASELINE = "ppo"
# the algorithms compared with PPO, where the runs have them
CHALLENGERS = ("trgppo_paper", "trgppo", "trgppo_isotropic", "ppo_penalty")
# (challenger, baseline) pairs of the probability of improvement: each against PPO, and
# this project's exact bounds against the authors' released ones
COMPARISONS = (*((c, BASELINE) for c in CHALLENGERS), ("trgppo", "trgppo_paper"))


def random_policy_return(env_id: str, episodes: int = 20, seed: int = 0) -> float:
    """Mean raw return of a uniform random policy on ``env_id`` (the normalisation's 0)."""
    import gymnasium as gym

    from torchrl_trgppo.experiments.envs import without_settotalmass_warning

    with without_settotalmass_warning():
        env = gym.make(env_id)
    env.action_space.seed(seed)
    total = []
    for k in range(episodes):
        env.reset(seed=seed + k)
        ret, done = 0.0, False
        while not done:
            _, r, terminated, truncated, _ = env.step(env.action_space.sample())
            ret += float(r)
            done = terminated or truncated
        total.append(ret)
    env.close()
    return float(np.mean(total))


def _normalised(runs, protocol: str, norm: dict, algo: str, tasks: list, n: int) -> np.ndarray:
    """``[n, len(tasks)]``: per task the scores of the ``n`` runs with the lowest seeds
    (not the lowest scores: a task with more seeds than the others must not lend the
    aggregate its worst runs), normalised by the random policy's (0) and PPO's mean (1)."""
    return np.stack([
        (_scores_by_seed(runs, protocol, e, algo)[:n] - norm[e]["random"])
        / (norm[e]["ppo"] - norm[e]["random"])
        for e in tasks
    ], axis=1)  # fmt: skip


def _scores_by_seed(runs, protocol, env, algo) -> np.ndarray:
    mine = sorted(
        (r for r in runs
         if r.get("protocol", "modern") == protocol and r["env"] == env and r["algo"] == algo
         and r["avg_return_last40"] is not None and np.isfinite(r["avg_return_last40"])),
        key=lambda r: r["seed"],
    )  # fmt: skip
    return np.array([r["avg_return_last40"] for r in mine], dtype=float)


def estimates(cell: tuple, *args, **kwargs):
    """``rly.get_interval_estimates`` with a bootstrap stream of the cell's own, so a
    cell's intervals depend on its own runs only, the same on every run of the report.

    rliable 1.2's ``StratifiedBootstrap.update_indices`` draws from numpy's global
    generator (``np.random.choice``) whatever ``random_state`` says, so the global
    generator is seeded from the cell for the call and restored after.
    """
    from rliable import library as rly

    seed = zlib.crc32("/".join(str(c) for c in cell).encode())
    saved = np.random.get_state()  # noqa: NPY002 (rliable reads the legacy global one)
    np.random.seed(seed)  # noqa: NPY002
    try:
        with quiet_arch():
            return rly.get_interval_estimates(
                *args, random_state=np.random.RandomState(seed), **kwargs
            )
    finally:
        np.random.set_state(saved)  # noqa: NPY002


@contextlib.contextmanager
def quiet_arch():
    """arch 7's ``FutureWarning`` that ``random_state`` is deprecated, dropped: rliable
    1.2.0 (the last release) passes it to arch's bootstrap on every interval, and arch 8,
    which drops it, changed the API rliable calls (hence ``arch>=7,<8``); the fix is
    rliable's. Any other warning passes."""
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message="random_state is deprecated", category=FutureWarning,
            module="arch",
        )  # fmt: skip
        yield


def _interval(point, ci, reps_note=None) -> list[float]:
    return [float(point), float(ci[0]), float(ci[1])]


def _scores(runs, protocol, env, algo) -> np.ndarray:
    # sorted: the bootstrap's draws then pick the same runs whatever order they came in
    return np.sort(_scores_by_seed(runs, protocol, env, algo))


def rliable_statistics(runs: list[dict], env_ids: dict[str, str], reps: int = 2000,
                       seed: int = 0) -> dict:  # fmt: skip
    """The statistics of ``runs`` (as :func:`~torchrl_trgppo.experiments.report.find_runs`
    returns them), per protocol.

    Args:
        runs: the runs, with ``protocol``, ``env``, ``algo`` and ``avg_return_last40``.
        env_ids: gymnasium id of each task name (for the random policy's return).
        reps: bootstrap replications.
        seed: the bootstrap's random state.

    Returns:
        One entry per protocol, each with ``tasks`` (per task and algorithm: ``runs``,
        ``iqm``, ``mean``), ``probability_of_improvement`` (per task: ``"<algo> > ppo"``
        and ``"trgppo > trgppo_paper"``),
        ``aggregate`` (over PPO-normalised tasks) and ``normalisation`` (per task: the
        random policy's and PPO's mean return); every interval is
        ``[point, low, high]``.
    """
    from rliable import metrics

    out: dict = {}
    for protocol in sorted({r.get("protocol", "modern") for r in runs}):
        mine = [r for r in runs if r.get("protocol", "modern") == protocol]
        envs = sorted({r["env"] for r in mine})
        algos = sorted({r["algo"] for r in mine})
        tasks: dict = {}
        for env in envs:
            tasks[env] = {}
            for algo in algos:
                x = _scores(mine, protocol, env, algo)
                if len(x) == 0:
                    continue
                entry = {"runs": len(x)}
                if len(x) > 1:
                    point, ci = estimates(
                        (seed, protocol, env, algo),
                        {algo: x[:, None]},
                        lambda s: np.array([metrics.aggregate_iqm(s), metrics.aggregate_mean(s)]),
                        reps=reps,
                    )
                    entry["iqm"] = _interval(point[algo][0], ci[algo][:, 0])
                    entry["mean"] = _interval(point[algo][1], ci[algo][:, 1])
                else:
                    entry["iqm"] = entry["mean"] = [float(x[0]), math.nan, math.nan]
                tasks[env][algo] = entry
        poi: dict = {}
        for env in envs:
            for algo, baseline in COMPARISONS:
                x = _scores(mine, protocol, env, algo)
                base = _scores(mine, protocol, env, baseline)
                if len(x) < 2 or len(base) < 2:
                    continue
                key = f"{algo},{baseline}"
                point, ci = estimates(
                    (seed, protocol, env, key),
                    {key: (x[:, None], base[:, None])},
                    metrics.probability_of_improvement,
                    reps=reps,
                )
                poi.setdefault(env, {})[f"{algo} > {baseline}"] = _interval(
                    point[key], ci[key][:, 0]
                )
        # over tasks: normalised scores, the same number of runs on every task
        norm = {}
        for env in envs:
            base = _scores(mine, protocol, env, BASELINE)
            if len(base) and env in env_ids:
                norm[env] = {
                    "random": random_policy_return(env_ids[env]),
                    "ppo": float(base.mean()),
                }
        aggregate: dict = {}
        matrices: dict = {}

        # each algorithm over the tasks it ran (an unfinished cell drops its task from
        # that algorithm's aggregate, not the algorithm), the same number of runs on each
        algo_tasks = {}
        for algo in algos:
            tasks_n = [e for e in sorted(norm) if len(_scores(mine, protocol, e, algo)) >= 2]
            if tasks_n:
                n = min(len(_scores(mine, protocol, e, algo)) for e in tasks_n)
                algo_tasks[algo] = tasks_n
                matrices[algo] = _normalised(mine, protocol, norm, algo, tasks_n, n)
        if matrices:
            point, ci = estimates(
                (seed, protocol, "aggregate"),
                matrices,
                lambda s: np.array([metrics.aggregate_iqm(s), metrics.aggregate_mean(s)]),
                reps=reps,
            )
            for algo in matrices:
                aggregate[algo] = {
                    "runs_per_task": int(matrices[algo].shape[0]),
                    "tasks": algo_tasks[algo],
                    "normalised_iqm": _interval(point[algo][0], ci[algo][:, 0]),
                    "normalised_mean": _interval(point[algo][1], ci[algo][:, 1]),
                }
            for algo, baseline in COMPARISONS:
                if algo not in matrices or baseline not in matrices:
                    continue
                # over the tasks both ran (against PPO: the challenger's, PPO has them all)
                tasks_n = [e for e in algo_tasks[algo] if e in algo_tasks[baseline]]
                if not tasks_n:
                    continue
                n = min(len(_scores(mine, protocol, e, algo)) for e in tasks_n)
                n_base = min(len(_scores(mine, protocol, e, baseline)) for e in tasks_n)
                key = f"{algo},{baseline}"
                point, ci = estimates(
                    (seed, protocol, "aggregate", key),
                    {
                        key: (
                            _normalised(mine, protocol, norm, algo, tasks_n, n),
                            _normalised(mine, protocol, norm, baseline, tasks_n, n_base),
                        )
                    },
                    metrics.probability_of_improvement,
                    reps=reps,
                )
                name = f"{algo} > {baseline}"
                aggregate.setdefault("probability_of_improvement", {})[name] = _interval(
                    point[key], ci[key][:, 0]
                )
                aggregate.setdefault("probability_of_improvement_tasks", {})[name] = tasks_n
        out[protocol] = {
            "tasks": tasks,
            "probability_of_improvement": poi,
            "aggregate": aggregate,
            "normalisation": norm,
            "_matrices": matrices,
        }
    return out


def plot_statistics(stats: dict, out: Path) -> list[Path]:
    """Performance profiles and probability-of-improvement plots, one pair per protocol."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library as rly
    from rliable import plot_utils

    written = []
    for protocol, s in stats.items():
        matrices = s.get("_matrices") or {}
        if matrices:
            taus = np.linspace(-0.5, 2.0, 51)
            # rliable's bootstrap draws from numpy's global generator: seeded per
            # protocol, so the committed figure is the same on every regeneration
            saved = np.random.get_state()  # noqa: NPY002
            np.random.seed(zlib.crc32(f"profile/{protocol}".encode()))  # noqa: NPY002
            try:
                with quiet_arch():
                    profiles, cis = rly.create_performance_profile(matrices, taus, reps=500)
            finally:
                np.random.set_state(saved)  # noqa: NPY002
            fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
            plot_utils.plot_performance_profiles(
                profiles, taus, performance_profile_cis=cis, ax=ax,
                xlabel="PPO-normalised score (tau)", labelsize=9, ticklabelsize=8,
            )  # fmt: skip
            # one line per algorithm, in the dict's order (the bands carry no label)
            ax.legend(ax.get_lines()[: len(profiles)], list(profiles), fontsize=8)
            ax.set_title(f"performance profile, protocol={protocol}")
            fig.tight_layout()
            path = out / f"performance_profile_{protocol}.png"
            fig.savefig(path)
            plt.close(fig)
            written.append(path)
        pairs = {}
        for env, entries in s["probability_of_improvement"].items():
            for name, (p, lo, hi) in entries.items():
                algo, baseline = name.split(" > ")
                pairs[f"{algo} ({env}),{baseline}"] = (p, lo, hi)
        agg = s["aggregate"]
        for name, (p, lo, hi) in agg.get("probability_of_improvement", {}).items():
            n_tasks = len(agg["probability_of_improvement_tasks"][name])
            algo, baseline = name.split(" > ")
            pairs[f"{algo} ({n_tasks} tasks),{baseline}"] = (p, lo, hi)
        if pairs:
            fig, ax = plt.subplots(figsize=(7, 0.4 * len(pairs) + 1.6), dpi=120)
            plot_utils.plot_probability_of_improvement(
                {k: v[0] for k, v in pairs.items()},
                {k: np.array([[v[1]], [v[2]]]) for k, v in pairs.items()},
                ax=ax, labelsize=9, ticklabelsize=8,
            )  # fmt: skip
            fig.suptitle(f"P(X's run beats Y's), protocol={protocol}, 95% CI", fontsize=9)
            fig.tight_layout(rect=(0, 0, 1, 0.88))
            path = out / f"probability_of_improvement_{protocol}.png"
            fig.savefig(path)
            plt.close(fig)
            written.append(path)
    return written


def write_statistics(stats: dict, path: Path) -> None:
    """``statistics.json``: everything but the score matrices."""
    clean = {p: {k: v for k, v in s.items() if not k.startswith("_")} for p, s in stats.items()}
    path.write_text(json.dumps(clean, indent=2, allow_nan=True) + "\n")
