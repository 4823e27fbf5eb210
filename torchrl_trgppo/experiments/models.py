"""Actor and critic networks of OpenAI Baselines' PPO, as TorchRL modules.

MuJoCo / classic control: separate two-layer tanh MLPs (64 units by default), orthogonal
initialisation (gain sqrt(2), 0.01 for the policy head, 1 for the value head), and for
continuous actions an unsquashed diagonal Gaussian with a state-independent log-std
initialised at 0. Atari: the Nature CNN trunk shared by a policy and a value head.

:func:`build_seed_actor_critic` stacks ``N`` such networks, each initialised exactly as a
run of its own seed would be, into one actor and one critic whose parameters carry a
leading seed dimension: every forward is one batched matrix product per layer
(``torch.baddbmm``) for all seeds, and each seed's outputs depend on its own weights only.
"""

from __future__ import annotations

import math

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

__all__ = [
    "SeedMLP",
    "SeedNormalScale",
    "build_actor_critic",
    "build_seed_actor_critic",
    "inference_function",
]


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


class SeedMLP(nn.Module):
    """``N`` MLPs with the same layout, one per seed, evaluated as one batched product.

    Input ``[N, *batch, in]``, output ``[N, *batch, out]``: row ``k`` goes through network
    ``k`` only. ``torch.func.vmap`` over ``functional_call`` and
    ``tensordict.nn.EnsembleModule`` do the same; at 64 units and one thread a
    ``baddbmm`` per layer measured fastest (issue 12) and stays traceable by
    ``torch.jit.trace`` and ``torch.compile``.

    Args:
        nets: one ``nn.Sequential`` of ``Linear`` and activation layers per seed, all of
            the same layout; their current weights are copied (stacked).
    """

    def __init__(self, nets: list[nn.Sequential]):
        super().__init__()
        layouts = {tuple(type(m).__name__ for m in net) for net in nets}
        if len(layouts) != 1:
            raise ValueError(f"SeedMLP needs networks of one layout, got {sorted(layouts)}.")
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.acts: list[str] = []
        for layers in zip(*nets):
            if isinstance(layers[0], nn.Linear):
                self.weights.append(
                    nn.Parameter(torch.stack([m.weight.detach().t() for m in layers]))
                )
                self.biases.append(
                    nn.Parameter(torch.stack([m.bias.detach()[None] for m in layers]))
                )
                self.acts.append("linear")
            elif isinstance(layers[0], (nn.Tanh, nn.ReLU)):
                self.acts.append(type(layers[0]).__name__.lower())
            else:
                raise TypeError(f"SeedMLP supports Linear, Tanh and ReLU layers, got {layers[0]}.")
        self.num_seeds = len(nets)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        x = x.reshape(self.num_seeds, -1, x.shape[-1])
        i = 0
        for act in self.acts:
            if act == "linear":
                x = torch.baddbmm(self.biases[i], x, self.weights[i])
                i += 1
            elif act == "tanh":
                x = torch.tanh(x)
            else:
                x = torch.relu(x)
        return x.reshape(*lead, x.shape[-1])


class SeedNormalScale(nn.Module):
    """Per-seed state-independent Gaussian scale: ``AddStateIndependentNormalScale`` with a
    leading seed dimension (``exp`` mapping, clamped below at ``scale_lb``).

    Args:
        log_scale: ``[N, d]`` initial log-scales.
        scale_lb: the lower bound of the scale.
    """

    def __init__(self, log_scale: torch.Tensor, scale_lb: float = 1e-6):
        super().__init__()
        self.log_scale = nn.Parameter(log_scale.detach().clone())
        self.scale_lb = scale_lb

    def forward(self, loc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n, d = self.log_scale.shape
        if loc.ndim < 2:
            # one unbatched step (TorchRL's collectors over one environment) of one run:
            # SeedMLP kept the step's own shape
            if n != 1:
                raise ValueError(
                    f"an unbatched action of shape {tuple(loc.shape)} for {n} seeds: a "
                    f"seed-stacked actor needs the seed dimension in its input."
                )
            return loc, self.log_scale.reshape(d).expand_as(loc).exp().clamp_min(self.scale_lb)
        log_scale = self.log_scale.reshape(n, *([1] * (loc.ndim - 2)), d)
        return loc, log_scale.expand_as(loc).exp().clamp_min(self.scale_lb)


def build_seed_actor_critic(
    seeds: list[int],
    obs_shape: tuple[int, ...],
    action_space,
    hidden: list[int] = (64, 64),
    log_std_init: float = 0.0,
):
    """One actor and one critic for ``len(seeds)`` independent runs (MLP policies).

    Network ``k`` is initialised exactly as :func:`build_actor_critic` initialises it
    after ``torch.manual_seed(seeds[k])``, so seed ``k`` of a batch starts where a run of
    that seed alone starts.

    Returns:
        ``(actor, critic, generators)``: the actor reads ``"observation"`` of batch shape
        ``[N, ...]`` and writes the distribution parameters (``loc``/``scale`` or
        ``logits``) and samples as :func:`build_actor_critic`'s does; ``generators[k]`` is
        a ``torch.Generator`` in the state the global generator of a solo run of
        ``seeds[k]`` is in after building its networks (it draws that run's action noise
        and minibatches).
    """
    actors, critics, generators = [], [], []
    for seed in seeds:
        torch.manual_seed(int(seed))
        actor, critic = build_actor_critic(obs_shape, action_space, hidden, False, log_std_init)
        g = torch.Generator()
        g.set_state(torch.get_rng_state())
        actors.append(actor)
        critics.append(critic)
        generators.append(g)
    discrete = not hasattr(action_space, "low")
    policy = SeedMLP(
        [a.module[0].module[0] if not discrete else a.module[0].module for a in actors]
    )
    if discrete:
        module = TensorDictModule(policy, ["observation"], ["logits"])
        dist = dict(distribution_class=torch.distributions.Categorical)
    else:
        scales = torch.stack([a.module[0].module[1].state_independent_scale for a in actors])
        module = TensorDictModule(
            nn.Sequential(policy, SeedNormalScale(scales, scale_lb=1e-6)),
            ["observation"],
            ["loc", "scale"],
        )
        dist = dict(distribution_class=IndependentNormal)
    actor = ProbabilisticActor(module, list(module.out_keys), return_log_prob=True, **dist)
    critic = ValueOperator(SeedMLP([c.module for c in critics]), in_keys=["observation"])
    return actor, critic, generators


def inference_function(module: nn.Module):
    """A function of the observation that computes what ``module`` computes, with the same
    operations (so the same values), for the collector's and the evaluator's step at one
    sample; ``None`` for a module it does not know.

    Known: a :class:`SeedMLP` and ``nn.Sequential(SeedMLP, SeedNormalScale)``. Why: at one
    sample every PyTorch call costs about 3 us, and ``nn.Module`` dispatch,
    ``ParameterList`` indexing and the state-independent scale (the same for every step
    between two updates) cost more than the arithmetic; ``torch.jit.trace`` removes the
    first two only. The function reads the weights through detached views of the
    parameters (in-place updates are seen) and computes the scale when it is made, so
    make it again after every update (it costs a few microseconds).
    """
    if isinstance(module, SeedMLP):
        return _seed_mlp_function(module)
    if (
        isinstance(module, nn.Sequential)
        and len(module) == 2
        and isinstance(module[0], SeedMLP)
        and isinstance(module[1], SeedNormalScale)
    ):
        mlp = _seed_mlp_function(module[0])
        head = module[1]
        n, d = head.log_scale.shape
        # exp then expand equals expand then exp elementwise: the forward's values
        scale = head.log_scale.detach().exp().clamp_min(head.scale_lb)

        def policy(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            loc = mlp(x)
            return loc, scale.reshape(n, *([1] * (loc.ndim - 2)), d).expand_as(loc)

        return policy
    return None


def _seed_mlp_function(mlp: SeedMLP):
    weights = [w.detach() for w in mlp.weights]
    biases = [b.detach() for b in mlp.biases]
    layers = []
    i = 0
    for act in mlp.acts:
        if act == "linear":
            layers.append((weights[i], biases[i]))
            i += 1
        else:
            layers.append(torch.tanh if act == "tanh" else torch.relu)
    n = mlp.num_seeds

    def forward(x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        x = x.reshape(n, -1, x.shape[-1])
        for layer in layers:
            x = torch.baddbmm(layer[1], x, layer[0]) if isinstance(layer, tuple) else layer(x)
        return x.reshape(*lead, x.shape[-1])

    return forward
