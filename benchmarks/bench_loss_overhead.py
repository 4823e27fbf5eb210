"""TRGClipPPOLoss against ClipPPOLoss, minibatch by minibatch, as TorchRL's scripts call it.

The actor is the one TorchRL's ``sota-implementations/ppo/ppo_mujoco.py`` builds for
HalfCheetah (17 observations, 6 actions, 64-64 tanh MLP, ``AddStateIndependentNormalScale``,
``TanhNormal``); each timed call is forward + backward of one 64-sample minibatch of a
2048-sample batch, one thread. Printed, each as a ratio to ``ClipPPOLoss`` measured in
the same run (interleaved rounds; the fastest round of each, as noise on a shared VM only
adds time, and the median):

* TRGClipPPOLoss computing the bounds itself (the two-line swap, no ``KLToClip``);
* TRGClipPPOLoss reading the bounds ``KLToClip`` wrote once per batch (its one call per
  batch is amortised over the batch's 32 minibatches x 10 epochs and included);
* both again under ``torch.compile(fullgraph=True)`` (``validate=False``), against a
  compiled ``ClipPPOLoss``.

    python benchmarks/bench_loss_overhead.py [--rounds 7] [--no-compile]
    python benchmarks/bench_loss_overhead.py --actor composite --no-compile

``--actor composite``: the same network with two heads, a 6-D ``IndependentNormal`` and a
``Categorical`` of 4 actions, in one ``CompositeDistribution`` (the joint range of
``kl2clip.composite_log_bounds``), against ``ClipPPOLoss`` on the same actor.

``--count-ops``: also the number of torch ops one forward dispatches (a
``TorchDispatchMode`` over one minibatch), for each loss: at 64 samples each op costs
its dispatch, a few microseconds, whatever it computes.

``--quick`` (what ``.ci/run`` runs): two rounds of 10 calls, eager only; it checks that
the script runs, its ratios mean little.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale, CompositeDistribution, TensorDictModule
from torch import distributions as D
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss

from torchrl_trgppo import KLToClip, TRGClipPPOLoss
from torchrl_trgppo.experiments.step import inductor_cache_per_capability

OBS, ACT, BATCH, MB = 17, 6, 2048, 64
UPDATES_PER_BATCH = 10 * BATCH // MB


HEADS = [("move", "action"), ("tool", "action")]
HEAD_LOG_PROBS = [("move", "action_log_prob"), ("tool", "action_log_prob")]


class _TwoHeads(nn.Module):
    def __init__(self):
        super().__init__()
        self.body = nn.Sequential(
            nn.Linear(OBS, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, ACT + 4)
        )
        self.scale = AddStateIndependentNormalScale(ACT, scale_lb=1e-8)

    def forward(self, obs):
        out = self.body(obs)
        loc, scale = self.scale(out[..., :ACT])
        return loc, scale, out[..., ACT:]


def make_composite_actor():
    net = TensorDictModule(
        _TwoHeads(),
        ["observation"],
        [("params", "move", "loc"), ("params", "move", "scale"), ("params", "tool", "logits")],
    )
    return ProbabilisticActor(
        net,
        in_keys=["params"],
        out_keys=HEADS,
        distribution_class=CompositeDistribution,
        distribution_kwargs={
            "distribution_map": {"move": IndependentNormal, "tool": D.Categorical},
            "name_map": {"move": HEADS[0], "tool": HEADS[1]},
        },
        return_log_prob=True,
    )


def make_actor_critic(kind: str = "tanh_normal"):
    torch.manual_seed(0)
    net = nn.Sequential(
        nn.Linear(OBS, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, ACT),
        AddStateIndependentNormalScale(ACT, scale_lb=1e-8),
    )  # fmt: skip
    actor = ProbabilisticActor(
        TensorDictModule(net, ["observation"], ["loc", "scale"]),
        ["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -torch.ones(ACT), "high": torch.ones(ACT), "tanh_loc": False},
        return_log_prob=True,
    )
    if kind == "composite":
        actor = make_composite_actor()
    critic = ValueOperator(
        nn.Sequential(nn.Linear(OBS, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(),
                      nn.Linear(64, 1)),
        in_keys=["observation"],
    )  # fmt: skip
    return actor, critic


def make_batch(actor):
    torch.manual_seed(1)
    td = TensorDict(observation=torch.randn(BATCH, OBS), batch_size=[BATCH])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        actor(td)
    td["advantage"] = torch.randn(BATCH, 1)
    td["value_target"] = torch.randn(BATCH, 1)
    return td


class OpCounter(TorchDispatchMode):
    """Counts the ops torch dispatches inside it (forward only: no backward runs)."""

    def __init__(self):
        super().__init__()
        self.ops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops += 1
        return func(*args, **(kwargs or {}))


def count_ops(loss, minibatch) -> int:
    loss(minibatch)  # warm caches (the constants, the keys) outside the count
    with OpCounter() as counter:
        loss(minibatch)
    return counter.ops


def time_calls(fn, minibatches, calls: int) -> float:
    start = time.perf_counter()
    for i in range(calls):
        out = fn(minibatches[i % len(minibatches)])
        (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
    return (time.perf_counter() - start) / calls


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="TRGClipPPOLoss vs ClipPPOLoss per minibatch")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--calls", type=int, default=320, help="minibatches per round")
    parser.add_argument("--no-compile", action="store_true")
    parser.add_argument("--statistic", choices=("min", "median"), default="min", help="over rounds")
    parser.add_argument("--quick", action="store_true", help="2 rounds of 10 calls, eager (CI)")
    parser.add_argument("--actor", choices=("tanh_normal", "composite"), default="tanh_normal")
    parser.add_argument("--count-ops", action="store_true", help="ops per forward, each loss")
    args = parser.parse_args(argv)
    if args.quick:
        args.rounds, args.calls, args.no_compile = 2, 10, True
    torch.set_num_threads(1)
    actor, critic = make_actor_critic(args.actor)
    batch = make_batch(actor)
    common = {"entropy_coeff": 0.0, "critic_coeff": 1.0, "loss_critic_type": "l2"}

    def keyed(loss):
        if args.actor == "composite":
            loss.set_keys(action=HEADS, sample_log_prob=HEAD_LOG_PROBS)
        return loss

    ppo = keyed(ClipPPOLoss(actor, critic, clip_epsilon=0.2, **common))
    trg = keyed(TRGClipPPOLoss(actor, critic, clip_epsilon=0.2, **common))
    trg_stats = keyed(
        TRGClipPPOLoss(actor, critic, clip_epsilon=0.2, log_statistics=True, **common)
    )
    kl_to_clip = KLToClip(actor, clip_epsilon=0.2)
    with_bounds = kl_to_clip(batch.clone())
    keys = [*trg.in_keys, "advantage", "value_target"]
    plain = [batch[i : i + MB].select(*keys, strict=False) for i in range(0, BATCH, MB)]
    bounded = [
        with_bounds[i : i + MB].select(*keys, *kl_to_clip.out_keys, strict=False)
        for i in range(0, BATCH, MB)
    ]

    def kl_to_clip_per_minibatch() -> float:
        start = time.perf_counter()
        for _ in range(5):
            with torch.no_grad():
                kl_to_clip(batch.clone(False))
        return (time.perf_counter() - start) / 5 / UPDATES_PER_BATCH

    cases = {
        "ClipPPOLoss": (ppo, plain),
        "TRGClipPPOLoss": (trg, plain),
        "TRGClipPPOLoss + KLToClip": (trg, bounded),
        "TRGClipPPOLoss, statistics": (trg_stats, plain),
        "TRGClipPPOLoss + KLToClip, statistics": (trg_stats, bounded),
    }
    if not args.no_compile:
        inductor_cache_per_capability()  # the app's cache folder for this CPU capability
        ppo_c = keyed(ClipPPOLoss(actor, critic, clip_epsilon=0.2, **common))
        trg_c = keyed(TRGClipPPOLoss(actor, critic, clip_epsilon=0.2, validate=False, **common))
        cases["ClipPPOLoss, compiled"] = (torch.compile(ppo_c, fullgraph=True), plain)
        cases["TRGClipPPOLoss, compiled"] = (torch.compile(trg_c, fullgraph=True), plain)
        cases["TRGClipPPOLoss + KLToClip, compiled"] = (
            torch.compile(trg_c, fullgraph=True),
            bounded,
        )
    if args.count_ops or args.quick:
        for name in ("ClipPPOLoss", "TRGClipPPOLoss", "TRGClipPPOLoss + KLToClip"):
            fn, mbs = cases[name]
            print(f"{name}: {count_ops(fn, mbs[0])} ops per forward")
    for fn, mbs in cases.values():  # warm-up (and compilation)
        time_calls(fn, mbs, 20)
    times = {name: [] for name in cases}
    kl_cost = []
    for _ in range(args.rounds):
        for name, (fn, mbs) in cases.items():
            times[name].append(time_calls(fn, mbs, args.calls))
        kl_cost.append(kl_to_clip_per_minibatch())
    pick = min if args.statistic == "min" else statistics.median
    med = {name: pick(t) for name, t in times.items()}
    kl = pick(kl_cost)
    print(
        f"{args.actor} actor, one thread, {MB}-sample minibatches, forward + backward, "
        f"{args.statistic} of {args.rounds} rounds"
    )
    print(f"KLToClip, one call per {BATCH}-sample batch: {kl * UPDATES_PER_BATCH * 1e3:.2f} ms")
    goals = ("<= 1.25 (target 1.10)", "<= 1.05")
    if args.actor == "composite":
        goals = ("<= 1.5", "<= 1.10")
    rows = [
        ("ClipPPOLoss", "ClipPPOLoss", 0.0, "1.00"),
        ("TRGClipPPOLoss (no KLToClip)", "TRGClipPPOLoss", 0.0, goals[0]),
        ("TRGClipPPOLoss + KLToClip", "TRGClipPPOLoss + KLToClip", kl, goals[1]),
        ("TRGClipPPOLoss, log_statistics=True", "TRGClipPPOLoss, statistics", 0.0, ""),
        ("TRGClipPPOLoss + KLToClip, log_statistics=True",
         "TRGClipPPOLoss + KLToClip, statistics", kl, ""),
    ]  # fmt: skip
    if not args.no_compile:
        rows += [
            ("compiled TRGClipPPOLoss", "TRGClipPPOLoss, compiled", 0.0, "<= 1.10"),
            ("compiled TRGClipPPOLoss + KLToClip", "TRGClipPPOLoss + KLToClip, compiled", kl,
             ""),
        ]  # fmt: skip
    print("| loss | ms per minibatch | ratio to ClipPPOLoss (same mode) | goal |")
    print("|---|---|---|---|")
    for label, name, extra, goal in rows:
        base = med["ClipPPOLoss, compiled" if "compiled" in name else "ClipPPOLoss"]
        t = med[name] + extra
        print(f"| {label} | {t * 1e3:.3f} | {t / base:.3f} | {goal} |")
    if not args.no_compile:
        print(f"| compiled ClipPPOLoss | {med['ClipPPOLoss, compiled'] * 1e3:.3f} | 1.000 | |")


if __name__ == "__main__":
    main()
