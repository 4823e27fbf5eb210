"""Summaries, tables and figures from training runs' ``metrics.csv`` files.

``python -m torchrl_trgppo.report RUNS_DIR OUT_DIR`` finds every run below ``RUNS_DIR``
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
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

__all__ = [
    "THRESHOLDS",
    "avg_return_last",
    "iqm_with_ci",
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


def read_metrics(path: str | Path) -> dict[str, np.ndarray]:
    """``metrics.csv`` as a dict of float arrays, one entry per column."""
    with Path(path).open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    out = {}
    for key in rows[0]:
        vals = []
        for r in rows:
            try:
                vals.append(float(r[key]))
            except (TypeError, ValueError):
                vals.append(math.nan)
        out[key] = np.asarray(vals)
    return out


def avg_return_last(metrics: dict[str, np.ndarray], share: float = 0.4) -> float:
    """Mean return of the last ``share`` of the training episodes (by count)."""
    counts = np.nan_to_num(metrics.get("episodes", np.array([])), nan=0.0)
    means = np.nan_to_num(metrics.get("episode_return", np.array([])), nan=0.0)
    total = counts.sum()
    if total == 0:
        return math.nan
    want = share * total
    taken, acc = 0.0, 0.0
    for c, m in zip(counts[::-1], means[::-1]):
        if c == 0:
            continue
        w = min(c, want - taken)
        acc += w * m
        taken += w
        if taken >= want:
            break
    return acc / taken


def timesteps_to_threshold(metrics: dict[str, np.ndarray], threshold: float | None):
    """First frame count with ``return_mean100 >= threshold``, else None."""
    if threshold is None or "return_mean100" not in metrics:
        return None
    hit = np.nonzero(metrics["return_mean100"] >= threshold)[0]
    return int(metrics["frames"][hit[0]]) if len(hit) else None


def summarize_metrics(path: str | Path, total_frames: int | None = None, threshold=None) -> dict:
    """The ``summary.json`` fields of one run."""
    m = read_metrics(path)
    if not m:
        return {"frames": 0}
    frames = int(m["frames"][-1])
    wall = float(m["time_s"][-1])
    return {
        "frames": frames,
        "iterations": len(m["frames"]),
        "wall_time_s": wall,
        "fps": frames / wall if wall > 0 else math.nan,
        "avg_return_last40": avg_return_last(m, 0.4),
        "final_return_mean100": float(m["return_mean100"][-1]),
        "threshold": threshold,
        "timesteps_to_threshold": timesteps_to_threshold(m, threshold),
        "max_kl_mean": float(np.nanmean(m["kl_max"])),
    }


def iqm_with_ci(values, reps: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """Interquartile mean and its 95% percentile-bootstrap interval (rliable's statistic)."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if len(x) == 0:
        return math.nan, math.nan, math.nan
    iqm = float(stats.trim_mean(x, 0.25))
    rng = np.random.default_rng(seed)
    boot = stats.trim_mean(rng.choice(x, size=(reps, len(x)), replace=True), 0.25, axis=1)
    return iqm, float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))


def plot_learning_curve(metrics_csv, out_png, title: str = "", threshold=None) -> None:
    """Return (per iteration and mean of 100 episodes) against frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = read_metrics(metrics_csv)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    if m:
        ax.plot(
            m["frames"], m["episode_return"], alpha=0.3, lw=0.8, label="episodes this iteration"
        )
        ax.plot(m["frames"], m["return_mean100"], lw=1.6, label="mean of last 100 episodes")
    if threshold is not None:
        ax.axhline(threshold, ls="--", c="gray", lw=0.8, label="paper threshold")
    ax.set_xlabel("frames")
    ax.set_ylabel("episode return")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)
