"""TRGPPO in your own TorchRL pipeline: collector, GAE, KLToClip, replay buffer, loss, Adam.

The loop is TorchRL's PPO recipe with two changes: ``KLToClip`` runs once per collected
batch, right after GAE, and ``TRGClipPPOLoss`` replaces ``ClipPPOLoss``.

    python examples/custom_pipeline.py --env CartPole-v1 --frames 50000
    python examples/custom_pipeline.py --env InvertedPendulum-v5 --frames 50000
    python examples/custom_pipeline.py --env InvertedPendulum-v5 --policy beta

``--policy beta`` trains a Beta policy rescaled to the action box instead of the
TanhNormal (Chou, Maturana and Scherer, ICML 2017): TRGPPO's range for it comes from the
segment theorem (docs/math.rst), the line is the same.
"""

from __future__ import annotations

import argparse

import torch
from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule
from torch import distributions as D
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs import DoubleToFloat, GymEnv, RewardSum, StepCounter, TransformedEnv
from torchrl.modules import OneHotCategorical, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives.value import GAE

from torchrl_trgppo import KLToClip, TRGClipPPOLoss


def make_env(name: str, seed: int):
    env = TransformedEnv(GymEnv(name), DoubleToFloat())
    env.append_transform(StepCounter())
    env.append_transform(RewardSum())
    env.set_seed(seed)
    return env


def mlp(n_in: int, n_out: int) -> nn.Module:
    return nn.Sequential(
        nn.Linear(n_in, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, n_out)
    )


class ScaledBeta(D.TransformedDistribution):
    """Independent Beta coordinates rescaled to the action box ``[low, high]``."""

    def __init__(self, concentration1, concentration0, low, high):
        base = D.Independent(D.Beta(concentration1, concentration0), 1)
        super().__init__(base, [D.AffineTransform(low, high - low, event_dim=1)])

    @property
    def deterministic_sample(self):
        return self.transforms[0](self.base_dist.mean)


class BetaParams(nn.Module):
    """``(concentration1, concentration0)``, both above 1: unimodal Betas."""

    def forward(self, x):
        c1, c0 = (nn.functional.softplus(x) + 1.0).chunk(2, -1)
        return c1, c0


def make_actor_critic(env, policy: str = "tanh_normal"):
    obs_dim = env.observation_spec["observation"].shape[-1]
    action_spec = env.action_spec
    if action_spec.domain == "discrete":
        # GymEnv gives discrete actions as one-hot vectors
        net = TensorDictModule(mlp(obs_dim, action_spec.shape[-1]), ["observation"], ["logits"])
        actor = ProbabilisticActor(
            net,
            ["logits"],
            spec=action_spec,
            distribution_class=OneHotCategorical,
            return_log_prob=True,
        )
    elif policy == "beta":
        act_dim = action_spec.shape[-1]
        keys = ["concentration1", "concentration0"]
        net = TensorDictModule(
            nn.Sequential(mlp(obs_dim, 2 * act_dim), BetaParams()), ["observation"], keys
        )
        actor = ProbabilisticActor(
            net,
            keys,
            spec=action_spec,
            distribution_class=ScaledBeta,
            distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
            default_interaction_type=InteractionType.RANDOM,
            return_log_prob=True,
        )
    else:
        act_dim = action_spec.shape[-1]
        net = TensorDictModule(
            nn.Sequential(mlp(obs_dim, 2 * act_dim), NormalParamExtractor()),
            ["observation"],
            ["loc", "scale"],
        )
        actor = ProbabilisticActor(
            net,
            ["loc", "scale"],
            spec=action_spec,
            distribution_class=TanhNormal,
            distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
            return_log_prob=True,
        )
    critic = ValueOperator(mlp(obs_dim, 1), in_keys=["observation"])
    return actor, critic


def train(
    env_name="CartPole-v1",
    frames=50_000,
    frames_per_batch=1024,
    epochs=10,
    minibatch=64,
    lr=3e-4,
    seed=0,
    delta="auto",
    log_every=5,
    policy="tanh_normal",
):
    """Train TRGPPO; returns the mean return of the episodes in the last 20% of batches."""
    torch.manual_seed(seed)
    env = make_env(env_name, seed)
    actor, critic = make_actor_critic(env, policy)
    # a feed-forward actor needs no InitTracker or primer (TorchRL 0.15 warns for any
    # policy unless told whether to add them)
    collector = Collector(
        env, actor, frames_per_batch=frames_per_batch, total_frames=frames,
        auto_register_policy_transforms=False,
    )  # fmt: skip
    advantage = GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=True)
    kl_to_clip = KLToClip(actor, delta=delta, clip_epsilon=0.2)
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=minibatch,
    )
    loss_fn = TRGClipPPOLoss(
        actor, critic, delta=delta, clip_epsilon=0.2, entropy_coeff=0.0, loss_critic_type="l2",
        log_statistics=True,  # the clipping-range and KL statistics printed below
    )  # fmt: skip
    optim = torch.optim.Adam(loss_fn.parameters(), lr=lr)

    returns, n_batches = [], frames // frames_per_batch
    for i, batch in enumerate(collector):
        with torch.no_grad():
            advantage(batch)
            kl_to_clip(batch)  # per-sample clipping ranges, once per batch
        buffer.extend(batch.reshape(-1))
        for _ in range(epochs):
            for _ in range(frames_per_batch // minibatch):
                out = loss_fn(buffer.sample())
                total = out["loss_objective"] + out["loss_critic"]
                optim.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss_fn.parameters(), 0.5)
                optim.step()

        done = batch["next", "done"].squeeze(-1)
        finished = batch["next", "episode_reward"][done]
        if i >= int(0.8 * n_batches):
            returns.extend(finished.flatten().tolist())
        if i % log_every == 0 or i == n_batches - 1:
            recent = finished.mean().item() if finished.numel() else float("nan")
            print(
                f"batch {i + 1:4d}/{n_batches}  frames {(i + 1) * frames_per_batch:7d}  "
                f"return {recent:8.1f}  clip range [l mean {out['clip_lower_mean']:.3f}, "
                f"u mean {out['clip_upper_mean']:.3f}, u max {out['clip_upper_max']:.3f}]  "
                f"kl max {out['kl_max']:.4f}  clip frac {out['clip_fraction']:.3f}"
            )
    collector.shutdown()
    return sum(returns) / max(len(returns), 1)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--frames", type=int, default=50_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--delta", default="auto")
    parser.add_argument("--policy", default="tanh_normal", choices=["tanh_normal", "beta"])
    args = parser.parse_args()
    delta = args.delta if args.delta == "auto" else float(args.delta)
    final = train(args.env, args.frames, seed=args.seed, delta=delta, policy=args.policy)
    print(f"mean return over the last 20% of training: {final:.1f}")


if __name__ == "__main__":
    main()
