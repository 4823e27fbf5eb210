"""A run's metrics: the fields of a row, the rows of an iteration, ``metrics.csv`` and the
logger, and the per-run ``summary.json`` and learning curve written from them.

The trainer writes one row per seed and iteration (:class:`MetricsLog`); the report
(:mod:`~torchrl_trgppo.experiments.report`) reads the same files back with
:func:`read_metrics` and the summaries defined here.
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
from pathlib import Path

import numpy as np

__all__ = [
    "METRIC_FIELDS",
    "TIMING_FIELDS",
    "MetricsLog",
    "avg_return_last",
    "iteration_rows",
    "last_share_mean",
    "machine",
    "plot_learning_curve",
    "read_metrics",
    "strict_json",
    "summarize_metrics",
    "timesteps_to_threshold",
    "truncate_csv",
    "write_summary",
]

#: the columns of ``metrics.csv``, in order
METRIC_FIELDS = [
    "iteration",
    "frames",
    "episode_return",
    "return_mean100",
    "episodes",
    "eval_return",
    "entropy",
    "kl_mean",
    "kl_max",
    "clip_upper_mean",
    "clip_upper_max",
    "clip_lower_mean",
    "clip_lower_min",
    "clip_wider_fraction",
    "clip_fraction",
    "kl_beta",
    "loss_objective",
    "loss_critic",
    "loss_entropy",
    "lr",
    "fps",
    "time_s",
    "collect_s",
    "prepare_s",
    "update_s",
    "eval_s",
]
#: the columns that are wall-clock times, which no two runs share
TIMING_FIELDS = ("fps", "time_s", "collect_s", "prepare_s", "update_s", "eval_s")


def iteration_rows(data, per_seed: dict, recent_returns, iteration: int, frames: int,
                   common: dict) -> list[dict]:  # fmt: skip
    """One ``metrics.csv`` row per seed of an iteration's ``[seed, sample]`` batch.

    Args:
        data: the batch, read for the episodes that ended in it (``("next", "done")``,
            ``("next", "episode_return")``).
        per_seed: each column's per-seed values (tensors ``[N]`` or lists).
        recent_returns: each seed's deque of its last 100 episode returns, extended here.
        iteration, frames: the counters after this iteration (frames per seed).
        common: the columns every seed shares (learning rate, timings).
    """
    n = len(recent_returns)
    done = data["next", "done"].reshape(n, -1)
    returns = data["next", "episode_return"].reshape(n, -1)
    columns = {k: v.tolist() if hasattr(v, "tolist") else list(v) for k, v in per_seed.items()}
    rows = []
    for k in range(n):
        finished = returns[k][done[k]].tolist()
        recent_returns[k].extend(finished)
        recent = recent_returns[k]
        rows.append({
            "iteration": iteration,
            "frames": frames,
            "episode_return": float(np.mean(finished)) if finished else math.nan,
            "return_mean100": float(np.mean(recent)) if recent else math.nan,
            "episodes": len(finished),
            **{name: values[k] for name, values in columns.items()},
            **common,
        })  # fmt: skip
    return rows


class MetricsLog:
    """Each seed's ``metrics.csv`` (appended to on a resume, in the file's own columns)
    and, optionally, a TorchRL logger (each metric prefixed ``seed<k>/`` when there are
    several seeds). A context manager: the files close on exit.
    """

    def __init__(self, seed_dirs, seeds, iteration: int, logger=None):
        self.seeds, self.logger = list(seeds), logger
        self.writers = []
        for d in seed_dirs:
            path = Path(d) / "metrics.csv"
            new_file = not path.exists() or iteration == 0
            fields = METRIC_FIELDS
            if not new_file:  # go on with the file's own columns (an older app's: fewer)
                with path.open(newline="") as old:
                    fields = next(csv.reader(old), None) or METRIC_FIELDS
            f = path.open("w" if new_file else "a", newline="")
            writer = csv.DictWriter(f, fieldnames=fields, restval=math.nan, extrasaction="ignore")
            if new_file:
                writer.writeheader()
                f.flush()  # a checkpoint before the first row stands on the header
            self.writers.append((f, writer))

    def write(self, rows: list[dict], frames: int) -> None:
        """One row per seed, flushed, and sent to the logger at step ``frames``."""
        for (f, writer), row in zip(self.writers, rows):
            writer.writerow(row)
            f.flush()
        if self.logger is not None:
            for seed, row in zip(self.seeds, rows):
                prefix = "" if len(self.seeds) == 1 else f"seed{seed}/"
                for k, v in row.items():
                    if k not in ("iteration", "frames"):
                        self.logger.log_scalar(prefix + k, v, step=frames)

    def close(self) -> None:
        for f, _ in self.writers:
            f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def truncate_csv(path: Path, rows: int) -> None:
    """Keep the header and the first ``rows`` rows of ``path``, atomically."""
    path = Path(path)
    if not path.exists():
        return
    with path.open() as f:
        lines = f.readlines()
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w") as f:
        f.writelines(lines[: rows + 1])
    os.replace(tmp, path)


def machine() -> str:
    """The machine a run ran on, in one line: CPU model, cores, torch's CPU kernels and
    version (what the report states its results were measured on)."""
    import torch

    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next(
                (line.split(":", 1)[1].strip() for line in f if line.startswith("model name")),
                model,
            )
    except OSError:
        pass
    return (
        f"{model}, {os.cpu_count()} cores, torch {torch.__version__} "
        f"({torch.backends.cpu.get_cpu_capability()} kernels)"
    )


def strict_json(value):
    """``value`` with every non-finite float as None, so that ``json.dumps`` writes strict
    JSON (``null``; Python's ``NaN`` and ``Infinity`` are not JSON)."""
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_summary(run_dir: Path, summary: dict, title: str, threshold=None) -> dict:
    """``summary.json`` (atomically) and ``learning_curve.png`` of the run in ``run_dir``:
    :func:`summarize_metrics` of its ``metrics.csv`` updated with ``summary`` and the
    :func:`machine` it ran on."""
    run_dir = Path(run_dir)
    out = summarize_metrics(run_dir / "metrics.csv", threshold=threshold)
    out.update(summary, machine=machine())
    tmp = run_dir / "summary.json.tmp"
    tmp.write_text(json.dumps(strict_json(out), indent=2, allow_nan=False) + "\n")
    os.replace(tmp, run_dir / "summary.json")
    plot_learning_curve(
        run_dir / "metrics.csv", run_dir / "learning_curve.png", title=title, threshold=threshold
    )
    return out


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


def last_share_mean(values: np.ndarray, share: float = 0.4) -> float:
    """Mean of the last ``share`` of a per-iteration curve (NaN entries skipped)."""
    values = np.asarray(values, dtype=float)
    n = len(values)
    k = max(1, round(share * n)) if n else 0
    tail = values[n - k :]
    tail = tail[np.isfinite(tail)]
    return float(tail.mean()) if len(tail) else math.nan


def summarize_metrics(path: str | Path, total_frames: int | None = None, threshold=None) -> dict:
    """The ``summary.json`` fields of one run."""
    m = read_metrics(path)
    if not m:
        return {"frames": 0}
    frames = int(m["frames"][-1])
    wall = float(m["time_s"][-1])
    kl_max = m["kl_max"][np.isfinite(m["kl_max"])]
    return {
        "frames": frames,
        "iterations": len(m["frames"]),
        "wall_time_s": wall,
        "fps": frames / wall if wall > 0 else math.nan,
        "avg_return_last40": avg_return_last(m, 0.4),
        "final_return_mean100": float(m["return_mean100"][-1]),
        "threshold": threshold,
        "timesteps_to_threshold": timesteps_to_threshold(m, threshold),
        "max_kl_mean": float(kl_max.mean()) if len(kl_max) else math.nan,
        "eval_return_last40": last_share_mean(m["eval_return"], 0.4)
        if "eval_return" in m
        else math.nan,
        # the share of the run's wall time its evaluation episodes took
        "eval_share": float(np.nansum(m["eval_s"]) / wall)
        if "eval_s" in m and wall > 0
        else math.nan,
    }


def last_finite(values) -> float:
    """The last finite entry of a per-iteration column (NaN if none)."""
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    return float(finite[-1]) if len(finite) else math.nan


def summary_lines(summaries: list[dict], seed_dirs: list, run_dir) -> list[str]:
    """A run's end in words: the task, algorithm and protocol, frames, wall time,
    frames/s and status, then per seed the final training return (the mean of the last
    100 episodes) and the last evaluation return (from its ``metrics.csv``), and the run
    folder. ``summary.json`` keeps every number."""

    def number(x) -> str:
        return "n/a" if x is None or not math.isfinite(x) else f"{x:.1f}"

    first = summaries[0]
    n = len(summaries)
    seed = first["seed"]
    seeds = f"seed {seed}" if n == 1 else f"{n} seeds ({seed}-{seed + n - 1})"
    each, per_seed = (" each", " per seed") if n > 1 else ("", "")
    wall, fps = first.get("wall_time_s", math.nan), first.get("fps", math.nan)
    lines = [
        f"{first['env']} {first['algo']} ({first['protocol']} protocol), {seeds}: "
        f"{first['frames']} frames{each} in {wall:.1f} s ({fps:.0f} frames/s{per_seed}), "
        f"status {first['status']}"
    ]
    for summary, d in zip(summaries, seed_dirs, strict=True):
        path = Path(d) / "metrics.csv"
        m = read_metrics(path) if path.exists() else {}
        last_eval = last_finite(m["eval_return"]) if "eval_return" in m else math.nan
        who = "" if n == 1 else f"seed {summary['seed']}: "
        lines.append(
            f"  {who}training return {number(summary.get('final_return_mean100'))} (mean of the "
            f"last 100 episodes), last evaluation return {number(last_eval)}"
        )
    lines.append(f"run folder: {run_dir}")
    return lines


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
