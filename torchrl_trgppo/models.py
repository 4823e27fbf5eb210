"""Actor and critic networks of OpenAI Baselines' PPO, as TorchRL modules.

MuJoCo / classic control: separate two-layer tanh MLPs (64 units by default), orthogonal
initialisation (gain sqrt(2), 0.01 for the policy head, 1 for the value head), and for
continuous actions an unsquashed diagonal Gaussian with a state-independent log-std
initialised at 0. Atari: the Nature CNN trunk shared by a policy and a value head.
"""

from __future__ import annotations

import math

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

__all__ = ["build_actor_critic"]


def _ortho(layer: nn.Module, gain: float) -> nn.Module:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def _mlp(n_in: int, n_out: int, hidden: list[int], out_gain: float) -> nn.Sequential:
    layers, width = [], n_in
    for h in hidden:
        layers += [_ortho(nn.Linear(width, h), math.sqrt(2)), nn.Tanh()]
        width = h
    layers.append(_ortho(nn.Linear(width, n_out), out_gain))
    return nn.Sequential(*layers)


class NatureCNN(nn.Module):
    """Mnih et al. (2015) trunk on 4 stacked 84x84 uint8 frames."""

    def __init__(self):
        super().__init__()
        g = math.sqrt(2)
        self.net = nn.Sequential(
            _ortho(nn.Conv2d(4, 32, 8, 4), g), nn.ReLU(),
            _ortho(nn.Conv2d(32, 64, 4, 2), g), nn.ReLU(),
            _ortho(nn.Conv2d(64, 64, 3, 1), g), nn.ReLU(),
            nn.Flatten(),
            _ortho(nn.Linear(3136, 512), g), nn.ReLU(),
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # any leading batch dims (GAE passes [env, time, 4, 84, 84])
        lead = x.shape[:-3]
        out = self.net(x.reshape(-1, *x.shape[-3:]).float() / 255.0)
        return out.reshape(*lead, out.shape[-1])


def build_actor_critic(
    obs_shape: tuple[int, ...],
    action_space,
    hidden: list[int] = (64, 64),
    atari: bool = False,
    log_std_init: float = 0.0,
):
    """The policy (a ``ProbabilisticActor``) and the value network (a ``ValueOperator``).

    Args:
        obs_shape: the observation's shape.
        action_space: the gymnasium action space (``Box`` or ``Discrete``).
        hidden: hidden widths of the MLPs.
        atari: use the shared Nature CNN trunk.
        log_std_init: the Gaussian policy's initial log-std (the paper's code: 0, and
            -1.34 on HalfCheetah for every algorithm).

    Returns:
        ``(actor, critic)``. The actor reads ``"observation"`` and writes ``"loc"`` and
        ``"scale"`` (continuous) or ``"logits"`` (discrete), the action and its
        log-probability at ``"action_log_prob"``; the critic writes ``"state_value"``.
    """
    discrete = not hasattr(action_space, "low")
    n_out = int(action_space.n) if discrete else int(action_space.shape[-1])
    if atari:
        trunk = NatureCNN()
        policy_net = nn.Sequential(trunk, _ortho(nn.Linear(512, n_out), 0.01))
        value_net = nn.Sequential(trunk, _ortho(nn.Linear(512, 1), 1.0))
    else:
        n_in = int(torch.Size(obs_shape).numel())
        policy_net = _mlp(n_in, n_out, list(hidden), 0.01)
        value_net = _mlp(n_in, 1, list(hidden), 1.0)
    if discrete:
        module = TensorDictModule(policy_net, ["observation"], ["logits"])
        actor = ProbabilisticActor(
            module,
            ["logits"],
            distribution_class=torch.distributions.Categorical,
            return_log_prob=True,
        )
    else:
        module = TensorDictModule(
            nn.Sequential(
                policy_net,
                AddStateIndependentNormalScale(
                    n_out, scale_lb=1e-6, init_value=float(log_std_init)
                ),
            ),
            ["observation"],
            ["loc", "scale"],
        )
        actor = ProbabilisticActor(
            module,
            ["loc", "scale"],
            distribution_class=IndependentNormal,
            return_log_prob=True,
        )
    critic = ValueOperator(value_net, in_keys=["observation"])
    return actor, critic
