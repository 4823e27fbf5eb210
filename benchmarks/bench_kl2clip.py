"""Cost of the KL-to-clip bounds against the PPO update of the same batch.

Times, in one process and interleaved:

* the bounds of one collected batch: 2048 samples of a 6-D Gaussian (exact solver) plus
  2048 discrete samples, as ``KLToClip`` computes them once per batch;
* the same batch through a plain 200-step float64 bisection (the naive alternative);
* the PPO update of that batch: 10 epochs x 32 minibatches of 64, ``ClipPPOLoss`` forward
  and backward and an Adam step, TanhNormal actor and critic of two 64-unit tanh layers.

Prints the ratios, and checks that the two solvers agree (to 1e-6 relative on the log
bounds) before it times them. Run: ``python benchmarks/bench_kl2clip.py [--repeats 5]``;
``--quick`` (256 samples, one repeat, a few seconds) is what ``.ci/run`` runs.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss

from torchrl_trgppo.kl2clip import discrete_log_bounds, gaussian_family_kl, gaussian_log_bounds

OBS, ACT, BATCH, EPOCHS, MINIBATCH = 17, 6, 2048, 10, 64


def mlp(n_in, n_out):
    return nn.Sequential(
        nn.Linear(n_in, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, n_out)
    )


def make_loss():
    actor = ProbabilisticActor(
        TensorDictModule(
            nn.Sequential(mlp(OBS, 2 * ACT), NormalParamExtractor()),
            ["observation"],
            ["loc", "scale"],
        ),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    critic = ValueOperator(mlp(OBS, 1), in_keys=["observation"])
    return ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.0)


def make_batch(loss):
    obs = torch.randn(BATCH, OBS)
    td = TensorDict({"observation": obs}, [BATCH])
    with torch.no_grad():
        loss.actor_network(td)
    td["advantage"] = torch.randn(BATCH, 1)
    td["value_target"] = torch.randn(BATCH, 1)
    return td


def ppo_update(loss, optim, td):
    for _ in range(EPOCHS):
        perm = torch.randperm(BATCH)
        for idx in perm.split(MINIBATCH):
            out = loss(td[idx])
            total = out["loss_objective"] + out["loss_critic"]
            optim.zero_grad()
            total.backward()
            optim.step()


def bounds(z, log_prob, delta):
    return gaussian_log_bounds(z, delta), discrete_log_bounds(log_prob, delta)


def family_log_ratio(tau, z2):
    """The log ratio along the optimal family (``gaussian_log_bounds``' formula)."""
    t = tau.unsqueeze(-1)
    per_dim = -0.5 * torch.log((1 - t) * (1 + t * z2)) + 0.5 * z2 * t * (1 + z2) / (1 + t * z2)
    return per_dim.sum(-1)


def bisection_bounds(z, log_prob, delta, steps=200):
    """Plain float64 bisection on the same equations, for comparison; the log bounds."""
    z = z.double()
    z2 = z * z
    m = z2.amax(-1)
    gaussian = []
    # tau in (0, 1) for the upper root, (-1 / max z^2, 0) for the lower; KL grows away from 0
    for lo, hi in ((torch.zeros_like(m), torch.ones_like(m)), (-1 / m, torch.zeros_like(m))):
        inner, outer = (lo, hi) if bool((hi > 0).all()) else (hi, lo)
        for _ in range(steps):
            mid = 0.5 * (inner + outer)
            beyond = gaussian_family_kl(mid, z) > delta
            outer = torch.where(beyond, mid, outer)
            inner = torch.where(beyond, inner, mid)
        gaussian.append(family_log_ratio(0.5 * (inner + outer), z2))
    discrete = []
    p = log_prob.double().exp()
    for inner, outer in ((p, torch.zeros_like(p)), (p, torch.ones_like(p))):
        for _ in range(steps):
            q = 0.5 * (inner + outer)
            kl = p * (p / q).log() + (1 - p) * ((1 - p) / (1 - q)).log()
            beyond = kl > delta
            outer = torch.where(beyond, q, outer)
            inner = torch.where(beyond, inner, q)
        discrete.append((0.5 * (inner + outer)).log() - p.log())
    return (gaussian[1], gaussian[0]), (discrete[0], discrete[1])


def check_agreement(z, log_prob, delta) -> None:
    """The Newton bounds equal the bisection's (the timing compares like with like)."""
    newton, bisected = bounds(z, log_prob, delta), bisection_bounds(z, log_prob, delta)
    for name, ours, theirs in zip(("gaussian", "discrete"), newton, bisected):
        for a, b in zip(ours, theirs):
            torch.testing.assert_close(a.double(), b, rtol=1e-6, atol=1e-9, msg=name)


def timed(fn, *args, n=1):
    start = time.perf_counter()
    for _ in range(n):
        fn(*args)
    return (time.perf_counter() - start) / n


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, a few seconds (CI)")
    args = parser.parse_args()
    global BATCH
    if args.quick:
        BATCH, args.repeats = 256, 1
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    loss = make_loss()
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
    td = make_batch(loss)
    z = torch.randn(BATCH, ACT) * 1.5
    log_prob = torch.rand(BATCH).clamp_min(1e-6).log()
    delta = 0.02
    check_agreement(z, log_prob, delta)
    # warm-up
    bounds(z, log_prob, delta)
    ppo_update(loss, optim, td)
    t_bounds, t_bisect, t_update = [], [], []
    for _ in range(args.repeats):
        t_bounds.append(timed(bounds, z, log_prob, delta, n=2 if args.quick else 20))
        t_bisect.append(timed(bisection_bounds, z, log_prob, delta))
        t_update.append(timed(ppo_update, loss, optim, td))
    b, s, u = (statistics.median(t) for t in (t_bounds, t_bisect, t_update))
    print(f"threads: {torch.get_num_threads()}, repeats: {args.repeats} (medians)")
    print(f"PPO update of one batch (10x{BATCH // MINIBATCH} minibatches): {u * 1e3:8.1f} ms")
    print(f"TRGPPO bounds, safeguarded Newton:           {b * 1e3:8.2f} ms  ratio {b / u:.2%}")
    print(f"same bounds, 200-step float64 bisection:      {s * 1e3:8.2f} ms  ratio {s / u:.2%}")
    print(f"speed-up of the Newton solver over bisection: {s / b:.1f}x")


if __name__ == "__main__":
    main()
