"""The training app's settings: every one checked, by name, before anything starts.

:func:`validate_config` is what the Hydra app runs first; :func:`run_configuration` is the
part of a configuration that changes a run's result, which a checkpoint records and a
resume must match. The configuration is any attribute-style mapping (the app passes its
DictConfig; ``configs/config.yaml`` documents every field); nothing here imports Hydra.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import os
import shutil
import warnings
from pathlib import Path

import torch

from torchrl_trgppo.kl2clip import DELTA_SIDES, GAUSSIAN_METHODS, max_gaussian_delta

__all__ = [
    "BETA_UPDATES",
    "CONFIG_DIR",
    "LOGGER_BACKENDS",
    "ConfigError",
    "ConfigWarning",
    "bounds_settings",
    "compile_step",
    "frames_note",
    "num_seeds",
    "planned_frames",
    "protocol_settings",
    "register_resolvers",
    "run_configuration",
    "seed_dir",
    "validate_bandit_config",
    "validate_config",
]

#: the apps' configuration (``configs/`` at the repository root: install with ``pip install -e .``)
CONFIG_DIR = str(Path(__file__).resolve().parents[2] / "configs")

ALGO_LOSSES = ("trgppo", "ppo", "kl_penalty")


def __getattr__(name):
    # where these lived before checkpoint.py held all of a run's checkpoint logic
    if name in ("CHECKPOINT", "CHECKPOINT_VERSION", "read_checkpoint"):
        from torchrl_trgppo.experiments import checkpoint

        return getattr(checkpoint, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# when the KL penalty's beta is adapted: Schulman et al.'s once per iteration, or TorchRL's
# KLPENPPOLoss after every minibatch
BETA_UPDATES = ("iteration", "minibatch")
COLLECTORS = ("fast", "torchrl", "multisync")
ADVANTAGE_NORMALIZATIONS = ("minibatch", "batch")
DISCRETE_VARIANTS = ("text", "released_atari")
# the released code's Atari runs (run.py:158-160)
RELEASED_ATARI_DELTA = 0.001


def seed_dir(seed, num_seeds) -> str:
    """A run's directory name: ``seed<k>``, or ``seeds<k>-<k+N-1>`` for ``num_seeds=N``
    (which then holds ``seed<k>/`` ... for each seed)."""
    seed, n = int(seed), int(num_seeds)
    return f"seed{seed}" if n == 1 else f"seeds{seed}-{seed + n - 1}"


def register_resolvers() -> None:
    """Register the OmegaConf resolver ``configs/config.yaml`` uses (``${seed_dir:...}``);
    the apps call it before Hydra composes, idempotently."""
    from omegaconf import OmegaConf

    OmegaConf.register_new_resolver("seed_dir", seed_dir, replace=True)


class ConfigError(ValueError):
    """A configuration that cannot run; the message names the setting."""


class ConfigWarning(UserWarning):
    """A configuration that runs, but not as its settings suggest; the message says the cost."""


LOGGER_BACKENDS = ("csv", "tensorboard", "wandb", "mlflow", "none")
# the package each optional TorchRL logger imports, and this project's extra with it
LOGGER_PACKAGES = {
    "tensorboard": ("tensorboard", "tensorboard"),
    "wandb": ("wandb", "wandb"),
    "mlflow": ("mlflow", "mlflow"),
}


def _check_known_keys(node, prefix: str = "") -> None:
    """Every key is one of its node's schema (:mod:`~torchrl_trgppo.experiments.schema`).

    OmegaConf refuses an unknown key at composition, except one added with Hydra's ``+``
    (``+ppo.gama=0.9``, Hydra's own hint for the typo ``ppo.gama``), which is recorded and
    would be ignored. A configuration without a schema (a plain mapping) is not checked."""
    from omegaconf import DictConfig, OmegaConf

    if not isinstance(node, DictConfig):
        return
    cls = OmegaConf.get_type(node)
    known = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else None
    for key in node.keys():
        if known is not None and key not in known:
            close = difflib.get_close_matches(str(key), sorted(known), n=1, cutoff=0.6)
            hint = f" Did you mean {prefix}{close[0]}?" if close else ""
            raise ConfigError(
                f"{prefix}{key} is not a setting of this app (its schema is "
                f"{cls.__name__} in torchrl_trgppo/experiments/schema.py); it would be "
                f"recorded and ignored.{hint}"
            )
        child = node.get(key)
        if isinstance(child, DictConfig):
            _check_known_keys(child, f"{prefix}{key}.")


def _check_types(cfg) -> None:
    """Types and ranges of the numeric and boolean settings, each named when wrong."""

    def get(path):
        node = cfg
        for part in path.split("."):
            node = node.get(part, None) if node is not None else None
        return node

    def integer(path, minimum):
        v = get(path)
        if v is None:
            return
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise ConfigError(f"{path} must be an integer >= {minimum}, got {v!r}.")

    def number(path, low, high, low_open=True):
        v = get(path)
        if v is None:
            return
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        ok = ok and (low < v if low_open else low <= v) and v <= high
        if not ok:
            side = ">" if low_open else ">="
            if low == -math.inf:
                raise ConfigError(f"{path} must be a finite number, got {v!r}.")
            if high == math.inf:
                raise ConfigError(f"{path} must be a finite number {side} {low}, got {v!r}.")
            side = "(" if low_open else "["
            raise ConfigError(f"{path} must lie in {side}{low}, {high}], got {v!r}.")

    for path in ("seed", "eval.every"):
        integer(path, 0)
    for path in ("total_frames", "threads", "checkpoint_every", "ppo.frames_per_batch",
                 "ppo.epochs", "ppo.minibatch_size", "collector.num_envs",
                 "collector.num_workers", "eval.episodes", "stop_at_frames"):  # fmt: skip
        integer(path, 1)
    number("ppo.lr", 0.0, math.inf)
    number("algo.clip_epsilon", 0.0, 1.0)
    number("protocol.log_std_init", -math.inf, math.inf)
    hidden = get("ppo.hidden")
    if hidden is not None and (
        isinstance(hidden, (str, bytes))
        or not hasattr(hidden, "__len__")
        or len(hidden) == 0
        or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in hidden)
    ):
        raise ConfigError(
            f"ppo.hidden must be a non-empty list of layer widths >= 1, got {hidden!r}."
        )
    number("ppo.gamma", 0.0, 1.0)
    number("ppo.gae_lambda", 0.0, 1.0)
    number("ppo.max_grad_norm", 0.0, math.inf)
    number("ppo.critic_coeff", 0.0, math.inf, low_open=False)
    number("algo.entropy_coeff", 0.0, math.inf, low_open=False)
    number("algo.dtarg", 0.0, math.inf)  # the KL penalty's (absent elsewhere)
    number("algo.beta", 0.0, math.inf)
    for path in ("resume", "progress", "compile", "ppo.anneal_lr", "ppo.clip_value",
                 "ppo.normalize_advantage", "env.obs_norm", "env.reward_norm"):  # fmt: skip
        v = get(path)
        if v is not None and not isinstance(v, bool):
            raise ConfigError(f"{path} must be true or false, got {v!r}.")
    if isinstance(get("algo.delta"), bool):
        raise ConfigError(f"algo.delta must be a positive number or 'auto', got {cfg.algo.delta}.")


def _check_env_id(env_id: str) -> None:
    """The gymnasium id must be registered; name the close matches when it is not."""
    import difflib

    import gymnasium as gym

    if env_id.startswith("ALE/"):
        try:
            import ale_py

            gym.register_envs(ale_py)
        except ImportError:
            raise ConfigError(
                f"env.id={env_id} is an Atari task: install the atari extra "
                f"(pip install -e '.[atari]')."
            ) from None
    if env_id not in gym.envs.registry:
        close = difflib.get_close_matches(env_id, list(gym.envs.registry), n=3, cutoff=0.6)
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(f"env.id={env_id} is not a registered gymnasium environment.{hint}")


def num_seeds(cfg) -> int:
    """``cfg.num_seeds`` (1 where the configuration has none)."""
    return int(cfg.get("num_seeds", 1) or 1)


def _check_num_seeds(cfg) -> None:
    n = cfg.get("num_seeds", 1)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"num_seeds must be an integer >= 1, got {n!r}.")
    if n == 1:
        return
    if cfg.env.kind == "atari":
        raise ConfigError(
            "num_seeds > 1 stacks MLP policies; the Atari CNN trains one seed per process "
            "(num_seeds=1, and hydra/launcher=cores for several): its update is arithmetic, "
            "not per-call overhead (a 256-frame minibatch costs about 80 times one frame's "
            "call), so stacking seeds would not pay on a CPU."
        )
    if cfg.collector.kind != "fast":
        raise ConfigError(
            f"num_seeds > 1 needs collector.kind=fast, got {cfg.collector.kind!r}: TorchRL's "
            f"collectors draw every seed's action noise from one generator, so a seed would "
            f"not reproduce its solo run (benchmarks/bench_seeds.py measures both collectors)."
        )


def validate_config(cfg, run_dir: Path | None = None) -> None:
    """Check every setting, by name, before an environment starts.

    The run directory (an earlier run's checkpoint, a resume's) is checked by
    :func:`~torchrl_trgppo.experiments.checkpoint.check_run_dir`; ``run_dir`` is accepted
    and unused, for callers of the older signature.
    """
    _check_known_keys(cfg)
    _check_types(cfg)
    _check_num_seeds(cfg)
    _check_env_id(str(cfg.env.id))
    ppo, algo = cfg.ppo, cfg.algo
    if int(cfg.total_frames) <= 0:
        raise ConfigError(f"total_frames must be positive, got {cfg.total_frames}.")
    if cfg.stop_at_frames is not None and int(cfg.stop_at_frames) <= 0:
        raise ConfigError(f"stop_at_frames must be positive, got {cfg.stop_at_frames}.")
    for name in ("frames_per_batch", "epochs", "minibatch_size"):
        if int(ppo[name]) <= 0:
            raise ConfigError(f"ppo.{name} must be positive, got {ppo[name]}.")
    if int(ppo.minibatch_size) > int(ppo.frames_per_batch):
        raise ConfigError(
            f"ppo.minibatch_size ({ppo.minibatch_size}) is larger than the batch "
            f"(ppo.frames_per_batch = {ppo.frames_per_batch})."
        )
    if int(ppo.frames_per_batch) % int(ppo.minibatch_size):
        raise ConfigError(
            f"ppo.frames_per_batch ({ppo.frames_per_batch}) must be a multiple of "
            f"ppo.minibatch_size ({ppo.minibatch_size})."
        )
    if int(ppo.frames_per_batch) % int(cfg.collector.num_envs):
        raise ConfigError(
            f"ppo.frames_per_batch ({ppo.frames_per_batch}) must be a multiple of "
            f"collector.num_envs ({cfg.collector.num_envs})."
        )
    if int(cfg.total_frames) < int(ppo.frames_per_batch):
        raise ConfigError(
            f"total_frames ({cfg.total_frames}) is smaller than one batch "
            f"(ppo.frames_per_batch = {ppo.frames_per_batch})."
        )
    if float(ppo.lr) <= 0:
        raise ConfigError(f"ppo.lr must be positive, got {ppo.lr}.")
    if algo.loss not in ALGO_LOSSES:
        raise ConfigError(f"algo.loss must be one of {ALGO_LOSSES}, got {algo.loss!r}.")
    if not 0 < float(algo.clip_epsilon) < 1:
        raise ConfigError(f"algo.clip_epsilon must lie in (0, 1), got {algo.clip_epsilon}.")
    if algo.loss == "kl_penalty":
        update = algo.get("beta_update", "iteration")
        if update not in BETA_UPDATES:
            raise ConfigError(f"algo.beta_update must be one of {BETA_UPDATES}, got {update!r}.")
    if algo.loss == "trgppo":
        delta = algo.delta
        if not (delta == "auto" or (isinstance(delta, (int, float)) and 0 < delta < math.inf)):
            raise ConfigError(f"algo.delta must be a positive number or 'auto', got {delta!r}.")
        if algo.method not in GAUSSIAN_METHODS:
            raise ConfigError(
                f"algo.method must be one of {GAUSSIAN_METHODS}, got {algo.method!r}."
            )
        side = algo.get("delta_side", "upper")
        if side not in DELTA_SIDES:
            raise ConfigError(f"algo.delta_side must be one of {DELTA_SIDES}, got {side!r}.")
        variant = algo.get("discrete_variant", "text")
        if variant not in DISCRETE_VARIANTS:
            raise ConfigError(
                f"algo.discrete_variant must be one of {DISCRETE_VARIANTS}, got {variant!r}."
            )
        truncate = algo.get("truncate", None)
        if truncate is not None and not isinstance(truncate, bool):
            raise ConfigError(f"algo.truncate must be true, false or null, got {truncate!r}.")
    norm = ppo.get("advantage_normalization", "minibatch")
    if norm not in ADVANTAGE_NORMALIZATIONS:
        raise ConfigError(
            f"ppo.advantage_normalization must be one of {ADVANTAGE_NORMALIZATIONS}, got {norm!r}."
        )
    ev = cfg.get("eval", None)
    if ev is not None and (int(ev.every) < 0 or int(ev.episodes) <= 0):
        raise ConfigError(
            f"eval.every must be >= 0 and eval.episodes positive, got {ev.every} and {ev.episodes}."
        )
    if cfg.collector.kind not in COLLECTORS:
        raise ConfigError(
            f"collector.kind must be one of {COLLECTORS}, got {cfg.collector.kind!r}."
        )
    if cfg.collector.kind == "multisync" and cfg.resume:
        raise ConfigError(
            "resume=true is not supported with collector.kind=multisync: the observation "
            "normalisation statistics live in the worker processes and are not checkpointed; "
            "use collector.kind=fast or torchrl for resumable runs."
        )
    if ev is not None and int(ev.every) > 0 and cfg.collector.kind == "multisync":
        raise ConfigError(
            "eval.every > 0 reads the training environments' observation statistics, which "
            "collector.kind=multisync keeps in its worker processes: set eval.every=0."
        )
    if int(cfg.checkpoint_every) <= 0:
        raise ConfigError(f"checkpoint_every must be positive, got {cfg.checkpoint_every}.")
    if cfg.env.kind not in ("mujoco", "classic", "atari"):
        raise ConfigError(f"env.kind must be mujoco, classic or atari, got {cfg.env.kind!r}.")
    logger = cfg.get("logger", None)
    if logger is not None and logger.backend in LOGGER_PACKAGES:
        package, extra = LOGGER_PACKAGES[logger.backend]
        import importlib.util

        if importlib.util.find_spec(package) is None:
            raise ConfigError(
                f"logger.backend={logger.backend} needs the {package} package, which is not "
                f'installed: pip install -e ".[{extra}]" (or logger=csv, the default).'
            )
    if logger is not None and logger.backend not in LOGGER_BACKENDS:
        raise ConfigError(
            f"logger.backend must be one of {LOGGER_BACKENDS}, got {logger.backend!r} "
            f"(or pick a file: logger=csv, tensorboard, wandb, none)."
        )
    compile_step(cfg)  # compile=true where it cannot work: refused by name
    if algo.loss == "trgppo" and algo.delta != "auto" and cfg.env.kind != "atari":
        _check_gaussian_delta(float(algo.delta), str(algo.method), str(cfg.env.id))
    _warn_threads(int(cfg.threads))
    note = frames_note(cfg)
    if note is not None:
        warnings.warn(note, ConfigWarning, stacklevel=2)


@functools.cache
def _action_dim(env_id: str) -> int | None:
    """The dimension of ``env_id``'s continuous action space (None: not continuous), from a
    throwaway instance: the spaces are known only once the environment is made."""
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        space = env.action_space
        return int(math.prod(space.shape)) if isinstance(space, gym.spaces.Box) else None
    finally:
        env.close()


def _check_gaussian_delta(delta: float, method: str, env_id: str) -> None:
    d = _action_dim(env_id)
    if d is None:
        return
    top = max_gaussian_delta(method, d)
    if delta > top:
        per_dim = " (delta / d at most 0.18)" if method == "reference" else ""
        raise ConfigError(
            f"algo.delta={delta:g} is above what algo.method={method} solves for {env_id}'s "
            f"{d} action dimensions: at most {top:g}{per_dim}. delta=auto gives PPO's range "
            f"at the mode (about 0.02-0.04 at eps = 0.2)."
        )


def _warn_threads(threads: int) -> None:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    if threads > cores:
        warnings.warn(
            f"threads={threads} is more than the {cores} cores this process may use: torch's "
            f"threads then wait for each other at every operation, which makes the small "
            f"networks' updates many times slower (about 50x at threads=999 on 2 cores); "
            f"threads=1 is the fastest for 64-unit MLPs.",
            ConfigWarning,
            stacklevel=3,
        )


def compile_step(cfg) -> bool:
    """Whether the update's minibatch step runs as one compiled graph
    (:class:`~torchrl_trgppo.experiments.step.MinibatchStep`).

    ``compile: null`` (the default) compiles the TRGPPO algorithms' step on a machine with
    a C++ compiler (inductor builds its CPU kernels with it) and vectorised CPU kernels,
    and runs it eagerly elsewhere and for the PPO baselines; ``true`` compiles and is
    refused by name where it cannot or where it would be slower; ``false`` runs eagerly.
    """
    wanted = cfg.get("compile", None)
    if wanted is False:
        return False
    loss = cfg.algo.loss
    cxx = os.environ.get("CXX", "g++")
    no_compiler = shutil.which(cxx) is None
    scalar_cpu = torch.backends.cpu.get_cpu_capability() == "DEFAULT"
    if wanted is None:
        if loss != "trgppo" or no_compiler or scalar_cpu:
            return False
        problem = inductor_cache_problem()
        if problem:
            warnings.warn(f"compile: null runs the update eagerly: {problem}", ConfigWarning,
                          stacklevel=2)  # fmt: skip
            return False
        return True
    if loss == "kl_penalty":
        raise ConfigError(
            f"compile=true cannot compile algo={cfg.algo.name}: TorchRL's KLPENPPOLoss "
            f"adapts its beta in place inside the loss, which torch.func's gradient cannot "
            f"trace. Run it with compile=false (or leave compile unset)."
        )
    if loss != "trgppo":
        raise ConfigError(
            f"compile=true is for the TRGPPO algorithms (algo.loss=trgppo): algo={cfg.algo.name}'s "
            f"ClipPPOLoss breaks the graph in TorchRL 0.15 (its _clip_bounds property), so its "
            f"compiled step is slower than the eager one. Run it with compile=false (or leave "
            f"compile unset)."
        )
    if no_compiler:
        raise ConfigError(
            f"compile=true needs a C++ compiler for inductor's CPU kernels: {cxx!r} (the CXX "
            f"environment variable, else g++) is not on PATH. Install one or set compile=false."
        )
    if scalar_cpu:
        raise ConfigError(
            "compile=true cannot build inductor's kernels with torch's scalar CPU kernels "
            "(ATEN_CPU_CAPABILITY=default): set compile=false or unset ATEN_CPU_CAPABILITY."
        )
    problem = inductor_cache_problem()
    if problem:
        raise ConfigError(f"compile=true: {problem}; fix it or set compile=false.")
    return True


def inductor_cache_problem() -> str | None:
    """Why inductor could not keep its compiled kernels (``None`` when it can): the folder
    the compiled step uses (``TORCHINDUCTOR_CACHE_DIR``, else the default with this CPU's
    capability appended, :func:`~torchrl_trgppo.experiments.step.inductor_cache_per_capability`)
    is a file, sits below a file, or cannot be written."""
    env = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if env is None:
        from torch._inductor.runtime.cache_dir_utils import default_cache_dir

        capability = torch.backends.cpu.get_cpu_capability().lower()
        env = f"{os.path.abspath(default_cache_dir())}_{capability}"
    path = Path(env)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                return f"the inductor cache folder {path} cannot be made: {p} is a file"
            if not os.access(p, os.W_OK | os.X_OK):
                return f"the inductor cache folder {path} is not writable ({p})"
            return None
    return None


def planned_frames(cfg) -> int:
    """The frames per seed a run trains: ``total_frames`` rounded up to whole batches (the
    loop collects a batch while fewer than ``total_frames`` frames are trained)."""
    batch = int(cfg.ppo.frames_per_batch)
    return -(-int(cfg.total_frames) // batch) * batch


def frames_note(cfg) -> str | None:
    """The line that says ``total_frames`` is rounded up to whole batches, or None."""
    planned = planned_frames(cfg)
    if planned == int(cfg.total_frames):
        return None
    return (
        f"total_frames={cfg.total_frames} is not a multiple of the batch "
        f"(ppo.frames_per_batch={cfg.ppo.frames_per_batch}): the run trains {planned} frames "
        f"({planned // int(cfg.ppo.frames_per_batch)} batches); the learning rate and bound "
        f"annealing follow total_frames. summary.json records both."
    )


def run_configuration(cfg) -> dict:
    """Every setting that changes a run's result, as plain data: what a checkpoint records.

    Left out: where and how the run is watched or stopped (``stop_at_frames``, ``resume``,
    ``progress``, ``checkpoint_every``, ``threads``, ``compile``, ``logger``).
    """

    def plain(node):
        if hasattr(node, "items"):
            return {str(k): plain(v) for k, v in node.items()}
        if isinstance(node, (list, tuple)) or type(node).__name__ == "ListConfig":
            return [plain(v) for v in node]
        return node

    out = {"seed": int(cfg.seed), "num_seeds": num_seeds(cfg),
           "total_frames": int(cfg.total_frames)}  # fmt: skip
    for group in ("env", "algo", "ppo", "protocol", "eval"):
        if cfg.get(group, None) is not None:
            out[group] = plain(cfg[group])
    out["collector"] = {"kind": cfg.collector.kind, "num_envs": int(cfg.collector.num_envs)}
    return out


_MODERN = {
    "name": "modern",
    "clip_action": True,
    "reset_return_at_done": True,
    "time_limit_terminal": False,
    "log_std_init": 0.0,
}


def protocol_settings(cfg) -> dict:
    """The protocol settings (``configs/protocol``); a config without them is modern."""
    out = dict(_MODERN)
    if cfg.get("protocol", None) is not None:
        out.update({k: cfg.protocol[k] for k in cfg.protocol})
    return out


def bounds_settings(algo, discrete: bool) -> dict:
    """KLToClip's and TRGClipPPOLoss's bound settings from ``algo`` for this policy."""
    out = {
        "delta": algo.delta,
        "method": algo.method,
        "delta_side": algo.get("delta_side", "upper"),
        "truncate": algo.get("truncate", None),
        "anneal": False,
    }
    if discrete:
        if algo.get("discrete_variant", "text") == "released_atari":
            delta = RELEASED_ATARI_DELTA if out["delta"] == "auto" else out["delta"]
            out.update(delta=delta, truncate=False, anneal=True)
        elif out["truncate"] is None:
            out["truncate"] = True  # the paper's text; `method` is for Gaussians only
    return out


def validate_bandit_config(cfg) -> None:
    """Check every setting of the bandit app (``configs/bandit.yaml``, schema
    ``BanditConfig``) by name before any run: unknown keys (Hydra's ``+`` included),
    positive counts, a positive finite step size, ``delta`` ``"auto"`` or a number in the
    discrete and one-dimensional Gaussian bounds' range, and the map's lists non-empty with
    each entry valid."""
    from torchrl_trgppo.kl2clip import max_gaussian_delta

    _check_known_keys(cfg)
    top = max_gaussian_delta("exact", 1)

    def count(path, v):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{path} must be a positive integer, got {v!r}.")

    def step_size(path, v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < math.inf:
            raise ConfigError(f"{path} must be a positive finite number, got {v!r}.")

    def a_delta(path, v, auto=True):
        if auto and v == "auto":
            return
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= top:
            rule = "'auto' or " if auto else ""
            raise ConfigError(f"{path} must be {rule}a number in (0, {top}], got {v!r}.")

    def a_list(path, v, check):
        if isinstance(v, (str, bytes)) or not hasattr(v, "__len__") or not len(v):
            raise ConfigError(f"{path} must be a non-empty list, got {v!r}.")
        for i, item in enumerate(v):
            check(f"{path}[{i}]", item)

    for name in ("seeds", "iterations", "batch", "epochs", "example1_steps"):
        count(name, cfg[name])
    step_size("lr", cfg.lr)
    if not isinstance(cfg.baseline, bool):
        raise ConfigError(f"baseline must be true or false, got {cfg.baseline!r}.")
    a_delta("delta", cfg.delta)
    for i, d in enumerate(cfg.fixed_deltas):  # may be empty: no fixed-delta runs
        a_delta(f"fixed_deltas[{i}]", d, auto=False)
    m = cfg.map
    count("map.seeds", m.seeds)
    count("map.iterations", m.iterations)
    a_list("map.actions_per_iteration", m.actions_per_iteration, count)
    a_list("map.lrs", m.lrs, step_size)
    a_list("map.epochs", m.epochs, count)

    def a_bool(path, v):
        if not isinstance(v, bool):
            raise ConfigError(f"{path} must be true or false, got {v!r}.")

    a_list("map.baselines", m.baselines, a_bool)


def validate_llm_config(cfg) -> None:
    """Check every setting of the token-policy app (``configs/llm.yaml``, schema
    ``LLMConfig``) by name before any run: unknown keys, the algorithms, positive counts
    and step sizes, a temperature above 0, PPO's epsilons in (0, 1), and ``delta``
    ``"auto"`` or a positive number."""
    from torchrl_trgppo.experiments.schema import LLM_ALGORITHMS

    _check_known_keys(cfg)
    algos = list(cfg.algos)
    if not algos or any(a not in LLM_ALGORITHMS for a in algos) or len(set(algos)) != len(algos):
        raise ConfigError(f"algos must be distinct entries of {list(LLM_ALGORITHMS)}, got {algos}.")
    counts = {"seeds": cfg.seeds, "workers": cfg.workers}
    counts.update({f"run.{k}": cfg.run[k] for k in (
        "iterations", "digits", "prompts", "group", "epochs", "sft_steps", "sft_batch",
        "hidden", "layers", "checkpoint_every")})  # fmt: skip
    if cfg.run.digits > 4:
        raise ConfigError(f"run.digits must be at most 4 (the tokenizer's prompts go to sum "
                          f"36), got {cfg.run.digits}.")  # fmt: skip
    for path, v in counts.items():
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{path} must be a positive integer, got {v!r}.")
    stop = cfg.get("stop_at_iteration", None)
    if stop is not None and (isinstance(stop, bool) or not isinstance(stop, int) or stop < 1):
        raise ConfigError(f"stop_at_iteration must be null or a positive integer, got {stop!r}.")
    if cfg.run.group < 2:
        raise ConfigError(f"run.group must be at least 2 (GRPO's advantage), got {cfg.run.group}.")
    for path in ("lr", "sft_lr", "temperature"):
        v = cfg.run[path]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < math.inf:
            raise ConfigError(f"run.{path} must be a positive finite number, got {v!r}.")
    for path in ("clip_epsilon", "dapo_epsilon_high"):
        v = cfg.run[path]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < 1:
            raise ConfigError(f"run.{path} must be a number in (0, 1), got {v!r}.")
    d = cfg.run.delta
    if d != "auto" and (
        isinstance(d, bool) or not isinstance(d, (int, float)) or not 0 < d < math.inf
    ):
        raise ConfigError(f"run.delta must be 'auto' or a positive number, got {d!r}.")
