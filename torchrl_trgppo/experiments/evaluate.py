"""Deterministic evaluation episodes, as the paper's code runs one after every update.

The authors' ``ppo2.py`` (lines 581-589 and 684-735) plays one episode with the policy's
mode after each update, on an environment of its own that normalises observations with
the training run's statistics; Table 1 was most likely computed from these returns
(``../shared/design/reference-code.md``). :class:`Evaluator` does the same for the app's
actors (``protocol=paper``), or plays several episodes side by side less often
(``protocol=modern``: 5 after every 10th update, as Stable-Baselines3's ``EvalCallback``);
the returns are the task's raw (unnormalised) ones.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchrl_trgppo.experiments.collector import split_actor, traced
from torchrl_trgppo.experiments.envs import (
    EnvSpec,
    below_normalization,
    frozen_normalization_view,
    make_gym_env,
)
from torchrl_trgppo.experiments.models import inference_function
from torchrl_trgppo.experiments.stacked_mujoco import stacked_mujoco

__all__ = ["Evaluator"]


class Evaluator:
    """Plays ``episodes`` episodes with the policy's mode, one environment per seed and
    episode.

    Every seed's episodes step side by side (``seeds x episodes`` environments), so one
    forward of an actor with a leading seed dimension serves them all; each keeps its own
    episode until it ends. An episode is reset with the seed it would have had played
    after the one before it on one environment, so batching changes no return (up to the
    float rounding of a larger batched product). From two environments on, the
    normalisation runs on the stacked observations, and the MuJoCo tasks
    :class:`~torchrl_trgppo.experiments.stacked_mujoco.StackedMujoco` takes step there too
    (attribute ``physics``; ``None``: gymnasium's own step), with the same values.

    Args:
        spec: the task.
        actor: the training run's ``ProbabilisticActor`` (its network reads
            ``"observation"`` of shape ``[N, ...]`` and returns ``loc``/``scale`` or
            ``logits``).
        train_envs: one training environment per seed whose observation statistics that
            seed's evaluation reads (never updates).
        seeds: episode ``k`` of evaluation ``i`` of seed ``j`` is reset with
            ``seeds[j] + 1000 i + k``, so the evaluations do not depend on how often the
            run was resumed.
        episodes: episodes per evaluation.
    """

    def __init__(self, spec: EnvSpec, actor, train_envs: list, seeds: list[int], episodes: int = 1):
        if len(train_envs) != len(seeds):
            raise ValueError(f"one seed per training env: {len(train_envs)} and {len(seeds)}.")
        # seed-major: environment j * episodes + k plays seed j's episode k
        self.envs = [make_gym_env(spec, seed) for seed in seeds for _ in range(episodes)]
        for j, env in enumerate(self.envs):
            frozen_normalization_view(env, train_envs[j // episodes])
        self.net, _ = split_actor(actor)
        self.module = None
        self.seeds = list(seeds)
        self.episodes = episodes
        self.discrete = not hasattr(self.envs[0].action_space, "low")
        # the normalisation and the action clip on the stacked arrays, the environments
        # stepped below them (from two environments on)
        self.stacked, self.inner, self.action_bounds = below_normalization(self.envs, frozen=True)
        # and there, the supported MuJoCo tasks' step on the stacked arrays too
        self.physics = None if self.stacked is None else stacked_mujoco(self.inner)

    @torch.no_grad()
    def __call__(self, index: int) -> list[float]:
        """Each seed's mean raw return over the episodes of evaluation ``index``."""
        n, k = len(self.seeds), self.episodes
        # the network's leading dims: [seed, episode] for stacked seeds, [episode] for one
        # seed (an unstacked network, Atari's CNN, reads a plain batch)
        lead = (n, k) if n > 1 else (k,)
        envs, stacked = self.inner, self.stacked
        if stacked is not None:
            stacked.load()
        raw = [env.reset(seed=self.seeds[j // k] + 1000 * index + j % k)[0]
               for j, env in enumerate(envs)]  # fmt: skip
        raw = np.stack(raw)
        returns = [math.nan] * len(envs)
        running = np.ones(len(envs), bool)
        physics = self.physics
        if physics is not None:
            physics.load()  # the counters the resets zeroed
        # the weights of this moment (the known networks), else one trace kept
        module = inference_function(self.net.module)
        while running.any():
            obs_t = torch.from_numpy(raw if stacked is None else stacked(raw))
            obs_t = obs_t.float() if obs_t.is_floating_point() else obs_t
            obs_t = obs_t.reshape(*lead, *obs_t.shape[1:])
            if module is None:  # traced once, for the stacked observations
                if self.module is None:
                    self.module = traced(self.net.module, obs_t)
                module = self.module
            out = module(obs_t)
            head = out[0] if isinstance(out, tuple) else out
            # the mode: loc of the Gaussian, the most likely action of a categorical
            mode = head.argmax(-1) if self.discrete else head
            actions = mode.reshape(n * k, *mode.shape[len(lead) :]).numpy()
            if self.action_bounds is not None:
                actions = np.clip(actions, *self.action_bounds)  # ClipAction's, at once
            if physics is not None:  # gymnasium's step, on the stacked arrays
                obs, _, terminated, truncated, ret = physics.step(actions, running)
                raw[running] = obs[running]
                ended = np.flatnonzero(running & (terminated | truncated))
                ended = {j: float(ret[j]) for j in ended}
            else:
                ended = {}
                for j in np.flatnonzero(running):
                    raw[j], _, terminated, truncated, info = envs[j].step(actions[j])
                    if terminated or truncated:
                        ended[j] = float(info.get("raw_return", math.nan))
            for j, episode_return in ended.items():
                running[j] = False
                returns[j] = episode_return
        if physics is not None:
            physics.store()
        return [float(np.mean(returns[j * k : (j + 1) * k])) for j in range(n)]

    def close(self) -> None:
        for env in self.envs:
            env.close()
