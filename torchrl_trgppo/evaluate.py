"""Deterministic evaluation episodes, as the paper's code runs one after every update.

The authors' ``ppo2.py`` (lines 581-589 and 684-735) plays one episode with the policy's
mode after each update, on an environment of its own that normalises observations with
the training run's statistics; Table 1 was most likely computed from these returns
(``../shared/design/reference-code.md``). :class:`Evaluator` does the same for the app's
actors; the returns are the task's raw (unnormalised) ones.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchrl_trgppo.collector import _split_actor
from torchrl_trgppo.envs import EnvSpec, frozen_normalization_view, make_gym_env

__all__ = ["Evaluator"]


class Evaluator:
    """Plays ``episodes`` episodes with the policy's mode on its own environment.

    Args:
        spec: the task.
        actor: the training run's ``ProbabilisticActor`` (its network reads
            ``"observation"`` and returns ``loc``/``scale`` or ``logits``).
        train_env: a training environment whose observation statistics the evaluation
            reads (never updates).
        seed: episode ``k`` of evaluation ``i`` is reset with ``seed + 1000 i + k``, so the
            evaluations do not depend on how often the run was resumed.
        episodes: episodes per evaluation.
    """

    def __init__(self, spec: EnvSpec, actor, train_env, seed: int, episodes: int = 1):
        self.env = make_gym_env(spec, seed)
        frozen_normalization_view(self.env, train_env)
        self.net, _ = _split_actor(actor)
        self.seed = seed
        self.episodes = episodes
        self.discrete = not hasattr(self.env.action_space, "low")

    @torch.no_grad()
    def __call__(self, index: int) -> float:
        """The mean raw return of the evaluation episodes of evaluation ``index``."""
        module = self.net.module
        returns = []
        for k in range(self.episodes):
            obs, _ = self.env.reset(seed=self.seed + 1000 * index + k)
            done, info = False, {}
            while not done:
                obs_t = torch.from_numpy(np.asarray(obs))
                obs_t = obs_t.float() if obs_t.is_floating_point() else obs_t
                out = module(obs_t[None])
                head = out[0] if isinstance(out, tuple) else out
                # the mode: loc of the Gaussian, the most likely action of a categorical
                action = head.argmax(-1) if self.discrete else head
                obs, _, terminated, truncated, info = self.env.step(action[0].numpy())
                done = terminated or truncated
            returns.append(float(info.get("raw_return", math.nan)))
        return float(np.mean(returns))

    def close(self) -> None:
        self.env.close()
