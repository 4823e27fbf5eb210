"""The token-policy experiment (issue 39): GRPO, DAPO and TRG-GRPO on a task a tiny
language model learns on these CPUs in minutes.

The task: the prompt is ``sum T`` (``T`` from 0 to ``9 digits``); the answer ``digits``
digits separated by spaces, sampled as that many tokens (the tokenizer gives each spaced
digit one token; the chat template leaves the end-of-turn token outside the assistant's
tokens, so the length is fixed rather than learnt); the reward ``1 - min(|sum - T|, 5) /
5`` for a well-formed answer and 0 otherwise, so 1 means the digits sum to ``T``
exactly.

One run, top to bottom (CleanRL's shape): build the tokenizer and a tiny Qwen2
(:mod:`~torchrl_trgppo.experiments.tiny_lm`, seeded); teach it the answer's format by
supervised steps on random four-digit answers (TorchRL's ``SFTLoss``; the digits random,
so the rule is left to RL); then per iteration draw ``prompts`` targets, sample ``group``
answers for each (``TransformersWrapper(generate=True)``), reward them, form GRPO's
group-normalised advantage, score the conversations with the policy as the stored
inference log-probabilities (``generate=False``), and take ``epochs`` Adam steps on the
loss (``GRPOLoss``, ``DAPO`` or :class:`~torchrl_trgppo.llm.TRGGRPOLoss`). Each iteration
writes one row of ``metrics.csv``: the mean reward and the exact-sum rate, the response
tokens' entropy, the clip fraction (of the last epoch), the per-state KL between the policy before
and after the update (exact, over the vocabulary, mean and max over the answers' tokens) and, for
TRG-GRPO, its delta, mean upper range and clip fractions by old-probability bucket.

A run folder holds ``metrics.csv``, ``summary.json`` and ``checkpoint.pt`` (written
atomically every ``checkpoint_every`` iterations, loaded with ``weights_only=True``): a
run that stops resumes from its checkpoint, and a finished one is left as it is.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import itertools
import json
import math
import random
import time
from pathlib import Path

import torch

from torchrl_trgppo.experiments.checkpoint import load_checkpoint, save_checkpoint
from torchrl_trgppo.experiments.schema import LLM_ALGORITHMS as ALGORITHMS
from torchrl_trgppo.experiments.schema import LLMRunConfig
from torchrl_trgppo.token_bounds import PROB_BUCKETS

#: the reward's scale: an answer whose sum is this far from the target or further earns 0
REWARD_SCALE = 5

#: the metrics.csv columns, in order
COLUMNS = (
    "iteration", "reward", "exact", "well_formed", "entropy", "clip_fraction", "kl_mean",
    "kl_max", "delta", "clip_upper_mean",
    *(f"clip_fraction_p{i}" for i in range(len(PROB_BUCKETS) + 1)),
    *(f"clip_upper_p{i}" for i in range(len(PROB_BUCKETS) + 1)),
    *(f"tokens_p{i}" for i in range(len(PROB_BUCKETS) + 1)),
    "seconds",
)  # fmt: skip


@dataclasses.dataclass
class RunSettings(LLMRunConfig):
    """One run's settings: the schema's (``configs/llm.yaml``'s ``run``) and which
    algorithm and seed."""

    algo: str = "trg_grpo"
    seed: int = 0


def targets(digits: int) -> range:
    return range(0, 9 * digits + 1)


def prompt_text(target: int) -> str:
    return f"sum {target}"


def reward(answer: str, target: int, digits: int) -> tuple[float, bool]:
    """``(reward, well_formed)`` of an answer to ``sum target``."""
    parts = answer.strip().split()
    if len(parts) != digits or not all(len(p) == 1 and p.isdigit() for p in parts):
        return 0.0, False
    miss = min(abs(sum(int(p) for p in parts) - target), REWARD_SCALE)
    return 1.0 - miss / REWARD_SCALE, True


def corpus() -> list[str]:
    """The tokenizer's training texts: every prompt up to 4 digits' and every digit,
    spaced as answers."""
    digits = [" ".join(str((d + k) % 10) for d in range(10)) for k in range(10)]
    return [prompt_text(t) for t in targets(4)] + digits


def make_loss(settings: RunSettings, policy):
    from torchrl.objectives.llm.grpo import DAPO, GRPOLoss

    from torchrl_trgppo.llm import TRGGRPOLoss

    common = {"masking_strategy": "rlhf", "entropy_coeff": 0.0}
    eps = settings.clip_epsilon
    if settings.algo == "grpo":
        return GRPOLoss(policy, clip_epsilon=eps, **common)
    if settings.algo == "dapo":
        return DAPO(policy, clip_epsilon=(eps, settings.dapo_epsilon_high), **common)
    if settings.algo == "trg_grpo":
        return TRGGRPOLoss(
            policy, clip_epsilon=eps, delta=settings.delta, log_statistics=True, **common
        )
    raise ValueError(f"algo must be one of {ALGORITHMS}, got {settings.algo!r}.")


def per_state_kl(old_model, new_model, data) -> tuple[float, float, float]:
    """Over the answers' tokens: the mean and max of ``KL(pi_old(.|s) || pi(.|s))`` and
    the mean entropy of ``pi_old(.|s)``, exact over the vocabulary (the logits that
    predict each assistant token)."""
    ids = data.get(("tokens", "full"), as_padded_tensor=True, padding_side="left")
    attention = data.get(("masks", "all_attention_mask"), as_padded_tensor=True,
                         padding_side="left").long()  # fmt: skip
    assistant = data.get(("masks", "all_assistant_mask"), as_padded_tensor=True,
                         padding_side="left")[:, 1:]  # fmt: skip
    with torch.no_grad():
        old = torch.log_softmax(old_model(input_ids=ids, attention_mask=attention).logits, -1)
        new = torch.log_softmax(new_model(input_ids=ids, attention_mask=attention).logits, -1)
    old, new = old[:, :-1][assistant], new[:, :-1][assistant]
    kl = (old.exp() * (old - new)).sum(-1)
    entropy = -(old.exp() * old).sum(-1)
    return float(kl.mean()), float(kl.max()), float(entropy.mean())


def sft_phase(settings: RunSettings, model, tokenizer, rng: random.Random) -> float:
    """Supervised steps on random well-formed answers: the format, not the rule."""
    from torchrl.modules.llm import TransformersWrapper
    from torchrl.objectives.llm.sft import SFTLoss

    from torchrl_trgppo.experiments.tiny_lm import chat_batch

    policy = TransformersWrapper(
        model, tokenizer=tokenizer, generate=False, input_mode="history", pad_output=False
    )
    loss = SFTLoss(actor_network=policy, tokenizer=tokenizer, reduction="mean")
    optim = torch.optim.Adam(model.parameters(), lr=settings.sft_lr)
    value = math.nan
    for _ in range(settings.sft_steps):
        goals = [rng.choice(targets(settings.digits)) for _ in range(settings.sft_batch)]
        answers = [" ".join(str(rng.randrange(10)) for _ in range(settings.digits))
                   for _ in goals]  # fmt: skip
        out = loss(chat_batch([prompt_text(t) for t in goals], answers))
        optim.zero_grad()
        out.loss_sft.backward()
        optim.step()
        value = float(out.loss_sft.detach())
    return value


def rl_batch(settings, generator, scorer, goals):
    """Sample a group of answers per target, reward them, and score them: the batch the
    loss trains on (GRPO's advantage: the reward normalised within its group)."""
    from tensordict import TensorDict, lazy_stack
    from torchrl.data.llm import History
    from torchrl.modules.llm.policies.common import ChatHistory

    from torchrl_trgppo.experiments.tiny_lm import chat_batch

    prompts = [prompt_text(t) for t in goals for _ in range(settings.group)]
    items = [ChatHistory(prompt=History(role=["user"], content=[p], batch_size=(1,)))
             for p in prompts]  # fmt: skip
    with torch.no_grad():
        out = generator(TensorDict(history=lazy_stack(items), batch_size=(len(items),)))
    answers = [str(a) for a in out["text", "response"]]
    answers = [a.replace("<|im_end|>", "").strip() for a in answers]
    repeated = [t for t in goals for _ in range(settings.group)]
    scored = [reward(a, t, settings.digits) for a, t in zip(answers, repeated)]
    rewards = torch.tensor([r for r, _ in scored]).view(len(goals), settings.group)
    # GRPO's advantage by hand: TorchRL's MCAdvantage groups trajectories a collector
    # streams in, by prompt; this batch is built whole, in memory
    advantage = (rewards - rewards.mean(1, keepdim=True)) / (rewards.std(1, keepdim=True) + 1e-6)
    with torch.no_grad():
        data = scorer(chat_batch(prompts, answers))
    tokens = data.get(("tokens", "full"), as_padded_tensor=True)
    data["advantage"] = advantage.reshape(-1, 1, 1).expand(*tokens.shape, 1).clone()
    stats = {
        "reward": float(rewards.mean()),
        "exact": float((rewards == 1.0).float().mean()),
        "well_formed": sum(w for _, w in scored) / len(scored),
    }
    return data, stats


def run(
    settings: RunSettings, run_dir: Path, progress: bool = False, stop_at: int | None = None
) -> dict | None:
    """One run in ``run_dir`` (resumed from its checkpoint if there is one; left as it is
    if it has finished) -> its summary; with ``stop_at``, stop after that many iterations
    with a checkpoint (a chunk of a long run; not a setting of the run) and return None
    if the run has not finished."""
    from torchrl.modules.llm import TransformersWrapper

    from torchrl_trgppo.experiments.tiny_lm import build_tokenizer, tiny_causal_lm

    run_dir = Path(run_dir)
    summary_path = run_dir / "summary.json"
    if summary_path.is_file():
        return json.loads(summary_path.read_text())
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    record = dataclasses.asdict(settings)
    tokenizer = build_tokenizer(corpus(), vocab_size=300)
    model = tiny_causal_lm(len(tokenizer), hidden=settings.hidden, layers=settings.layers,
                           heads=4, seed=settings.seed)  # fmt: skip
    rng = random.Random(settings.seed)
    ckpt_path = run_dir / "checkpoint.pt"
    optim = torch.optim.Adam(model.parameters(), lr=settings.lr)
    start, sft_loss = 0, math.nan
    if ckpt_path.is_file():
        state = load_checkpoint(ckpt_path)
        if state["settings"] != json.dumps(record, sort_keys=True):
            raise ValueError(
                f"{ckpt_path} was written by other settings ({state['settings']}); use "
                f"another run folder."
            )
        model.load_state_dict(state["model"])
        optim.load_state_dict(state["optim"])
        start, sft_loss = int(state["iteration"]), float(state["sft_loss"])
        rng.setstate(_rng_state(state["python_rng"]))
        torch.set_rng_state(state["torch_rng"])
        _truncate_rows(run_dir / "metrics.csv", start)
    else:
        torch.manual_seed(settings.seed)
        sft_loss = sft_phase(settings, model, tokenizer, rng)
        model.eval()
        with open(run_dir / "metrics.csv", "w", newline="") as f:
            csv.writer(f).writerow(COLUMNS)
    generator = TransformersWrapper(
        model, tokenizer=tokenizer, generate=True, input_mode="history",
        return_log_probs=True, pad_output=False,
        # the answer is its first `digits` tokens (one digit each)
        generate_kwargs={"max_new_tokens": settings.digits, "do_sample": True,
                         "temperature": settings.temperature},
    )  # fmt: skip
    scorer = TransformersWrapper(
        model, tokenizer=tokenizer, generate=False, pad_output=True, input_mode="history"
    )
    loss = make_loss(settings, scorer)
    end = settings.iterations if stop_at is None else min(stop_at, settings.iterations)
    for iteration in range(start, end):
        t0 = time.perf_counter()
        goals = [rng.choice(targets(settings.digits)) for _ in range(settings.prompts)]
        data, row = rl_batch(settings, generator, scorer, goals)
        old = copy.deepcopy(model)
        for _ in range(settings.epochs):
            out = loss(data.clone())
            optim.zero_grad()
            out.loss_objective.backward()
            optim.step()
        row["kl_mean"], row["kl_max"], row["entropy"] = per_state_kl(old, model, data)
        # the last epoch's: the first one's ratios are all 1 (the batch was just scored)
        row["clip_fraction"] = float(out.clip_fraction)
        row.update(_trg_statistics(out))
        row["iteration"], row["seconds"] = iteration + 1, time.perf_counter() - t0
        with open(run_dir / "metrics.csv", "a", newline="") as f:
            csv.writer(f).writerow([_cell(row.get(c)) for c in COLUMNS])
        done = iteration + 1
        if done % settings.checkpoint_every == 0 or done == end:
            save_checkpoint({
                "settings": json.dumps(record, sort_keys=True), "model": model.state_dict(),
                "optim": optim.state_dict(), "iteration": done, "sft_loss": sft_loss,
                "python_rng": _rng_list(rng.getstate()), "torch_rng": torch.get_rng_state(),
            }, ckpt_path)  # fmt: skip
        if progress:
            print(f"{settings.algo} seed {settings.seed} it {done}: reward {row['reward']:.3f}",
                  flush=True)  # fmt: skip
    if end < settings.iterations:
        return None
    rows = read_rows(run_dir / "metrics.csv")
    tail = rows[-10:]
    summary = {
        "settings": record,
        "sft_loss": sft_loss,
        "final_reward": sum(r["reward"] for r in tail) / len(tail),
        "final_exact": sum(r["exact"] for r in tail) / len(tail),
        "iterations": len(rows),
    }
    tmp = summary_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(summary_path)
    return summary


def _trg_statistics(out) -> dict:
    if getattr(out, "delta", None) is None:
        return {}
    row = {"delta": float(out.delta), "clip_upper_mean": float(out.clip_upper_mean)}
    for i in range(len(PROB_BUCKETS) + 1):
        row[f"clip_fraction_p{i}"] = float(out.clip_fraction_by_prob[i])
        row[f"clip_upper_p{i}"] = float(out.clip_upper_by_prob[i])
        row[f"tokens_p{i}"] = float(out.token_fraction_by_prob[i])
    return row


def _cell(value):
    return "" if value is None else value


def _rng_list(state):
    # random's state as plain lists and numbers: a weights_only checkpoint holds no tuples
    # of other objects
    version, internal, gauss = state
    return [version, list(internal), gauss]


def _rng_state(saved):
    version, internal, gauss = saved
    return (int(version), tuple(int(x) for x in internal), gauss)


def _truncate_rows(path: Path, rows: int) -> None:
    # rows written after the checkpoint belong to iterations the resume repeats
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[: rows + 1]))


def read_rows(path: Path) -> list[dict]:
    """``metrics.csv`` as dicts of floats (empty cells NaN)."""
    with open(path, newline="") as f:
        return [{k: (float(v) if v != "" else math.nan) for k, v in row.items()}
                for row in csv.DictReader(f)]  # fmt: skip


# --------------------------------------------------------------------------------------
# Every run, and the report
# --------------------------------------------------------------------------------------


def run_one(args) -> dict | None:
    settings, run_dir, stop_at = args
    return run(settings, run_dir, stop_at=stop_at)


def run_all(
    base: RunSettings, algos, seeds: int, out_dir: Path, workers: int = 1,
    stop_at: int | None = None,
) -> list:  # fmt: skip
    """Every ``(algo, seed)`` run in ``out_dir/<algo>/seed_<k>``, ``workers`` at a time
    (one process each, one thread each); finished runs are read, stopped ones resumed,
    each up to ``stop_at`` iterations where it is given."""
    jobs = [
        (dataclasses.replace(base, algo=algo, seed=seed), Path(out_dir) / algo / f"seed_{seed}",
         stop_at)
        for seed in range(seeds)
        for algo in algos
    ]  # fmt: skip
    if workers <= 1:
        return [run_one(job) for job in jobs]
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        return pool.map(run_one, jobs, chunksize=1)


def find_llm_runs(out_dir: Path) -> dict[str, list[Path]]:
    """The finished run folders under ``out_dir``, by algorithm, in seed order."""
    found: dict[str, list[Path]] = {}
    for summary in sorted(Path(out_dir).glob("*/seed_*/summary.json")):
        found.setdefault(summary.parent.parent.name, []).append(summary.parent)
    for algo in found:
        found[algo].sort(key=lambda p: int(p.name.split("_")[1]))
    return found


def app_command(out_dir: Path, overrides: list[str] | None = None) -> str:
    """The command that made the runs under ``out_dir``: ``examples/llm.py`` with the
    task overrides (read from Hydra's ``.hydra/overrides.yaml`` where not given; the
    chunking ``stop_at_iteration`` left out) and the run folder."""
    if overrides is None:
        recorded = Path(out_dir) / ".hydra" / "overrides.yaml"
        overrides = []
        if recorded.is_file():
            from omegaconf import OmegaConf

            overrides = [str(o) for o in OmegaConf.load(recorded)]
    kept = [o for o in overrides if not o.startswith("stop_at_iteration=")]
    return " ".join(["python examples/llm.py", *kept, f"hydra.run.dir={out_dir}"])


def report(out_dir: Path, command: str | None = None, reps: int = 2000) -> dict:
    """``summary.json``, ``README.md`` and the figures of the runs under ``out_dir``:
    per algorithm the final reward (the mean of the last ten iterations, per run) with
    rliable's IQM and mean and their 95% stratified-bootstrap intervals, the exact-sum
    rate, and the curves (reward, entropy, per-state KL, clip fraction) and TRG-GRPO's
    ranges and clip fractions by old-probability bucket."""
    import numpy as np
    from rliable import metrics

    from torchrl_trgppo.experiments.statistics import estimates

    out_dir = Path(out_dir)
    runs = find_llm_runs(out_dir)
    if not runs:
        raise FileNotFoundError(f"no finished run (*/seed_*/summary.json) under {out_dir}")
    table: dict = {}
    curves: dict = {}
    for algo, dirs in runs.items():
        summaries = [json.loads((d / "summary.json").read_text()) for d in dirs]
        final = np.array([s["final_reward"] for s in summaries])
        exact = np.array([s["final_exact"] for s in summaries])
        entry = {"runs": len(final), "final_exact_mean": float(exact.mean())}
        if len(final) > 1:
            point, ci = estimates(
                ("llm", algo), {algo: final[:, None]},
                lambda s: np.array([metrics.aggregate_iqm(s), metrics.aggregate_mean(s)]),
                reps=reps,
            )  # fmt: skip
            entry["iqm"] = [float(point[algo][0]), *map(float, ci[algo][:, 0])]
            entry["mean"] = [float(point[algo][1]), *map(float, ci[algo][:, 1])]
        else:
            entry["iqm"] = entry["mean"] = [float(final[0]), math.nan, math.nan]
        table[algo] = entry
        rows = [read_rows(d / "metrics.csv") for d in dirs]
        n = min(len(r) for r in rows)
        curves[algo] = {c: np.array([[row[c] for row in r[:n]] for r in rows]) for c in COLUMNS}
    figures = _plot(curves, out_dir)
    summary = {"algorithms": table, "figures": [f.name for f in figures]}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _write_readme(summary, curves, out_dir / "README.md", command or app_command(out_dir))
    return summary


def _plot(curves: dict, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    figures = []
    panels = [
        ("reward", "mean reward"),
        ("entropy", "answer tokens' entropy (nats)"),
        ("kl_mean", "per-state KL(old || new), mean"),
        ("clip_fraction", "clip fraction"),
    ]
    # 1000 px wide: the docs show figures at their width or near it
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5))
    axes = axes.reshape(-1)
    for ax, (column, label) in zip(axes, panels):
        for algo, c in sorted(curves.items()):
            x = c["iteration"][0]
            y = c[column]
            ax.plot(x, np.nanmedian(y, 0), label=algo)
            ax.fill_between(x, np.nanpercentile(y, 25, 0), np.nanpercentile(y, 75, 0), alpha=0.2)
        ax.set_xlabel("iteration")
        ax.set_title(label, fontsize=10)
    axes[0].legend()
    fig.tight_layout()
    path = out_dir / "llm_curves.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    figures.append(path)
    if "trg_grpo" in curves:
        c = curves["trg_grpo"]
        k = len(PROB_BUCKETS) + 1
        names = (
            [f"p<={PROB_BUCKETS[0]}"]
            + [f"{lo}<p<={hi}" for lo, hi in itertools.pairwise(PROB_BUCKETS)]
            + [f"p>{PROB_BUCKETS[-1]}"]
        )
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        up = [np.nanmean(c[f"clip_upper_p{i}"]) for i in range(k)]
        frac = [np.nanmean(c[f"clip_fraction_p{i}"]) for i in range(k)]
        axes[0].bar(names, up)
        axes[0].axhline(1.2, color="k", lw=0.8, ls="--")
        axes[0].set_yscale("log")  # a rare token's u grows like delta / p
        axes[0].set_title("TRG-GRPO: mean upper ratio u by old probability (log)", fontsize=10)
        axes[1].bar(names, frac)
        axes[1].set_title("TRG-GRPO: clip fraction by old probability", fontsize=10)
        for ax in axes:
            ax.tick_params(axis="x", labelsize=8)
        fig.tight_layout()
        path = out_dir / "llm_trg_buckets.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        figures.append(path)
    return figures


def _write_readme(summary: dict, curves: dict, path: Path, command: str | None) -> None:
    import numpy as np

    lines = ["# GRPO, DAPO and TRG-GRPO on the digit-sum task", ""]
    if command:
        lines += ["Made by", "", "```", command, "```", ""]
    lines += [
        "Final reward: per run the mean reward of the last ten iterations; IQM and mean "
        "over runs with 95% stratified-bootstrap intervals (rliable). The other columns "
        "are means over runs and iterations.",
        "",
        "| algorithm | runs | final reward, IQM | final reward, mean | exact-sum rate (last 10) "
        "| entropy | KL mean | KL max | clip fraction |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for algo, e in sorted(summary["algorithms"].items()):
        c = curves[algo]

        def fmt(x):
            return f"{x[0]:.3f} [{x[1]:.3f}, {x[2]:.3f}]"

        lines.append(
            f"| {algo} | {e['runs']} | {fmt(e['iqm'])} | {fmt(e['mean'])} | "
            f"{e['final_exact_mean']:.3f} | {np.nanmean(c['entropy']):.3f} | "
            f"{np.nanmean(c['kl_mean']):.4f} | {np.nanmax(c['kl_max']):.3f} | "
            f"{np.nanmean(c['clip_fraction']):.3f} |"
        )
    lines += ["", *[f"![{f}]({f})" for f in summary["figures"]], ""]
    path.write_text("\n".join(lines))


if __name__ == "__main__":  # python -m torchrl_trgppo.experiments.llm_digits RUN_DIR
    import sys

    if len(sys.argv) != 2:
        raise SystemExit("usage: python -m torchrl_trgppo.experiments.llm_digits RUN_DIR")
    print(json.dumps(report(Path(sys.argv[1])), indent=2))
