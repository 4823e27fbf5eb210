"""Cost of TRGPPO's range for every policy family, per sample, against the Gaussian's.

Times, in one process and interleaved, the bounds of one collected batch as ``KLToClip``
computes them (``trgppo_log_bounds`` on the stored old policy, float32 data, the
validation on, delta fixed at 0.05 and ``"auto"``) for six-coordinate policies:
TanhNormal (the exact Gaussian solver, the baseline), Categorical of 6 actions,
multi-binary ``Independent(Bernoulli)``, ``Independent(Beta)``, ``Independent(Gamma)``,
a Dirichlet of 6 and TorchRL's ``TruncatedNormal`` on ``[-1, 1]``; then prints each one's
microseconds per sample and its ratio to the TanhNormal's, median of the rounds.

Run: ``python benchmarks/bench_families.py [--batch 2048] [--repeats 3]``; ``--quick``
(128 samples, one round) is what ``.ci/run`` runs.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch import distributions as D
from torchrl.modules import TanhNormal, TruncatedNormal

from torchrl_trgppo.bounds import trgppo_log_bounds

DIM = 6


def policies(n: int, g: torch.Generator):
    """``name -> (dist, action)`` of a batch of ``n`` samples."""

    def pos(*shape):
        return torch.exp(torch.randn(*shape, generator=g) * 0.7)

    loc, scale = torch.randn(n, DIM, generator=g), pos(n, DIM) * 0.5
    out = {
        "TanhNormal": TanhNormal(loc, scale),
        "Categorical": D.Categorical(logits=torch.randn(n, DIM, generator=g)),
        "Independent(Bernoulli)": D.Independent(
            D.Bernoulli(logits=torch.randn(n, DIM, generator=g)), 1
        ),
        "Independent(Beta)": D.Independent(D.Beta(pos(n, DIM), pos(n, DIM)), 1),
        "Independent(Gamma)": D.Independent(D.Gamma(pos(n, DIM), pos(n, DIM)), 1),
        "Dirichlet": D.Dirichlet(pos(n, DIM)),
        "TruncatedNormal": TruncatedNormal(torch.randn(n, DIM, generator=g), pos(n, DIM) * 0.5),
    }
    torch.manual_seed(int(torch.randint(0, 2**31, (1,), generator=g)))
    with torch.no_grad():
        return {name: (dist, dist.sample()) for name, dist in out.items()}


def bounds(dist, action, advantage, delta):
    return trgppo_log_bounds(dist, action, dist.log_prob(action), delta, 0.2, advantage=advantage)


def timed(fn, *args) -> float:
    start = time.perf_counter()
    fn(*args)
    return time.perf_counter() - start


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=2048)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="128 samples, one round (CI)")
    args = parser.parse_args()
    n, repeats = (128, 1) if args.quick else (args.batch, args.repeats)
    g = torch.Generator().manual_seed(0)
    batch = policies(n, g)
    advantage = torch.randn(n, 1, generator=g)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {n} samples, "
          f"{DIM} coordinates, {repeats} interleaved rounds")  # fmt: skip
    for delta in (0.05, "auto"):
        times = {name: [] for name in batch}
        for dist, action in batch.values():  # warm-up
            bounds(dist, action, advantage, delta)
        for _ in range(repeats):
            for name, (dist, action) in batch.items():
                times[name].append(timed(bounds, dist, action, advantage, delta))
        base = statistics.median(times["TanhNormal"])
        print(f"\ndelta={delta!r}: us per sample, and against TanhNormal")
        for name, ts in times.items():
            t = statistics.median(ts)
            print(f"  {name:24s} {t / n * 1e6:9.2f} us   {t / base:7.1f}x")


if __name__ == "__main__":
    main()
