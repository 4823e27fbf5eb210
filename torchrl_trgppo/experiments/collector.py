"""A lean TorchRL collector for gymnasium environments.

TorchRL's generic ``Collector`` over a ``GymEnv`` spends about 1 ms per step on
TensorDict bookkeeping, transforms and spec checks, against 0.06 ms for the MuJoCo
simulator itself; at the paper's one environment and 2048 steps per batch that is more
than the whole PPO update. ``GymCollector`` is a ``torchrl.collectors.BaseCollector``
that steps gymnasium environments directly with preallocated arrays, runs the policy
network on plain tensors, and hands out the same TensorDict layout TorchRL's collectors
do (``observation``, the distribution parameters, ``action``, ``action_log_prob``,
``("next", "observation" | "reward" | "done" | "terminated" | "truncated")``), so GAE,
``KLToClip``, replay buffers and the losses consume it unchanged.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable, Iterator

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictModule, TensorDictModule
from torchrl.collectors import BaseCollector

from torchrl_trgppo.experiments.envs import below_normalization
from torchrl_trgppo.experiments.models import inference_function
from torchrl_trgppo.experiments.stacked_mujoco import stacked_mujoco

__all__ = ["GymCollector", "TorchRLCollector", "make_torchrl_env", "split_actor", "traced"]


def traced(module: torch.nn.Module, example: torch.Tensor):
    """A ``torch.jit.trace`` of ``module`` for inputs shaped like ``example``, sharing its
    parameters: it runs the same operations without ``nn.Module``'s per-call overhead,
    about a third of the per-step cost of a 64-unit MLP (``torch.compile`` is slower at one
    sample: its guards cost more than the call). A network jit cannot trace is returned
    as it is (it still runs, just slower)."""
    try:
        # the trace is of one fixed layout; tensordict's shape check warns about it
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            return torch.jit.trace(module, example, check_trace=False)
    except Exception:
        return module


def split_actor(actor):
    """The actor's parameter network (a TensorDictModule) and its probabilistic module."""
    net, prob = None, None
    for module in actor.modules():
        if isinstance(module, ProbabilisticTensorDictModule):
            prob = module
        elif isinstance(module, TensorDictModule) and net is None and module is not actor:
            net = module
    if net is None or prob is None:
        raise TypeError(
            "GymCollector needs a ProbabilisticActor built as (TensorDictModule network, "
            "probabilistic module)."
        )
    return net, prob


class GymCollector(BaseCollector):
    """Collects ``frames_per_batch`` steps per iteration from gymnasium envs.

    Actions are drawn from the actor's own distribution: ``loc + scale * noise`` for an
    unsquashed diagonal Gaussian (``Normal``, ``IndependentNormal``), a categorical draw
    for ``Categorical``; any other distribution (``TanhNormal``, ...) is refused, use
    :class:`TorchRLCollector` for those. The network runs through
    :func:`~torchrl_trgppo.experiments.models.inference_function` where it is one of the
    project's (else a ``torch.jit.trace``). From two environments on, where every one
    ends in :class:`~torchrl_trgppo.experiments.envs.BaselinesNormalize`, the collector
    steps them below it (and below ``ClipAction``) and normalises the stacked arrays
    with :class:`~torchrl_trgppo.experiments.envs.StackedNormalize`; the MuJoCo tasks
    :class:`~torchrl_trgppo.experiments.stacked_mujoco.StackedMujoco` supports are then
    stepped with gymnasium's physics and their observations and rewards computed on the
    stacked arrays: the same values, bit for bit.

    Args:
        env_fns: one callable per environment returning a (seeded) gymnasium env; with
            ``num_seeds`` the first ``len(env_fns) // num_seeds`` belong to seed 0, and so on.
        actor: a ``ProbabilisticActor`` whose network reads ``"observation"`` and writes
            the distribution parameters (``loc``/``scale`` or ``logits``).
        frames_per_batch: steps per yielded batch, over all environments.
        total_frames: the collector stops after this many frames (``-1``: never).
        seed: environment ``i`` is reset with ``seed + i`` the first time (with
            ``num_seeds``: ``seeds[k] + i`` for the ``i``-th environment of seed ``k``).
        num_seeds: ``None`` (one run) or the number of independent runs whose
            environments these are, for an actor with a leading seed dimension
            (:func:`~torchrl_trgppo.experiments.models.build_seed_actor_critic`).
        generators: with ``num_seeds``, one ``torch.Generator`` per seed for its action
            noise (without: the global generator).
        seeds: with ``num_seeds``, the seeds' first reset seeds (default ``seed + k``).
        stacked_step: take :class:`~torchrl_trgppo.experiments.stacked_mujoco.StackedMujoco`
            where it applies (the default); ``False`` steps every environment through
            gymnasium's own chain (the same values, slower: for comparison).

    Attributes:
        physics: the :class:`~torchrl_trgppo.experiments.stacked_mujoco.StackedMujoco`
            stepping the environments, or ``None`` (gymnasium's own step).

    Yields:
        TensorDicts of batch shape ``[num_envs, steps]`` (time last), or
        ``[num_seeds, envs_per_seed, steps]`` with ``num_seeds``, with
        ``("next", "episode_return")``, the raw running return of the episode.
    """

    def __init__(
        self,
        env_fns: list[Callable[[], gym.Env]],
        actor,
        frames_per_batch: int,
        total_frames: int = -1,
        seed: int = 0,
        num_seeds: int | None = None,
        generators: list[torch.Generator] | None = None,
        seeds: list[int] | None = None,
        stacked_step: bool = True,
    ):
        super().__init__()
        if frames_per_batch % len(env_fns):
            raise ValueError(
                f"frames_per_batch ({frames_per_batch}) must be a multiple of the number of "
                f"environments ({len(env_fns)})."
            )
        n_seeds = 1 if num_seeds is None else int(num_seeds)
        if len(env_fns) % n_seeds:
            raise ValueError(
                f"num_seeds ({num_seeds}) must divide the number of environments ({len(env_fns)})."
            )
        if generators is not None and len(generators) != n_seeds:
            raise ValueError(f"generators: need one per seed ({n_seeds}), got {len(generators)}.")
        self.num_seeds = num_seeds
        self.generators = generators
        self._net, self._prob = split_actor(actor)
        cls = self._prob.distribution_class
        name = getattr(cls, "__name__", str(cls))
        if name not in ("Normal", "IndependentNormal", "Categorical"):
            raise TypeError(
                f"GymCollector samples unsquashed Gaussian (Normal, IndependentNormal) and "
                f"Categorical policies itself; this actor's distribution is {name}: use "
                f"TorchRLCollector (collector.kind=torchrl), which samples from it."
            )
        self.envs = [fn() for fn in env_fns]
        self.actor = actor
        self.frames_per_batch = frames_per_batch
        self.total_frames = total_frames
        self.frames = 0
        self._seeds = list(seeds) if seeds is not None else [seed + k for k in range(n_seeds)]
        self._obs = None
        space = self.envs[0].action_space
        self.discrete = isinstance(space, gym.spaces.Discrete)
        self._param_keys = list(self._net.out_keys)
        # Baselines' normalisation and the action clip on the stacked arrays, the
        # environments stepped below them (from two environments on)
        self._stacked, self._inner, self._action_bounds = below_normalization(self.envs)
        # and there, the supported MuJoCo tasks' step on the stacked arrays too
        use = stacked_step and self._stacked is not None
        self.physics = stacked_mujoco(self._inner) if use else None

    # -- BaseCollector interface ---------------------------------------------------------
    def set_seed(self, seed: int | list[int], static_seed: bool = False) -> int:
        """Restart the episodes at the next batch, resetting with ``seed`` (one per seed
        with ``num_seeds``, or an int for seed 0, the others following it)."""
        seeds = list(seed) if isinstance(seed, (list, tuple)) else None
        self._seeds = seeds or [int(seed) + k for k in range(len(self._seeds))]
        self._obs = None
        return seed

    def state_dict(self) -> dict:
        return {"frames": self.frames}

    def load_state_dict(self, state_dict: dict, **kwargs) -> None:
        self.frames = int(state_dict["frames"])

    def shutdown(self, *args, **kwargs) -> None:
        for env in self.envs:
            env.close()

    def episodes(self) -> dict | None:
        """The running episodes (each environment's state and the current observations),
        for a checkpoint; ``None`` where an environment's state cannot be captured."""
        from torchrl_trgppo.experiments.envs import episode_state

        if self._obs is None:
            return None
        states = [episode_state(env) for env in self.envs]
        if any(s is None for s in states):
            return None
        return {"envs": states, "observation": torch.from_numpy(self._obs.copy())}

    def restore_episodes(self, episodes: dict) -> None:
        """Continue the episodes :meth:`episodes` captured, exactly where they were."""
        from torchrl_trgppo.experiments.envs import load_episode_state

        self._reset()  # the wrappers want a reset before the first step
        for env, state in zip(self.envs, episodes["envs"]):
            load_episode_state(env, state)
        self._obs = episodes["observation"].numpy().copy()

    def iterator(self) -> Iterator[TensorDictBase]:
        while self.total_frames < 0 or self.frames < self.total_frames:
            batch = self.rollout()
            self.frames += batch.numel()
            yield batch

    # -- collection ----------------------------------------------------------------------
    @property
    def _lead(self) -> tuple[int, ...]:
        # the network's leading dims for the stacked observations
        n = len(self.envs)
        return (n,) if self.num_seeds is None else (self.num_seeds, n // self.num_seeds)

    def _policy_fn(self):
        # made again every batch: it reads the weights (and the scale) of the last update
        fn = inference_function(self._net.module)
        if fn is not None:
            return fn
        if getattr(self, "_traced", None) is None:
            obs = torch.from_numpy(self._obs)
            obs = obs.float() if obs.is_floating_point() else obs
            self._traced = traced(self._net.module, obs.reshape(*self._lead, *obs.shape[1:]))
        return self._traced

    def _reset(self):
        per_seed = len(self.envs) // len(self._seeds)
        obs = []
        for i, env in enumerate(self.envs):
            o, _ = env.reset(seed=self._seeds[i // per_seed] + i % per_seed)
            obs.append(o)
        self._obs = np.stack(obs)

    def _sample(self, out: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """Actions for the network's outputs, each seed's noise from its own generator."""
        gens = self.generators
        if self.discrete:
            probs = torch.softmax(out[0], -1)
            if gens is None:
                return torch.multinomial(probs.reshape(-1, probs.shape[-1]), 1).reshape(
                    probs.shape[:-1]
                )
            return torch.stack(
                [torch.multinomial(p, 1, generator=g).squeeze(-1) for p, g in zip(probs, gens)]
            )
        loc, scale = out[0], out[1]
        if gens is None:
            return loc + scale * torch.randn_like(loc)
        if len(gens) == 1:  # the same draw as the stack of one, a call less
            return loc + scale * torch.randn(loc.shape[1:], generator=gens[0]).unsqueeze(0)
        noise = torch.stack([torch.randn(loc.shape[1:], generator=g) for g in gens])
        return loc + scale * noise

    def _step(self, action, t, next_buf, reward, terminated, truncated, ep_return):
        """Step every environment with its row of ``action``, write step ``t`` into the
        buffers and reset the finished episodes; returns the next observations."""
        stacked = self._stacked
        envs = self.envs if stacked is None else self._inner
        if stacked is not None and self._action_bounds is not None:
            action = np.clip(action, *self._action_bounds)  # ClipAction's, for all at once
        first = {}
        if self.physics is not None:  # gymnasium's step, on the stacked arrays
            obs, rewards, term, trunc, ret = self.physics.step(action)
            terminated[:, t, 0] = term
            truncated[:, t, 0] = trunc
            ep_return[:, t, 0] = ret
            for i in np.flatnonzero(term | trunc):
                first[i] = self.physics.reset(i)
        else:
            obs = np.empty_like(next_buf[:, t])
            rewards = np.empty(len(envs), np.float64)  # the raw rewards, before float32
            for i, env in enumerate(envs):
                o, r, term, trunc, info = env.step(action[i])
                obs[i] = o
                rewards[i] = r
                terminated[i, t, 0] = term
                truncated[i, t, 0] = trunc
                ep_return[i, t, 0] = info["raw_return"]
                if term or trunc:  # the last observation is stored, the next episode starts
                    first[i] = env.reset()[0]
        if stacked is not None:  # the wrappers' normalisation, in their order
            done = terminated[:, t, 0] | truncated[:, t, 0]
            # first holds the finished environments in ascending order, as step wants
            reset = np.stack(list(first.values())) if first else None
            obs, rewards, reset = stacked.step(obs, rewards, done, reset)
            first = dict(zip(first, reset)) if first else {}
        reward[:, t, 0] = rewards
        next_buf[:, t] = obs
        for i, o in first.items():
            obs[i] = o
        return obs

    @torch.no_grad()
    def rollout(self) -> TensorDictBase:
        """One batch of ``frames_per_batch`` steps, continuing the running episodes."""
        if self._obs is None:
            self._reset()
        n, steps = len(self.envs), self.frames_per_batch // len(self.envs)
        lead = self._lead
        obs_buf = np.empty((n, steps, *self._obs.shape[1:]), dtype=self._obs.dtype)
        next_buf = np.empty_like(obs_buf)
        reward = np.empty((n, steps, 1), dtype=np.float32)
        terminated = np.zeros((n, steps, 1), dtype=bool)
        truncated = np.zeros((n, steps, 1), dtype=bool)
        ep_return = np.zeros((n, steps, 1), dtype=np.float32)
        params, actions = None, None
        module = self._policy_fn()
        if self._stacked is not None:
            self._stacked.load()
        if self.physics is not None:
            self.physics.load()
        obs = self._obs
        floating = np.issubdtype(obs.dtype, np.floating)
        # the per-step writes go through numpy views of the buffers: a numpy assignment
        # costs a fifth of a torch one, and at one environment the step's overhead is
        # the collection's cost
        for t in range(steps):
            obs_buf[:, t] = obs
            obs_t = torch.from_numpy(obs)
            if floating:  # MuJoCo gives float64; Atari frames stay uint8
                obs_t = obs_t.float()
            out = module(obs_t.reshape(*lead, *obs_t.shape[1:]))
            out = out if isinstance(out, tuple) else (out,)
            action = self._sample(out)
            action_np = action.numpy().reshape(n, *action.shape[len(lead) :])
            if params is None:  # shapes known after the first forward
                params = [torch.empty(n, steps, *v.shape[len(lead) :], dtype=v.dtype) for v in out]
                actions = torch.empty(n, steps, *action_np.shape[1:], dtype=action.dtype)
                params_np = [p.numpy() for p in params]
                actions_np = actions.numpy()
            for buf, v in zip(params_np, out):
                buf[:, t] = v.numpy().reshape(n, *v.shape[len(lead) :])
            actions_np[:, t] = action_np
            obs = self._step(action_np, t, next_buf, reward, terminated, truncated, ep_return)
        if self._stacked is not None:
            self._stacked.store()
        if self.physics is not None:
            self.physics.store()
        self._obs = obs

        td = TensorDict(
            {
                "observation": torch.from_numpy(obs_buf),
                "action": actions,
                **dict(zip(self._param_keys, params)),
                "next": {
                    "observation": torch.from_numpy(next_buf),
                    "reward": torch.from_numpy(reward),
                    "terminated": torch.from_numpy(terminated),
                    "truncated": torch.from_numpy(truncated),
                    "done": torch.from_numpy(terminated | truncated),
                    "episode_return": torch.from_numpy(ep_return),
                },
            },
            batch_size=[n, steps],
        )
        if td["observation"].is_floating_point():
            td["observation"] = td["observation"].float()
            td["next", "observation"] = td["next", "observation"].float()
        if self.num_seeds is not None:
            td = td.reshape(*lead, steps)
        # log-probs batch-wise from the stored parameters, with TorchRL's own distribution
        td[self._prob.log_prob_key] = self._prob.get_dist(td).log_prob(td["action"])
        return td


def make_torchrl_env(spec, seed: int):
    """A TorchRL env over :func:`~torchrl_trgppo.experiments.envs.make_gym_env`'s gymnasium env.

    The raw running return travels from ``info`` into ``("next", "raw_return")``.
    """
    from torchrl.envs import DoubleToFloat, GymWrapper, TransformedEnv
    from torchrl.envs.gym_like import default_info_dict_reader

    from torchrl_trgppo.experiments.envs import make_gym_env

    gym_env = make_gym_env(spec, seed)
    env = GymWrapper(gym_env, categorical_action_encoding=True)
    env.set_info_dict_reader(default_info_dict_reader(["raw_return"]))
    env = TransformedEnv(env, DoubleToFloat())
    env.set_seed(seed)
    env.gym_env = gym_env
    return env


class TorchRLCollector:
    """TorchRL's own collectors over :func:`make_torchrl_env` environments.

    ``workers = 0``: one in-process ``Collector`` (over a ``SerialEnv`` for several envs);
    the gymnasium envs stay reachable so their normalisation statistics are checkpointed.
    ``workers > 0``: a ``MultiSyncCollector`` with that many processes, each running
    ``num_envs`` environments; more environment throughput, but the normalisation
    statistics live in the workers and are not checkpointed. Slower per step than
    :class:`GymCollector`, but any TorchRL transform or collector option applies.
    """

    def __init__(self, spec, num_envs: int, actor, frames_per_batch: int, seed: int,
                 workers: int = 0):  # fmt: skip
        self.spec, self.num_envs, self.actor = spec, num_envs, actor
        self.frames_per_batch, self.workers = frames_per_batch, workers
        self._seed = seed
        self.frames = 0
        self._collector = None
        self.envs = []
        if workers == 0:
            self._local = [make_torchrl_env(spec, seed + 1000 * i) for i in range(num_envs)]
            self.envs = [e.gym_env for e in self._local]

    def set_seed(self, seed: int) -> None:
        self._seed = seed
        if self._collector is not None:
            self._collector.shutdown()
        self._collector = None

    def _build(self):
        from torchrl.collectors import Collector, MultiSyncCollector
        from torchrl.envs import SerialEnv
        from torchrl.weight_update import SharedMemWeightSyncScheme

        if self.workers == 0:
            envs = self._local
            env = envs[0] if len(envs) == 1 else SerialEnv(len(envs), [lambda e=e: e for e in envs])
            env.set_seed(self._seed)
            # the envs are built whole here; a feed-forward actor needs no primer
            return Collector(
                env, self.actor, frames_per_batch=self.frames_per_batch, total_frames=-1,
                auto_register_policy_transforms=False,
            )  # fmt: skip
        fns = [
            functools.partial(make_torchrl_env, self.spec, self._seed + 1000 * w)
            for w in range(self.workers)
        ]
        # workers read the shared weights in place; they collect only when the next
        # batch is asked for, after the update, so no step can see half an update
        # (TorchRL 0.16 makes atomic copies the default, which would need
        # update_policy_weights_() after every update)
        return MultiSyncCollector(
            fns, self.actor, frames_per_batch=self.frames_per_batch, total_frames=-1,
            cat_results="stack", auto_register_policy_transforms=False,
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=False)},
        )  # fmt: skip

    def __iter__(self):
        if self._collector is None:
            self._collector = self._build()
        for batch in self._collector:
            ret = batch.get(("next", "raw_return")).float()
            batch.set(("next", "episode_return"), ret.reshape(batch.shape).unsqueeze(-1))
            self.frames += batch.numel()
            yield batch

    def shutdown(self):
        if self._collector is not None:
            self._collector.shutdown()
