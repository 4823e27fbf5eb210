"""Summaries, tables and figures from training runs' ``metrics.csv`` files.

``python -m torchrl_trgppo.experiments.report RUNS_DIR OUT_DIR`` finds every run below ``RUNS_DIR``
(a folder holding ``metrics.csv`` and ``.hydra/config.yaml`` or ``summary.json``) and
writes to ``OUT_DIR``: ``summary.csv`` (one row per run), ``table.md`` (the paper's
Table 1 in its own format, plus interquartile means with 95% bootstrap confidence
intervals) and the paper's figures as PNGs.

Definitions (the paper leaves both open):

* **average return, last 40%**: the mean return of the last 40% of the training
  episodes, by count; a metrics row holds the mean of the episodes that ended in that
  iteration, and the boundary row counts with its fraction.
* **timesteps to threshold**: the first frame count at which the mean return of the
  last 100 episodes (Baselines' ``eprewmean``) reaches the threshold; empty if never.

Beside these per-seed statistics, :func:`paper_style_metrics` computes Table 1 the way the
paper most likely did (an inference: no code for it was released, see
``../shared/design/reference-code.md``): from the deterministic evaluation episode after
every update (``eval_return``), averaged over the seeds into one curve per iteration;
**timesteps to threshold** is the frame count of the first iteration at which that mean
curve reaches the threshold, **average return** the mean of that curve over the last 40%
of the iterations.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from torchrl_trgppo.experiments.config import CONFIG_DIR
from torchrl_trgppo.experiments.metrics import (
    avg_return_last,
    last_share_mean,
    plot_learning_curve,
    read_metrics,
    summarize_metrics,
    timesteps_to_threshold,
)
from torchrl_trgppo.experiments.statistics import (
    estimates,
    plot_statistics,
    rliable_statistics,
    write_statistics,
)

__all__ = [
    "THRESHOLDS",
    "avg_return_last",
    "iqm_with_ci",
    "paper_style_metrics",
    "plot_learning_curve",
    "read_metrics",
    "summarize_metrics",
    "timesteps_to_threshold",
]

# the paper's Table 1 thresholds, by config name
THRESHOLDS = {
    "humanoid": 5000.0,
    "reacher": -5.0,
    "swimmer": 90.0,
    "halfcheetah": 3000.0,
    "hopper": 3000.0,
    "walker2d": 3000.0,
}


def paper_style_metrics(curves, frames, threshold=None, share: float = 0.4) -> dict:
    """Table 1 as the paper most likely computed it (an inference, see the module doc).

    Args:
        curves: one per-iteration ``eval_return`` curve per seed (cut to the shortest).
        frames: the frame count of each iteration (of the shortest curve or longer).
        threshold: the task's return threshold, or None.
        share: the final share of training averaged (the paper's 40%).

    Returns:
        A dict of the seed-averaged curve: ``timesteps_to_threshold`` (frames, or None
        if never reached), ``avg_return_last40`` and ``seeds``.

    Example:
        >>> import numpy as np
        >>> curves = [np.array([0.0, 2.0, 4.0, 6.0, 8.0]), np.array([0.0, 0.0, 4.0, 6.0, 10.0])]
        >>> paper_style_metrics(curves, np.arange(1, 6) * 100, threshold=4.0)
        {'timesteps_to_threshold': 300, 'avg_return_last40': 7.5, 'seeds': 2}
    """
    curves = [np.asarray(c, dtype=float) for c in curves if len(c)]
    if not curves:
        return {"timesteps_to_threshold": None, "avg_return_last40": math.nan, "seeds": 0}
    n = min(len(c) for c in curves)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN iteration stays NaN
        mean = np.nanmean(np.stack([c[:n] for c in curves]), axis=0)
    hit = None
    if threshold is not None:
        idx = np.nonzero(mean >= threshold)[0]
        hit = int(np.asarray(frames)[idx[0]]) if len(idx) else None
    return {
        "timesteps_to_threshold": hit,
        "avg_return_last40": last_share_mean(mean, share),
        "seeds": len(curves),
    }


def iqm_with_ci(
    values, reps: int = 2000, seed: int = 0, cell: tuple = ()
) -> tuple[float, float, float]:
    """Interquartile mean over runs and its 95% stratified-bootstrap interval (``rliable``).

    ``cell``: ``(protocol, env, algo)``; the bootstrap stream is the cell's own, the one
    ``statistics.json`` uses for it, so the table and that file give the same interval.
    """
    from rliable import metrics

    x = np.sort([v for v in values if v is not None and np.isfinite(v)]).astype(float)
    if len(x) < 2:
        return (float(x[0]) if len(x) else math.nan), math.nan, math.nan
    point, ci = estimates((seed, *cell), {"x": x[:, None]}, metrics.aggregate_iqm, reps=reps)
    lo, hi = np.asarray(ci["x"]).reshape(-1)[:2]
    return float(point["x"]), float(lo), float(hi)


# ------------------------------------------------------------------------------ harness

# the paper's Table 1 (TRGPPO / PPO, 1M frames; Humanoid 20M): timesteps to threshold
# (x1000) and average return over the last 40% of training
# The paper's Table 1: (timesteps to threshold x1000, averaged reward) per column
PAPER_TABLE = {
    "humanoid": {"trgppo": (4653, 7074.9), "ppo": (7241, 6620.9), "ppo_penalty": (13096, 3612.3)},
    "reacher": {"trgppo": (201, -7.9), "ppo": (178, -6.7), "ppo_penalty": (301, -6.8)},
    "swimmer": {"trgppo": (353, 101.9), "ppo": (564, 100.1), "ppo_penalty": (507, 94.1)},
    "halfcheetah": {"trgppo": (117, 4986.1), "ppo": (148, 4600.2), "ppo_penalty": (220, 4868.3)},
    "hopper": {"trgppo": (168, 3200.5), "ppo": (267, 2848.9), "ppo_penalty": (188, 3018.7)},
    "walker2d": {"trgppo": (269, 3886.8), "ppo": (454, 3276.2), "ppo_penalty": (393, 3524.0)},
}


PROTOCOLS = ("modern", "paper")


def _run_identity(run_dir: Path) -> dict | None:
    summary = run_dir / "summary.json"
    launched = (run_dir / ".hydra").is_dir() or (run_dir.parent / ".hydra").is_dir()
    if launched and not summary.is_file():
        return None  # a run (or a seed of a num_seeds run) still in progress
    if summary.is_file():
        s = json.loads(summary.read_text())
        if not s.get("complete", True):
            return None
        return {"env": s["env"], "algo": s["algo"], "seed": int(s["seed"]),
                "protocol": s.get("protocol", "modern"),
                "total_frames": s.get("total_frames"),
                "machine": s.get("machine")}  # fmt: skip
    # a committed results tree: [<protocol>/]<env>/<algo>/seed<k>/metrics.csv
    try:
        seed = int(run_dir.name.removeprefix("seed"))
    except ValueError:
        return None
    above = run_dir.parent.parent.parent.name
    protocol = above if above in PROTOCOLS else "modern"
    return {"env": run_dir.parent.parent.name, "algo": run_dir.parent.name, "seed": seed,
            "protocol": protocol, "total_frames": None,
            "machine": _committed_machine(run_dir)}  # fmt: skip


def _committed_machine(run_dir: Path) -> str | None:
    # a committed tree keeps each run's machine beside its metrics (--copy-metrics writes
    # it from the run's summary.json)
    path = run_dir / "machine.txt"
    return path.read_text().strip() or None if path.is_file() else None


def machines_line(runs: list[dict]) -> str:
    """Where the runs ran, from their own records: each machine with its run count."""
    counts: dict[str, int] = {}
    for r in runs:
        name = r.get("machine") or "machines the runs did not record"
        counts[name] = counts.get(name, 0) + 1
    return "; ".join(f"{name} ({n} runs)" for name, n in sorted(counts.items()))


def torn_csv(path: Path) -> str | None:
    """Why ``metrics.csv`` cannot be read whole (``None`` when it can): cut mid-row (no
    final newline, or a row of another width than the header's), not text, or not
    readable."""
    try:
        data = path.read_bytes()
        text = data.decode("utf-8")
    except OSError as err:
        return f"unreadable ({err.strerror or err})"
    except UnicodeDecodeError:
        return "not a text file"
    if not text:
        return None  # empty: no rows, left out as before
    if not text.endswith("\n"):
        return "cut mid-row (no final newline)"
    try:
        rows = list(csv.reader(text.splitlines()))
    except csv.Error as err:
        return f"not CSV ({err})"
    header = len(rows[0])
    widths = {len(r) for r in rows[1:] if r} - {header}
    if widths:
        return f"a row of {min(widths)} fields against the header's {header}"
    return None


def find_runs(root: str | Path, left_out: list | None = None) -> list[dict]:
    """Every run below ``root``: its identity, metrics and summary fields.

    A run whose ``metrics.csv`` is torn or unreadable (:func:`torn_csv`), or whose
    ``summary.json`` is not valid JSON, is left out; so is a second run of the same
    (protocol, env, algo, seed) (found in two folders: the first by path is kept, so a
    run copied twice does not count as two seeds). Each is appended to ``left_out`` (when
    it is a list) as ``(path, reason)``."""
    runs, seen = [], {}
    note = left_out.append if left_out is not None else (lambda item: None)
    for metrics_csv in sorted(Path(root).rglob("metrics.csv")):
        try:
            ident = _run_identity(metrics_csv.parent)
        except (OSError, ValueError, KeyError, TypeError) as err:
            note((metrics_csv.parent / "summary.json", f"unreadable summary.json ({err})"))
            continue
        if ident is None:
            continue
        problem = torn_csv(metrics_csv)
        if problem is not None:
            note((metrics_csv, problem))
            continue
        key = (ident["protocol"], ident["env"], ident["algo"], ident["seed"])
        if key in seen:
            note((metrics_csv, f"the same run as {seen[key]} (protocol, task, algorithm and "
                               f"seed), counted once"))  # fmt: skip
            continue
        threshold = THRESHOLDS.get(ident["env"])
        metrics = read_metrics(metrics_csv)
        if not metrics:
            continue
        seen[key] = metrics_csv
        summary = summarize_metrics(metrics_csv, ident["total_frames"], threshold)
        runs.append({**ident, **summary, "path": metrics_csv, "metrics": metrics})
    return runs


def _fmt(values, scale=1.0, digits=1):
    vals = [v / scale for v in values if v is not None and np.isfinite(v)]
    if not vals:
        return "n/a"
    return f"{np.mean(vals):.{digits}f} ± {np.std(vals):.{digits}f}"


def _cells(runs: list[dict]):
    """(protocol, env, algo) cells in a stable order, with their runs."""
    keys = sorted({(r.get("protocol", "modern"), r["env"], r["algo"]) for r in runs})
    for key in keys:
        yield key, [r for r in runs if (r.get("protocol", "modern"), r["env"], r["algo"]) == key]


def diverged_runs(root: str | Path) -> list[Path]:
    """The run folders below ``root`` whose ``summary.json`` says ``"status": "diverged"``
    (training stopped at a non-finite loss, gradient, parameter or return): the tables
    leave them out and say so."""
    out = []
    for path in sorted(Path(root).rglob("summary.json")):
        try:
            status = json.loads(path.read_text()).get("status")
        except (OSError, ValueError, AttributeError):
            continue
        if status == "diverged":
            out.append(path.parent)
    return out


def diverged_line(diverged: list[Path], root: str | Path) -> str:
    """The line the tables carry about the diverged runs they leave out ("" if none)."""
    if not diverged:
        return ""
    names = ", ".join(str(p.relative_to(root)) if p.is_relative_to(root) else str(p)
                      for p in diverged)  # fmt: skip
    return (
        f"Left out of these tables: {len(diverged)} run(s) that diverged (summary.json "
        f"status 'diverged'): {names}.\n"
    )


def write_table(runs: list[dict], out: Path, note: str = "") -> str:
    """The paper's Table 1 in its own format, twice: per-seed statistics and paper-style;
    ``note`` (the diverged runs left out) first."""
    lines = [
        "Per seed (each run's own training episodes, then over seeds):",
        "",
        "| protocol | task | algo | seeds | timesteps to threshold (x1000) | runs reaching it "
        "| avg return, last 40% | IQM [95% CI] | paper (timesteps / return) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    paper_style = [
        "Paper-style (an inference of how Table 1 was computed: the deterministic evaluation "
        "(protocol=paper: an episode after each update), averaged over seeds into one curve; "
        "first evaluated iteration at the threshold, mean over the last 40% of iterations):",
        "",
        "| protocol | task | algo | seeds | timesteps to threshold (x1000) "
        "| avg eval return, last 40% | paper (timesteps / return) |",
        "|---|---|---|---|---|---|---|",
    ]
    for (protocol, env, algo), rs in _cells(runs):
        tt = [r["timesteps_to_threshold"] for r in rs]
        reached = [t for t in tt if t is not None]
        ret = [r["avg_return_last40"] for r in rs]
        iqm, lo, hi = iqm_with_ci(ret, cell=(protocol, env, algo))
        paper = PAPER_TABLE.get(env, {}).get(_paper_column(algo))
        paper_s = f"{paper[0]} / {paper[1]}" if paper else ""
        lines.append(
            f"| {protocol} | {env} | {algo} | {len(rs)} | {_fmt(reached, 1000, 0)} | "
            f"{len(reached)}/{len(rs)} | {_fmt(ret)} | {iqm:.1f} [{lo:.1f}, {hi:.1f}] | "
            f"{paper_s} |"
        )
        curves = [r["metrics"]["eval_return"] for r in rs if "eval_return" in r["metrics"]]
        if curves and any(np.isfinite(c).any() for c in curves):
            n = min(len(c) for c in curves)
            frames = rs[0]["metrics"]["frames"][:n]
            ps = paper_style_metrics(curves, frames, THRESHOLDS.get(env))
            t = ps["timesteps_to_threshold"]
            t_s = f"{t / 1000:.0f}" if t is not None else "never"
            paper_style.append(
                f"| {protocol} | {env} | {algo} | {ps['seeds']} | {t_s} | "
                f"{ps['avg_return_last40']:.1f} | {paper_s} |"
            )
    text = (note + "\n" if note else "") + "\n".join(lines) + "\n"
    if len(paper_style) > 4:
        text += "\n" + "\n".join(paper_style) + "\n"
    text += "\n" + stability_table(runs)
    (out / "table.md").write_text(text)
    return text


def _last_share_of(run: dict, column: str, share: float = 0.4) -> float:
    values = run["metrics"].get(column)
    return math.nan if values is None else last_share_mean(values, share)


def _run_mean(run: dict, column: str) -> float:
    values = run["metrics"].get(column)
    if values is None or not np.isfinite(values).any():
        return math.nan
    return float(np.nanmean(values))


def stability_table(runs: list[dict]) -> str:
    """The paper's stability and exploration claims as numbers: per cell the maximal
    per-state KL of each update (``kl_max``), the mean and the widest upper clipping range
    of each batch, each averaged over a run's iterations, and the policy's entropy over
    the last 40% of them, then over seeds; the maximal KL also as a multiple of PPO's on
    the same task and protocol (no range for the KL penalty, which does not clip)."""
    ppo = {
        (protocol, env): np.nanmean([_run_mean(r, "kl_max") for r in rs])
        for (protocol, env, algo), rs in _cells(runs)
        if algo == "ppo"
    }
    lines = [
        "Stability and exploration (per run the mean over its iterations, the entropy over "
        "the last 40% of them, then mean ± std over seeds; the paper's claims: TRGPPO's "
        "maximal KL stays near PPO's, its entropy is higher):",
        "",
        "| protocol | task | algo | seeds | max KL(pi_old \\|\\| pi) | x PPO's "
        "| mean upper clipping range | widest upper clipping range | entropy, last 40% |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (protocol, env, algo), rs in _cells(runs):
        kl = [_run_mean(r, "kl_max") for r in rs]
        if not np.isfinite(kl).any():
            continue
        base = ppo.get((protocol, env), math.nan)
        ratio = np.nanmean(kl) / base if np.isfinite(base) and base > 0 else math.nan
        # the KL penalty does not clip: its logged range is the unused clip_epsilon's
        clipped = not algo.startswith("ppo_penalty")
        upper = _fmt([_run_mean(r, "clip_upper_mean") for r in rs], 1, 2) if clipped else ""
        widest = _fmt([_run_mean(r, "clip_upper_max") for r in rs], 1, 2) if clipped else ""
        lines.append(
            f"| {protocol} | {env} | {algo} | {len(rs)} | {_fmt(kl, 1, 3)} | "
            f"{'' if not np.isfinite(ratio) else f'{ratio:.2f}'} | {upper} | {widest} | "
            f"{_fmt([_last_share_of(r, 'entropy') for r in rs], 1, 2)} |"
        )
    return "\n".join(lines) + "\n"


def _paper_column(algo: str) -> str | None:
    # which of the paper's columns an algorithm is compared with
    if algo.startswith("trgppo"):
        return "trgppo"
    if algo in ("ppo", "ppo_penalty"):
        return algo
    return None


def write_summary_csv(runs: list[dict], out: Path) -> None:
    fields = ["protocol", "env", "algo", "seed", "frames", "avg_return_last40",
              "timesteps_to_threshold", "final_return_mean100", "eval_return_last40",
              "max_kl_mean", "wall_time_s", "fps"]  # fmt: skip
    with (out / "summary.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        key = lambda r: (r.get("protocol", "modern"), r["env"], r["algo"], r["seed"])  # noqa: E731
        for r in sorted(runs, key=key):
            w.writerow({k: r.get(k, "modern" if k == "protocol" else None) for k in fields})


def _mean_band(y: np.ndarray, reps: int = 1000, seed: int = 0):
    """Mean over seeds (rows) per iteration and its 95% percentile-bootstrap interval
    over seeds (``[nan, nan]`` bands with a single seed)."""
    rng = np.random.default_rng(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(y, 0)
        if len(y) < 2:
            return mean, mean, mean
        boot = np.nanmean(y[rng.integers(0, len(y), (reps, len(y)))], 1)
        low, high = np.nanpercentile(boot, [2.5, 97.5], axis=0)
    return mean, low, high


# one colour per algorithm in every panel and figure
_COLOURS = {"ppo": "C0", "trgppo_paper": "C1", "trgppo": "C2", "ppo_penalty": "C3",
            "ppo_penalty_minibatch": "C4", "trgppo_isotropic": "C5"}  # fmt: skip

FIGURES = (
    ("return_mean100", "episode return (mean of 100)", "returns"),
    ("eval_return", "evaluation return (mode)", "eval_returns"),
    ("entropy", "policy entropy", "entropy"),
    ("clip_upper_mean", "upper clipping range, batch mean", "clip_upper_mean"),
    ("clip_upper_max", "upper clipping range, batch max", "clip_upper_max"),
    ("kl_max", "max KL(pi_old || pi) over states", "kl_max"),
)


def _has(run: dict, key: str) -> bool:
    # a metric the run recorded: its column present with a finite value (a KL that was
    # not computed, all NaN, is drawn as absent)
    values = run["metrics"].get(key)
    return values is not None and bool(np.isfinite(values).any())


def plot_figures(runs: list[dict], out: Path) -> list[Path]:
    """The paper's figures: return, entropy, upper clipping range and max KL per update,
    one figure per protocol (``<name>_<protocol>.png``), a panel per task, one colour
    and one legend entry per algorithm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for protocol in sorted({r.get("protocol", "modern") for r in runs}):
        mine = [r for r in runs if r.get("protocol", "modern") == protocol]
        envs = sorted({r["env"] for r in mine})
        algos = sorted({r["algo"] for r in mine})
        colours = {a: _COLOURS.get(a) for a in algos}
        spare = iter(f"C{k}" for k in range(len(_COLOURS), 10))
        colours = {a: c or next(spare, "k") for a, c in colours.items()}
        cols = min(3, len(envs))
        rows = -(-len(envs) // cols)
        for key, label, stem in FIGURES:
            if not any(_has(r, key) for r in mine):  # a column absent or all NaN: no figure
                continue
            fig, axes = plt.subplots(
                rows, cols, figsize=(4.2 * cols, 3.0 * rows + 0.6), dpi=110, squeeze=False
            )
            handles = {}
            for ax, env in zip(axes.flat, envs):
                seeds = []
                for (_, _, algo), rs in _cells([r for r in mine if r["env"] == env]):
                    rs = [r for r in rs if _has(r, key)]
                    if not rs:
                        continue
                    n = min(len(r["metrics"]["frames"]) for r in rs)
                    x = rs[0]["metrics"]["frames"][:n]
                    y = np.stack([r["metrics"][key][:n] for r in rs])
                    mean, low, high = _mean_band(y)
                    # an evaluation every few updates leaves NaN between: join the points
                    keep = np.isfinite(mean)
                    x, mean, low, high = np.asarray(x)[keep], mean[keep], low[keep], high[keep]
                    (line,) = ax.plot(x, mean, lw=1.3, color=colours[algo], label=algo)
                    ax.fill_between(x, low, high, alpha=0.2, color=colours[algo])
                    handles.setdefault(algo, line)
                    seeds.append(len(rs))
                if key == "kl_max":
                    ax.set_yscale("log")
                span = f"{min(seeds)}" if seeds and min(seeds) == max(seeds) else (
                    f"{min(seeds)}-{max(seeds)}" if seeds else "0")  # fmt: skip
                ax.set_title(f"{env} ({span} seeds)", fontsize=9)
                ax.set_xlabel("frames", fontsize=8)
                ax.set_ylabel(label, fontsize=8)
                ax.tick_params(labelsize=7)
            spare_axes = list(axes.flat)[len(envs) :]
            for ax in spare_axes:
                ax.axis("off")
            legend = ([handles[a] for a in algos if a in handles],
                      [a for a in algos if a in handles])  # fmt: skip
            if spare_axes:  # the legend in the grid's empty panel, else below the grid
                spare_axes[0].legend(*legend, loc="center", fontsize=9, frameon=False)
                bottom = 0.0
            else:
                fig.legend(*legend, loc="lower center", ncol=min(6, len(handles)),
                           fontsize=8, frameon=False)  # fmt: skip
                bottom = 0.6 / (3.0 * rows + 0.6)
            fig.suptitle(
                f"protocol={protocol}: mean over seeds, 95% bootstrap interval over seeds",
                fontsize=9,
            )
            fig.tight_layout(rect=(0, bottom, 1, 1))
            path = out / f"{stem}_{protocol}.png"
            fig.savefig(path)
            plt.close(fig)
            written.append(path)
    return written


DEFAULT_COMMAND = """python examples/train.py -m hydra/launcher=cores seed=0,1,2 \\
    env=hopper,walker2d,halfcheetah algo=ppo,trgppo progress=false logger=none \\
    hydra.sweep.dir=runs/mujoco
python -m torchrl_trgppo.experiments.report runs/mujoco results/mujoco --copy-metrics"""


def write_readme(runs: list[dict], out: Path, table: str, command: str | None = None) -> None:
    """``README.md`` beside the results: our table, the paper's, the figures, the metrics'
    definitions, and ``command``, the commands that made the runs."""
    envs = sorted({r["env"] for r in runs})
    counts = {(r.get("protocol", "modern"), r["env"], r["algo"]) for r in runs}
    frames = sorted({int(r["frames"]) for r in runs})
    frames_s = f"{frames[0]:,}" if len(frames) == 1 else f"{frames[0]:,} to {frames[-1]:,}"
    paper = [
        "| task | timesteps (x1000): TRGPPO | PPO | PPO-penalty | return: TRGPPO | PPO "
        "| PPO-penalty |",
        "|---|---|---|---|---|---|---|",
    ]
    for env in envs:
        p = PAPER_TABLE.get(env)
        if p:
            cols = ("trgppo", "ppo", "ppo_penalty")
            paper.append(
                f"| {env} | "
                + " | ".join(str(p[c][0]) for c in cols)
                + " | "
                + " | ".join(str(p[c][1]) for c in cols)
                + " |"
            )
    text = f"""# MuJoCo results, measured here

{len(runs)} runs ({len(counts)} task x algorithm cells) of {frames_s} frames
(`configs/config.yaml`; `protocol` modern or paper, `configs/protocol/`), on
{machines_line(runs)}. Regenerate:

```bash
{command or DEFAULT_COMMAND}
```

Each run's `metrics.csv` is in `[paper/]<env>/<algo>/seed<k>/` (protocol=paper runs under
`paper/`); `summary.csv` has one row per run.

What the metrics are:

* Per seed, from each run's own training episodes. Timesteps to threshold: the first
  frame count at which the mean return of the last 100 episodes reaches the paper's
  threshold (Hopper, Walker2d, HalfCheetah 3000; Swimmer 90; Reacher -5), averaged over
  the runs that reach it. Average return: the last 40% of the training episodes. IQM:
  interquartile mean over seeds with a 95% percentile-bootstrap interval.
* Paper-style, an inference of how the paper computed Table 1 (no code for it was
  released): the deterministic evaluation (`eval_return`; under protocol=paper one
  episode after every update, under modern 5 episodes after every 10th), averaged over
  the seeds into one curve; timesteps to threshold is the first iteration
  at which that mean curve reaches the threshold, average return the mean of that curve
  over the last 40% of the iterations.

## Ours

{table}
## The paper's (Gym v2 tasks on OpenAI Baselines)

{chr(10).join(paper)}

The paper ran Gym's v2 tasks on OpenAI Baselines; we run gymnasium's v5 tasks on TorchRL,
so the numbers need not agree.

## Figures

{chr(10).join(f"![{q.stem}]({q.name})" for q in _figures(out, runs))}
"""
    notes = out / "NOTES.md"  # hand-written observations survive regeneration
    if notes.is_file():
        conclusion, rest = _split_conclusion(notes.read_text())
        if conclusion:  # what a reader acts on goes before the tables it summarises
            text = text.replace("\n## Ours\n", f"\n{conclusion}\n## Ours\n", 1)
        text += "\n" + rest
    (out / "README.md").write_text(text)


def _split_conclusion(notes: str) -> tuple[str, str]:
    """``notes`` as (its ``## Conclusion...`` section, everything else)."""
    parts = ("\n" + notes).split("\n## ")
    first, sections = parts[0], [f"## {p}" for p in parts[1:]]
    conclusion = [p for p in sections if p.startswith("## Conclusion")]
    rest = [p for p in sections if not p.startswith("## Conclusion")]
    body = "\n".join(([first.strip("\n") + "\n"] if first.strip() else []) + rest)
    return ("\n".join(conclusion), body)


def _figures(out: Path, runs: list[dict]) -> list[Path]:
    """The curves (returns, evaluation returns, maximal KL, clipping range, entropy),
    then the statistics' figures, each protocol's in turn."""
    stems = ("returns", "eval_returns", "kl_max", "clip_upper_mean", "entropy")
    # the paper's protocol, the sweep's main result, first
    protocols = sorted({r.get("protocol", "modern") for r in runs}, key=lambda p: p != "paper")
    curves = [out / f"{stem}_{protocol}.png" for protocol in protocols for stem in stems]
    stats = [
        out / f"{kind}_{protocol}.png"
        for protocol in protocols
        for kind in ("probability_of_improvement", "performance_profile")
    ]
    return [q for q in curves + stats if q.is_file()]


def report(runs_dir, out_dir, copy_metrics: bool = False, command: str | None = None) -> list[dict]:
    """Summary CSV, table and figures for every run below ``runs_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    left_out: list = []
    runs = find_runs(runs_dir, left_out)
    for path, reason in left_out:
        print(f"report: left out {path}: {reason}", file=sys.stderr)
    if not runs:
        diverged = diverged_runs(runs_dir)
        if diverged:
            names = diverged_line(diverged, Path(runs_dir)).strip()
            raise SystemExit(
                f"no runs to report below {runs_dir}: the {len(diverged)} found all diverged "
                f"({names})"
            )
        raise SystemExit(f"no runs (metrics.csv) found below {runs_dir}")
    if copy_metrics:
        for r in runs:
            # modern runs where they always were; other protocols in a folder of their own
            base = out if r.get("protocol", "modern") == "modern" else out / r["protocol"]
            dest = base / r["env"] / r["algo"] / f"seed{r['seed']}" / "metrics.csv"
            if dest.resolve() != Path(r["path"]).resolve():
                dest.parent.mkdir(parents=True, exist_ok=True)
                dest.write_bytes(Path(r["path"]).read_bytes())
                if r.get("machine"):
                    (dest.parent / "machine.txt").write_text(r["machine"] + "\n")
    note = diverged_line(diverged_runs(runs_dir), Path(runs_dir))
    if left_out:
        note += (
            f"Left out of these tables: {len(left_out)} metrics.csv (torn, unreadable or a "
            f"second copy of a run; the report's output names each).\n"
        )
    write_summary_csv(runs, out)
    table = write_table(runs, out, note)
    plot_figures(runs, out)
    stats = rliable_statistics(runs, _env_ids())
    write_statistics(stats, out / "statistics.json")
    plot_statistics(stats, out)
    commands = out / "COMMANDS.sh"  # the commands that made the runs, kept beside them
    if command is None and commands.exists():
        command = commands.read_text().strip()
    write_readme(runs, out, table + "\n" + statistics_table(stats), command)
    return runs


def _env_ids() -> dict[str, str]:
    """Task name -> gymnasium id, from ``configs/env``."""
    from omegaconf import OmegaConf

    return {
        path.stem: str(OmegaConf.load(path).env.id)
        for path in sorted((Path(CONFIG_DIR) / "env").glob("*.yaml"))
    }


def report_lines(runs: list[dict], out_dir, seconds: float) -> list[str]:
    """The report's last lines, in words: the runs it read, by protocol, task and
    algorithm (with their seed counts), and what it wrote where (the numbers are in
    ``table.md``, ``summary.csv`` and ``statistics.json``)."""
    by = {}
    for r in runs:
        by.setdefault(r.get("protocol", "modern"), {}).setdefault(r["env"], {}).setdefault(
            r["algo"], set()).add(r["seed"])  # fmt: skip
    lines = [f"report: {len(runs)} runs read in {seconds:.1f} s"]
    for protocol, envs in by.items():
        for env, algos in envs.items():
            parts = ", ".join(f"{algo} ({len(seeds)} seed{'s' * (len(seeds) != 1)})"
                              for algo, seeds in algos.items())  # fmt: skip
            lines.append(f"  {protocol:7s} {env:12s} {parts}")
    figures = len(list(Path(out_dir).glob("*.png")))
    lines.append(f"  wrote table.md, summary.csv, statistics.json, README.md and {figures} "
                 f"figures to {out_dir}")  # fmt: skip
    return lines


def statistics_table(stats: dict) -> str:
    """``statistics.json`` as markdown: IQM and mean with 95% CIs, P(improvement over PPO)."""

    def iv(v, digits=0):
        p, lo, hi = v
        if not np.isfinite(lo):
            return f"{p:.{digits}f}"
        return f"{p:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"

    lines = ["With `rliable` (stratified bootstrap, 95% CIs; score: average return over the "
             "last 40% of a run's training episodes; `statistics.json`):", "",
             "| protocol | task | algo | runs | IQM | mean | P(run > a PPO run) |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for protocol, s in stats.items():
        for env, algos in s["tasks"].items():
            for algo, e in algos.items():
                poi = s["probability_of_improvement"].get(env, {}).get(f"{algo} > ppo")
                lines.append(
                    f"| {protocol} | {env} | {algo} | {e['runs']} | {iv(e['iqm'])} | "
                    f"{iv(e['mean'])} | {iv(poi, 2) if poi else ''} |"
                )
        agg = s["aggregate"]
        for algo, e in agg.items():
            if algo.startswith("probability_of_improvement"):
                continue
            poi = agg.get("probability_of_improvement", {}).get(f"{algo} > ppo")
            lines.append(
                f"| {protocol} | all ({', '.join(e['tasks'])}), PPO-normalised | {algo} | "
                f"{e['runs_per_task']}/task | {iv(e['normalised_iqm'], 2)} | "
                f"{iv(e['normalised_mean'], 2)} | {iv(poi, 2) if poi else ''} |"
            )
    lines.append("")
    lines.append("PPO-normalised: (score - random policy) / (PPO's mean - random policy) per task.")
    exact = [
        "",
        "The exact bounds against the released ones: P(a `trgppo` run beats a `trgppo_paper` "
        "run), the same score:",
        "",
        "| protocol | task | runs (`trgppo` / `trgppo_paper`) | P(`trgppo` > `trgppo_paper`) |",
        "|---|---|---|---|",
    ]
    name = "trgppo > trgppo_paper"
    for protocol, s in stats.items():
        for env, entries in s["probability_of_improvement"].items():
            if name in entries:
                runs = s["tasks"][env]
                exact.append(
                    f"| {protocol} | {env} | {runs['trgppo']['runs']} / "
                    f"{runs['trgppo_paper']['runs']} | {iv(entries[name], 2)} |"
                )
        agg = s["aggregate"]
        if name in agg.get("probability_of_improvement", {}):
            tasks = agg["probability_of_improvement_tasks"][name]
            exact.append(
                f"| {protocol} | all ({', '.join(tasks)}), PPO-normalised | | "
                f"{iv(agg['probability_of_improvement'][name], 2)} |"
            )
    if len(exact) > 5:
        lines += exact
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_trgppo.experiments.report",
        description="Table 1, summary.csv and the paper's figures from training runs.",
    )
    parser.add_argument("runs_dir", help="folder searched for metrics.csv files")
    parser.add_argument("out_dir", help="where summary.csv, table.md and the PNGs go")
    parser.add_argument(
        "--copy-metrics",
        action="store_true",
        help="also copy each run's metrics.csv to OUT_DIR/<env>/<algo>/seed<k>/",
    )
    parser.add_argument(
        "--command",
        help="the commands that made the runs, written into README.md (default: "
        "OUT_DIR/COMMANDS.sh if it exists, else the MuJoCo sweep's)",
    )
    parser.add_argument(
        "--print-table", action="store_true", help="also print table.md (Markdown) to stdout"
    )
    args = parser.parse_args(argv)
    start = time.perf_counter()
    runs = report(args.runs_dir, args.out_dir, args.copy_metrics, args.command)
    if args.print_table:
        print((Path(args.out_dir) / "table.md").read_text())
    print("\n".join(report_lines(runs, args.out_dir, time.perf_counter() - start)))


if __name__ == "__main__":
    main()
