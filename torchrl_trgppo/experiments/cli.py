"""Console entry points: ``trgppo-train``, ``trgppo-bandit`` and ``trgppo-llm`` (Hydra apps).

This is the only layer that knows Hydra: it composes ``configs/`` (at the repository
root; install with ``pip install -e .``), builds the TorchRL logger, and hands the
configuration to :class:`~torchrl_trgppo.experiments.trainer.Trainer` or the bandit experiments.
"""

from __future__ import annotations

import atexit
import errno
import json
import multiprocessing
import os
import sys
import threading
import time
import warnings
from pathlib import Path

from torchrl_trgppo.experiments.config import (
    CONFIG_DIR,
    ConfigWarning,
    register_resolvers,
    seed_dir,
)
from torchrl_trgppo.experiments.metrics import strict_json

__all__ = [
    "CONFIG_DIR",
    "bandit_main",
    "exit_after",
    "llm_main",
    "make_logger",
    "register_configs",
    "run_bandits",
    "run_llm",
    "seed_dir",
    "train",
    "train_main",
    "write_hydra_record",
]


def register_configs() -> None:
    """Put the schema (:mod:`~torchrl_trgppo.experiments.schema`) in Hydra's ConfigStore,
    under the names ``configs/`` lists in its defaults, and register the resolvers;
    idempotent. This module calls it on import, so Hydra's launchers' worker processes
    (which import the task function) compose with it too; a script of its own that composes
    ``configs/`` (``hydra.compose``) imports this module first."""
    from hydra.core.config_store import ConfigStore

    from torchrl_trgppo.experiments import schema

    register_resolvers()
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=schema.TrainConfig)
    cs.store(name="bandit_schema", node=schema.BanditConfig)
    cs.store(name="llm_schema", node=schema.LLMConfig)
    for name, node in schema.ALGO_SCHEMAS.items():
        cs.store(group="algo", name=name, node=node)


register_configs()


def make_logger(cfg, run_dir: str):
    """The TorchRL logger named by ``cfg.logger.backend`` (``none``: no extra logger)."""
    backend = cfg.logger.backend
    if backend == "none":
        return None
    from torchrl.record.loggers import get_logger

    name = f"{cfg.env.name}-{cfg.algo.name}-{seed_dir(cfg.seed, cfg.get('num_seeds', 1))}"
    kwargs = {}
    if backend == "wandb":
        kwargs = {"project": cfg.logger.project, "offline": cfg.logger.wandb_mode == "offline"}
    return get_logger(
        backend, logger_name=str(Path(run_dir) / "logs"), experiment_name=name, **kwargs
    )


def write_hydra_record(cfg, run_dir: str) -> None:
    """``.hydra/config.yaml``, ``hydra.yaml`` and ``overrides.yaml`` in ``run_dir``, as Hydra
    writes them, once the run's settings and its folder are accepted: ``configs/config.yaml``
    sets ``hydra.output_subdir: null``, so a refused resume leaves the earlier record (which
    ``benchmarks/bench_kl_one_update.py`` and the report read) as it was."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    hydra_cfg = HydraConfig.get()
    out = Path(run_dir) / ".hydra"
    out.mkdir(parents=True, exist_ok=True)
    overrides = list(hydra_cfg.overrides.task)
    # segments.yaml: every segment's overrides, the first run's and each resume's (the
    # other files are the last segment's)
    segments = []
    if cfg.get("resume", False):
        if (out / "segments.yaml").is_file():
            segments = list(OmegaConf.load(out / "segments.yaml"))
        elif (out / "overrides.yaml").is_file():
            segments = [list(OmegaConf.load(out / "overrides.yaml"))]
    records = {
        "config.yaml": cfg,
        "hydra.yaml": OmegaConf.create({"hydra": hydra_cfg}),
        "overrides.yaml": OmegaConf.create(overrides),
        "segments.yaml": OmegaConf.create([*segments, overrides]),
    }
    for name, node in records.items():
        tmp = out / f"{name}.tmp"
        OmegaConf.save(node, tmp)
        os.replace(tmp, out / name)


def _show_warnings(caught) -> None:
    # the configuration's as one line each; any other as Python shows it
    for w in caught:
        if issubclass(w.category, ConfigWarning):
            print(f"warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)


#: the errors of writing a run's files that end it with one line (exit status 1): disk
#: full or over quota, a file too large, a read-only or vanished folder, an I/O error
FILE_SYSTEM_FAULTS = {
    errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM,
    errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.EIO,
}  # fmt: skip

#: whether Hydra reached the app's task function: a failure before it (an override or a
#: type Hydra's composition refuses) is a refused configuration, exit status 2, not 1
TASK = {"started": False}


def train(cfg) -> dict:
    """Run one training job in Hydra's output directory; print its end in words
    (:func:`~torchrl_trgppo.experiments.metrics.summary_lines`; ``print_json=true`` prints
    the ``summary.json`` fields first) and return its summary.

    Exit status: 0 when the run trained to ``total_frames`` or ``stop_at_frames``; 2 for a
    configuration or run folder it refuses (nothing in the folder is touched), a folder
    another live run holds included (:mod:`~torchrl_trgppo.experiments.run_lock`); 3 when
    training diverged (``summary.json``'s ``status`` is ``"diverged"``); 128 + the signal's
    number after SIGINT or SIGTERM (``"stopped"``, with a checkpoint to resume from).
    """
    from hydra.core.hydra_config import HydraConfig

    from torchrl_trgppo.experiments.metrics import summary_lines
    from torchrl_trgppo.experiments.run_lock import RunFolderBusy, lock_run_folder
    from torchrl_trgppo.experiments.trainer import ConfigError, Trainer

    TASK["started"] = True
    run_dir = HydraConfig.get().runtime.output_dir
    caught = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConfigWarning)
            trainer = Trainer(cfg, run_dir, logger=None)
    except ConfigError as err:
        _show_warnings(caught)
        print(f"configuration error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    except (ValueError, TypeError) as err:  # a setting of the wrong kind deeper down
        _show_warnings(caught)
        print(f"configuration error: {type(err).__name__}: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    _show_warnings(caught)
    # before anything is written there: one run per folder
    try:
        lock_run_folder(run_dir)
    except RunFolderBusy as err:
        print(f"run folder error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    write_hydra_record(cfg, run_dir)
    trainer.logger = make_logger(cfg, run_dir)
    try:
        summary = trainer.run(progress=bool(cfg.progress))
    except OSError as err:  # disk full, a file made read-only mid-run: one line, exit 1
        if err.errno not in FILE_SYSTEM_FAULTS:
            raise
        where = err.filename or run_dir
        print(
            f"file system error: {where}: {err.strerror or err}. The checkpoint written "
            f"before it (if any) holds the last complete iteration: resume=true continues "
            f"from it once the fault is fixed.",
            file=sys.stderr,
        )
        raise SystemExit(1) from None
    finally:
        if trainer.logger is not None:  # TensorBoard's events are written on close
            trainer.logger.close()
    if cfg.print_json:  # the summary.json fields, as scripts may want them on stdout
        print(json.dumps(strict_json(summary), indent=2))
    summaries = summary if isinstance(summary, list) else [summary]
    print("\n".join(summary_lines(summaries, trainer.seed_dirs, run_dir)))
    if trainer.status == "diverged":
        raise SystemExit(3)
    if trainer.status == "stopped":  # a signal before the end (not one in its last iteration)
        raise SystemExit(128 + int(trainer.stopped_by))
    return summary


def exit_after(main) -> None:
    """Run ``main`` and end the process with its exit status, as ``sys.exit`` does, but
    without the interpreter's teardown where it has nothing left to do.

    Why: tearing down torch, its compiler and TorchRL (freeing every module's objects)
    takes about 2 s after a run here (2.1 s of a 14.5 s run of 8,192 frames) and writes
    nothing. Everything a run writes is closed by then (metrics, checkpoint, summary, the TorchRL
    logger); the ``atexit`` handlers still run (Hydra's and ``logging``'s, W&B's), then
    stdout and stderr are flushed and the process ends with ``os._exit``. Where threads
    the interpreter would join, or child processes, are still alive (a launcher's
    workers), its own exit is kept. An exception other than ``SystemExit`` propagates.
    """
    try:
        main()
        status = 0
    except SystemExit as stop:
        status = stop.code
    if status == 1 and not TASK["started"]:  # Hydra refused the configuration and said why
        status = 2
    main_thread = threading.main_thread()
    joined = [t for t in threading.enumerate() if t is not main_thread and not t.daemon]
    if joined or multiprocessing.active_children():
        sys.exit(status)
    if status is not None and not isinstance(status, int):
        print(status, file=sys.stderr)  # sys.exit's reading of a message
        status = 1
    atexit._run_exitfuncs()  # the handlers the interpreter's exit would run
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status or 0)


def train_main() -> None:
    import hydra

    register_resolvers()
    exit_after(hydra.main(config_path=CONFIG_DIR, config_name="config", version_base=None)(train))


def run_bandits(cfg) -> dict:
    """Every algorithm on both bandits, Example 1 and the sensitivity map -> summary.json,
    sensitivity.csv, the figures and README.md."""
    from hydra.core.hydra_config import HydraConfig

    from torchrl_trgppo.experiments import bandit, bandit_map
    from torchrl_trgppo.experiments.config import ConfigError, validate_bandit_config

    TASK["started"] = True
    try:
        validate_bandit_config(cfg)
    except ConfigError as err:
        print(f"configuration error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    start = time.perf_counter()
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    common = {
        "seeds": int(cfg.seeds),
        "iterations": int(cfg.iterations),
        "batch": int(cfg.batch),
        "epochs": int(cfg.epochs),
        "lr": float(cfg.lr),
        "baseline": bool(cfg.baseline),
    }
    summary = {"settings": {**common, "delta": cfg.delta, "clip_epsilon": 0.2}}
    for problem, run in (("discrete", bandit.run_discrete), ("continuous", bandit.run_continuous)):
        results, curves = {}, {}
        for algo in bandit.ALGORITHMS:
            out = run(algo, delta=cfg.delta, **common)
            results[algo] = bandit.summarize_run(out)
            curves[algo] = out["expected_reward"]
            print(f"{problem:10s} {algo:8s} trap rate {out['trap_rate']:.2f}", flush=True)
        for d in cfg.fixed_deltas:
            out = run("trgppo", delta=float(d), **common)
            results[f"trgppo_delta{d}"] = bandit.summarize_run(out)
            print(f"{problem:10s} trgppo delta={d} trap rate {out['trap_rate']:.2f}", flush=True)
        summary[problem] = results
        bandit.plot_curves(curves, out_dir / f"{problem}_bandit.png",
                           f"{problem} bandit, {cfg.seeds} seeds (mean, 25-75%)")  # fmt: skip
    summary["example1"] = {
        algo: bandit.example1_delta(int(cfg.example1_steps), algo) for algo in ("ppo", "trgppo")
    }
    m = cfg.map
    summary["map"] = {"settings": {k: (list(v) if not isinstance(v, (int, float)) else v)
                                   for k, v in m.items()}}  # fmt: skip
    rows = []
    for problem in ("discrete", "continuous"):
        rows += bandit_map.run_map(
            problem,
            actions_per_iteration=[int(a) for a in m.actions_per_iteration],
            lrs=[float(x) for x in m.lrs],
            epochs=[int(e) for e in m.epochs],
            baselines=[bool(b) for b in m.baselines],
            seeds=int(m.seeds),
            iterations=int(m.iterations),
        )
        bandit_map.plot_maps(rows, out_dir, problem)
        print(f"{problem:10s} sensitivity map: {sum(r['bandit'] == problem for r in rows)} "
              f"cells", flush=True)  # fmt: skip
    bandit_map.write_csv(rows, out_dir / "sensitivity.csv")
    summary["map"]["trapped_cells"] = bandit_map.trapped_cells(rows)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    overrides = " ".join(HydraConfig.get().overrides.task)
    bandit.write_readme(summary, out_dir / "README.md", f"python examples/bandit.py {overrides}")
    print("\n".join(bandit.summary_lines(summary, out_dir, time.perf_counter() - start)))
    return summary


def bandit_main() -> None:
    import hydra

    register_resolvers()
    exit_after(
        hydra.main(config_path=CONFIG_DIR, config_name="bandit", version_base=None)(run_bandits)
    )


def run_llm(cfg) -> dict:
    """GRPO, DAPO and TRG-GRPO on the digit-sum task
    (:mod:`~torchrl_trgppo.experiments.llm_digits`), every seed, then the report:
    ``<algo>/seed_<k>/`` run folders (a finished run is read, a stopped one resumed from
    its checkpoint), ``summary.json``, ``README.md`` and the figures. Exit status 2 for a
    setting it refuses, 1 for a file system fault."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    from torchrl_trgppo.experiments import llm_digits
    from torchrl_trgppo.experiments.checkpoint import check_run_folder
    from torchrl_trgppo.experiments.config import ConfigError, validate_llm_config

    TASK["started"] = True
    try:
        validate_llm_config(cfg)
    except ConfigError as err:
        print(f"configuration error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        check_run_folder(out_dir)
    except ValueError as err:
        print(f"run folder error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    start = time.perf_counter()
    base = llm_digits.RunSettings(**OmegaConf.to_container(cfg.run, resolve=True))
    stop_at = cfg.get("stop_at_iteration", None)
    try:
        results = llm_digits.run_all(
            base, list(cfg.algos), int(cfg.seeds), out_dir, int(cfg.workers), stop_at
        )
        if any(r is None for r in results):
            left = sum(r is None for r in results)
            print(f"stopped at iteration {stop_at}: {left} of {len(results)} runs have not "
                  f"finished; rerun the same command without stop_at_iteration (or with a "
                  f"larger one) to go on")  # fmt: skip
            return {}
        command = llm_digits.app_command(out_dir, list(HydraConfig.get().overrides.task))
        summary = llm_digits.report(out_dir, command)
    except ValueError as err:  # a run folder written by other settings
        print(f"run folder error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    except OSError as err:
        if err.errno not in FILE_SYSTEM_FAULTS:
            raise
        print(f"file system error: {err.filename or out_dir}: {err.strerror or err}. "
              f"Rerun the same command once it is fixed: finished runs are kept, the "
              f"others resume from their checkpoints.", file=sys.stderr)  # fmt: skip
        raise SystemExit(1) from None
    minutes = (time.perf_counter() - start) / 60
    for algo, e in sorted(summary["algorithms"].items()):
        iqm = e["iqm"]
        print(f"{algo:9s} final reward IQM {iqm[0]:.3f} [{iqm[1]:.3f}, {iqm[2]:.3f}] over "
              f"{e['runs']} runs")  # fmt: skip
    print(f"wrote {out_dir / 'README.md'} and {out_dir / 'summary.json'} ({minutes:.1f} min)")
    return summary


def llm_main() -> None:
    import hydra

    register_resolvers()
    exit_after(hydra.main(config_path=CONFIG_DIR, config_name="llm", version_base=None)(run_llm))


if __name__ == "__main__":
    train_main()
