"""TRGPPO's range along the segment (issue 36): Beta, Dirichlet, Gamma, multi-binary and
TorchRL's truncated normal policies, and composites mixing them with Gaussian and
categorical heads, against SLSQP over each family's own parameters (tests/reference.py),
and through the loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import CompositeDistribution, TensorDictModule
from torch import distributions as D
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TruncatedNormal, ValueOperator

from tests import reference as ref
from torchrl_trgppo import KLToClip, TRGClipPPOLoss, kl2clip
from torchrl_trgppo.bounds import policy_kl, trgppo_log_bounds
from torchrl_trgppo.families import (
    BetaHead,
    CategoricalHead,
    DirichletHead,
    GammaHead,
    GaussianHead,
    TruncatedNormalHead,
    segment_delta_from_epsilon,
    segment_log_bounds,
    segment_needed_kl,
)
from torchrl_trgppo.families import dirichlet as dirichlet_family
from torchrl_trgppo.kl2clip import composite_log_bounds

F64 = torch.float64


def t64(*values):
    return torch.tensor(values, dtype=F64)


def close(ours: float, theirs: float, rtol: float = 1e-8) -> bool:
    return abs(ours - theirs) <= rtol * max(1.0, abs(theirs))


def assert_bounds(ours, theirs, rtol=1e-8):
    (lo, hi), (rlo, rhi) = ours, theirs
    lo, hi = float(lo.reshape(-1)[0]), float(hi.reshape(-1)[0])
    # SLSQP is the weaker optimiser: where it stops short, ours must be the wider range
    assert close(lo, rlo, rtol) or lo < rlo, (lo, rlo)
    assert close(hi, rhi, rtol) or hi > rhi, (hi, rhi)
    assert close(lo, rlo, 1e-6) and close(hi, rhi, 1e-6), ((lo, hi), (rlo, rhi))


BETA_CASES = [
    (2.0, 3.0, 0.7, 0.05),
    (0.5, 0.5, 0.01, 0.05),  # concentrations below 1, an action near the edge
    (50.0, 20.0, 0.5, 0.02),  # concentrated, the action in the tail
    (1.0, 1.0, 0.5, 0.3),  # the segment below has no edge (alpha, beta -> 0)
    (3.0, 4.0, 1e-6, 0.05),
    (0.2, 5.0, 0.999, 0.1),
    (0.05, 0.05, 0.5, 0.05),  # near 0
    (300.0, 200.0, 0.6, 0.05),  # very large
]


@pytest.mark.parametrize("a, b, x, delta", BETA_CASES)
def test_beta_matches_slsqp(a, b, x, delta):
    ours = segment_log_bounds([BetaHead(t64(a), t64(b), t64(x))], delta)
    theirs = ref.dirichlet_bounds_slsqp(np.array([a, b]), np.array([x, 1 - x]), delta)
    assert_bounds(ours, theirs)


@pytest.mark.parametrize(
    "k, b, x, delta",
    [
        (2.0, 1.0, 3.0, 0.05),
        (0.5, 2.0, 0.01, 0.05),
        (30.0, 3.0, 10.0, 0.02),
        (1.0, 1.0, 1e-5, 0.1),
        (0.05, 1.0, 1e-3, 0.05),
        (500.0, 50.0, 10.5, 0.05),
    ],
)
def test_gamma_matches_slsqp(k, b, x, delta):
    ours = segment_log_bounds([GammaHead(t64(k), t64(b), t64(x))], delta)
    assert_bounds(ours, ref.gamma_bounds_slsqp(k, b, x, delta))


@pytest.mark.parametrize(
    "alpha, x",
    [
        ([1.0, 2.0, 3.0], [0.2, 0.3, 0.5]),
        ([0.3, 0.3, 0.3, 0.3], [0.97, 0.01, 0.01, 0.01]),  # one-hot-like
        ([20.0, 5.0, 1.0], [0.5, 0.3, 0.2]),
    ],
)
def test_dirichlet_matches_slsqp(alpha, x):
    alpha, x = np.array(alpha), np.array(x)
    head = DirichletHead(torch.tensor(alpha)[None], torch.tensor(np.log(x))[None])
    ours = segment_log_bounds([head], 0.05)
    assert_bounds(ours, ref.dirichlet_bounds_slsqp(alpha, x, 0.05))


def test_a_beta_is_the_dirichlet_of_two():
    a, b = t64(0.7, 3.0, 12.0), t64(2.0, 0.4, 9.0)
    x = t64(0.3, 0.9, 0.55)
    beta = segment_log_bounds([BetaHead(a[:, None], b[:, None], x[:, None])], 0.04)
    log_x = torch.stack([x.log(), torch.log1p(-x)], -1)[:, None]
    dirichlet = segment_log_bounds([DirichletHead(torch.stack([a, b], -1)[:, None], log_x)], 0.04)
    for ours, theirs in zip(beta, dirichlet):
        torch.testing.assert_close(ours, theirs, rtol=1e-12, atol=0)


def test_the_closed_form_heads_are_the_exact_composite_solver():
    """Gaussian coordinates and categorical heads on the segment: composite_log_bounds'
    range (its own solver), to float64 round-off where the ratio stays above e^-20 (next
    to a categorical pole the segment's ``1 + t a`` loses the digits that
    composite_log_bounds keeps, which is why policies of those heads alone keep it)."""
    g = torch.Generator().manual_seed(0)
    z = torch.randn(64, 3, generator=g, dtype=F64) * 1.5
    log_prob = -torch.rand(64, 2, generator=g, dtype=F64) * 4
    for delta in (0.003, 0.05, 0.7):
        ours = segment_log_bounds([GaussianHead(z), CategoricalHead(log_prob)], delta)
        theirs = composite_log_bounds(z, log_prob, delta)
        keep = theirs[0] > -20
        assert keep.float().mean() > 0.5
        for a, b in zip(ours, theirs):
            torch.testing.assert_close(a[keep], b[keep], rtol=1e-9, atol=1e-12)


def test_a_composite_of_beta_gamma_and_categorical_matches_slsqp():
    """One t for all heads: against SLSQP over every head's own parameters at once."""
    a, b, x = 2.0, 3.0, 0.8
    k, rate, y = 1.5, 2.0, 1.7
    p = np.array([0.6, 0.3, 0.1])
    taken = 2
    delta = 0.06
    heads = [
        BetaHead(t64(a), t64(b), t64(x)),
        GammaHead(t64(k), t64(rate), t64(y)),
        CategoricalHead(torch.tensor([math.log(p[taken])], dtype=F64)),
    ]
    ours = segment_log_bounds(heads, delta)
    base = (
        ref.dirichlet_log_density(np.array([a, b]), np.array([x, 1 - x]))
        + ref.gamma_log_density(k, rate, y)
        + math.log(p[taken])
    )

    def parts(v):
        e = np.exp(np.clip(v[:4], -700, 700))
        logits = v[4:]
        log_q = logits - logits.max() - math.log(np.exp(logits - logits.max()).sum())
        return e, log_q

    def log_ratio(v):
        e, log_q = parts(v)
        new = (
            ref.dirichlet_log_density(e[:2], np.array([x, 1 - x]))
            + ref.gamma_log_density(e[2], e[3], y)
            + log_q[taken]
        )
        return new - base

    def kl(v):
        e, log_q = parts(v)
        return (
            ref.dirichlet_kl(np.array([a, b]), e[:2])
            + ref.gamma_kl(k, rate, e[2], e[3])
            + float((p * (np.log(p) - log_q)).sum())
        )

    x0 = np.concatenate([np.log([a, b, k, rate]), np.log(p)])
    assert_bounds(ours, ref.bounds_slsqp(log_ratio, kl, x0, delta, restarts=3))


def test_multi_binary_is_one_joint_range():
    """Independent(Bernoulli): the joint range of its coordinates (each a two-action
    categorical head), against SLSQP over every coordinate's logits."""
    probs = torch.tensor([[0.8, 0.3, 0.55]], dtype=F64)
    action = torch.tensor([[1.0, 1.0, 0.0]], dtype=F64)
    dist = D.Independent(D.Bernoulli(probs=probs), 1)
    log_prob = dist.log_prob(action)
    lo, hi = trgppo_log_bounds(dist, action, log_prob, 0.05, 0.2, truncate=False)
    p = probs[0].numpy()
    taken_p = [[1 - q, q] for q in p]
    theirs = ref.composite_bounds_slsqp(np.zeros(0), taken_p, [1, 1, 0], 0.05)
    assert_bounds((lo, hi), theirs, rtol=1e-7)


def test_bernoulli_logits_of_thirty():
    """Bernoulli logits of +-30: the taken action's probability at 1 - 1e-13 or 1e-13."""
    logits = torch.tensor([[30.0, -30.0, 30.0]], dtype=F64)
    action = torch.tensor([[1.0, 1.0, 0.0]], dtype=F64)
    dist = D.Independent(D.Bernoulli(logits=logits), 1)
    lo, hi = trgppo_log_bounds(dist, action, dist.log_prob(action), 0.05, 0.2, truncate=False)
    assert torch.isfinite(lo).all() and torch.isfinite(hi).all()
    assert float(lo) < 0 < float(hi)
    # the rare action (p = e^-30) dominates: its ratio may grow to about delta / p
    assert float(hi) > 20


# (loc, scale, low, high, x, delta) of TorchRL's TruncatedNormal
TRUNCATED_NORMAL_CASES = [
    (0.0, 0.3, -1.0, 1.0, 0.2, 0.05),  # the support holds nearly all the normal's mass
    (1.61, 0.0196, -1.0, 1.0, 1.0, 0.01),  # the support 31 scales away, the action at its edge
    (0.0, 50.0, -1.0, 1.0, 0.3, 0.05),  # nearly uniform: the upper bound at the class's edge
    # a large delta: the upper bound's t beyond 1/2 (the far side's digits), the lower one
    # next to the domain's edge
    (0.0, 0.3, -1.0, 1.0, 0.2, 2.0),
    (0.0, 1.0, -1.0, 1.0, 0.5, 1.5),
    pytest.param(0.0, 1.0, -1.0, 1.0, 0.9, 0.05, marks=pytest.mark.slow),
    pytest.param(0.5, 2.0, -1.0, 1.0, -0.9, 0.1, marks=pytest.mark.slow),
    pytest.param(2.0, 0.5, -1.0, 1.0, 0.95, 0.05, marks=pytest.mark.slow),  # mean outside
    pytest.param(0.0, 0.05, -1.0, 1.0, 0.1, 0.02, marks=pytest.mark.slow),
    pytest.param(-3.0, 1.0, -1.0, 1.0, -0.99, 0.5, marks=pytest.mark.slow),
    pytest.param(-2.59, 0.08, -1.0, 1.0, -1.0, 0.01, marks=pytest.mark.slow),
    pytest.param(0.0, 1.0, -1.0, 1.0, -1.0, 0.05, marks=pytest.mark.slow),
]


@pytest.mark.parametrize("loc, scale, low, high, x, delta", TRUNCATED_NORMAL_CASES)
def test_truncated_normal_matches_slsqp(loc, scale, low, high, x, delta):
    head = TruncatedNormalHead(*(t64(v)[None] for v in (loc, scale, low, high, x)))
    ours = segment_log_bounds([head], delta)
    # a tight slack: SLSQP's KL overshoot would otherwise buy it 1e-8 of log-ratio
    theirs = ref.truncated_normal_bounds_slsqp(loc, scale, low, high, x, delta, slack=1e-10)
    assert_bounds(ours, theirs)


def test_truncated_normal_kl_is_scipys():
    from scipy import integrate, stats

    cases = [((0.0, 1.0), (0.3, 0.7)), ((1.61, 0.0196), (1.5, 0.03)), ((2.0, 0.5), (0.0, 5.0))]
    for (loc0, s0), (loc1, s1) in cases:
        p = stats.truncnorm((-1 - loc0) / s0, (1 - loc0) / s0, loc=loc0, scale=s0)
        q = stats.truncnorm((-1 - loc1) / s1, (1 - loc1) / s1, loc=loc1, scale=s1)
        want = integrate.quad(
            lambda x, p=p, q=q: p.pdf(x) * (p.logpdf(x) - q.logpdf(x)), -1, 1,
            points=[1.0 - 40 * s0, 1.0 - s0], epsabs=0, epsrel=1e-12, limit=200,
        )[0]  # fmt: skip
        old = TruncatedNormal(t64(loc0, loc0), t64(s0, s0))
        new = TruncatedNormal(t64(loc1, loc1), t64(s1, s1))
        got = policy_kl(old, new)  # an Independent of two: the sum
        assert got.shape == () and close(float(got), 2 * want, 1e-9), (float(got), 2 * want)


def test_truncated_normal_through_the_bounds_float32_batches_and_errors():
    g = torch.Generator().manual_seed(0)
    loc, scale = torch.randn(5, 2, generator=g) * 2, torch.rand(5, 2, generator=g) + 0.05
    dist = TruncatedNormal(loc, scale, low=-0.5, high=2.0)
    action = dist.sample()
    lo32, hi32 = trgppo_log_bounds(dist, action, dist.log_prob(action), 0.05, 0.2, truncate=False)
    assert lo32.dtype == torch.float32 and lo32.shape == (5,)
    d64 = TruncatedNormal(loc.double(), scale.double(), low=-0.5, high=2.0)
    a64 = action.double()
    lo64, hi64 = trgppo_log_bounds(d64, a64, d64.log_prob(a64), 0.05, 0.2, truncate=False)
    torch.testing.assert_close(hi32, hi64.float())
    torch.testing.assert_close(lo32, lo64.float())
    # the joint range of the two coordinates is the segment's over both heads' parts
    base = d64.base_dist
    head = TruncatedNormalHead(
        base.loc, base.scale, torch.full_like(a64, -0.5), torch.full_like(a64, 2.0), a64
    )
    lo, hi = segment_log_bounds([head], 0.05)
    torch.testing.assert_close(hi64, hi, rtol=0, atol=0)
    torch.testing.assert_close(lo64, lo, rtol=0, atol=0)
    for n in (0, 1):
        d = TruncatedNormal(torch.zeros(n, 2), torch.ones(n, 2))
        a = torch.zeros(n, 2)
        # torch's Independent.log_prob cannot reshape an empty batch: zeros stand in
        assert trgppo_log_bounds(d, a, torch.zeros(n), 0.05, 0.2)[1].shape == (n,)
    with pytest.raises(ValueError, match=r"TruncatedNormal.*outside its support"):
        trgppo_log_bounds(dist, action + 10.0, dist.log_prob(action), 0.05, 0.2)


def test_truncated_normal_auto_delta_and_a_gaussian_head():
    g = torch.Generator().manual_seed(2)
    n = 200
    loc = torch.randn(n, 2, generator=g, dtype=F64) * 1.5
    scale = torch.exp(torch.randn(n, 2, generator=g, dtype=F64)) * 0.5
    low, high = -torch.ones_like(loc), torch.ones_like(loc)
    torch.manual_seed(2)
    x = TruncatedNormal(loc, scale).sample().clamp(-1, 1)
    z = torch.randn(n, 1, generator=g, dtype=F64)
    adv = torch.randn(n, generator=g, dtype=F64)

    def heads():
        return [GaussianHead(z), TruncatedNormalHead(loc, scale, low, high, x)]

    log_low, log_high = math.log1p(-0.2), math.log1p(0.2)
    delta = segment_delta_from_epsilon(heads(), adv, log_low, log_high)
    lo, hi = segment_log_bounds(heads(), delta)
    assert (hi[adv > 0] >= log_high - 1e-9).all()
    assert (lo[adv < 0] <= log_low + 1e-9).all()
    # and the fixed steps reach the converged range, every step run as on an accelerator
    kl2clip.STOP_WHEN_SETTLED = False
    try:
        fixed = segment_log_bounds(heads(), 0.05), segment_log_bounds(heads(), 0.05, steps=150)
    finally:
        kl2clip.STOP_WHEN_SETTLED = True
    for u, v in zip(*fixed):
        torch.testing.assert_close(u, v, rtol=1e-10, atol=1e-12)
    for u, v in zip(fixed[0], segment_log_bounds(heads(), 0.05)):  # and stopping once settled
        torch.testing.assert_close(u, v, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("delta", [0.001, 0.02, 0.2, 1.0])
def test_the_range_grows_with_delta_and_the_kl_at_the_bounds_is_delta(delta):
    g = torch.Generator().manual_seed(1)
    a = torch.exp(torch.randn(200, 1, generator=g, dtype=F64))
    b = torch.exp(torch.randn(200, 1, generator=g, dtype=F64))
    x = torch.rand(200, 1, generator=g, dtype=F64).clamp(1e-6, 1 - 1e-6)
    head = BetaHead(a, b, x)
    lo, hi = segment_log_bounds([head], delta)
    lo2, hi2 = segment_log_bounds([BetaHead(a, b, x)], delta * 1.5)
    assert (lo2 < lo).all() and (hi2 > hi).all()
    # the head's last solution is the lower and upper bounds' policies: KL = delta
    old = D.Dirichlet(head.alpha_old.movedim(0, -1)[0])
    kl = D.kl_divergence(old, D.Dirichlet(head.alpha)).sum(-1)
    torch.testing.assert_close(kl, torch.full_like(kl, delta), rtol=1e-7, atol=1e-12)


def test_batches_of_size_zero_and_one_and_float32():
    empty = BetaHead(torch.ones(0, 1, dtype=F64), torch.ones(0, 1, dtype=F64), torch.ones(0, 1))
    lo, hi = segment_log_bounds([empty], 0.05)
    assert lo.shape == hi.shape == (0,)
    one = BetaHead(t64(2.0)[None], t64(2.0)[None], t64(0.3)[None])
    assert segment_log_bounds([one], 0.05)[1].shape == (1,)
    # float32 parameters and actions: computed in float64, returned in float32, to
    # float32's rounding of the float64 range
    dist = D.Beta(torch.tensor([2.0, 0.5]), torch.tensor([3.0, 0.5]))
    action = torch.tensor([0.7, 1.0])  # 1.0: a float32 sample rounded onto the edge
    lo32, hi32 = trgppo_log_bounds(dist, action, dist.log_prob(action), 0.05, 0.2)
    assert lo32.dtype == torch.float32 and torch.isfinite(hi32).all()
    d64 = D.Beta(dist.concentration1.double(), dist.concentration0.double())
    lo64, hi64 = trgppo_log_bounds(d64, action[:1].double(), d64.log_prob(action[:1].double()),
                                   0.05, 0.2)  # fmt: skip
    torch.testing.assert_close(hi32[:1], hi64.float()[:1])
    torch.testing.assert_close(lo32[:1], lo64.float()[:1])


def test_an_action_outside_the_support_is_named():
    dist = D.Beta(torch.tensor([2.0]), torch.tensor([3.0]))
    with pytest.raises(ValueError, match="outside the support"):
        trgppo_log_bounds(dist, torch.tensor([1.5]), torch.zeros(1), 0.05, 0.2)
    dist = D.Gamma(torch.tensor([2.0]), torch.tensor([-1.0]), validate_args=False)
    with pytest.raises(ValueError, match="rate that is not positive"):
        trgppo_log_bounds(dist, torch.tensor([1.5]), torch.zeros(1), 0.05, 0.2)


def test_a_distribution_outside_every_family_is_named():
    dist = D.Kumaraswamy(torch.tensor([2.0]), torch.tensor([3.0]))
    with pytest.raises(NotImplementedError, match=r"Kumaraswamy.*Adding a family"):
        trgppo_log_bounds(dist, torch.tensor([0.5]), torch.zeros(1), 0.05, 0.2)


def _auto_case(seed=0, n=300):
    g = torch.Generator().manual_seed(seed)
    a = torch.exp(torch.randn(n, 2, generator=g, dtype=F64))
    b = torch.exp(torch.randn(n, 2, generator=g, dtype=F64))
    x = D.Beta(a, b).sample().clamp(1e-9, 1 - 1e-9)
    k = torch.exp(torch.randn(n, 1, generator=g, dtype=F64))
    y = D.Gamma(k, torch.ones_like(k)).sample().clamp_min(1e-12)
    adv = torch.randn(n, generator=g, dtype=F64)
    return a, b, x, k, y, adv


@pytest.mark.parametrize("eps", [0.2, pytest.param((0.1, 0.3), marks=pytest.mark.slow)])
def test_auto_delta_leaves_no_range_narrower_than_ppo_on_its_side(eps):
    a, b, x, k, y, adv = _auto_case()
    low, high = (eps, eps) if isinstance(eps, float) else eps
    log_low, log_high = math.log1p(-low), math.log1p(high)

    def heads():
        return [BetaHead(a, b, x), GammaHead(k, torch.ones_like(k), y)]

    delta = segment_delta_from_epsilon(heads(), adv, log_low, log_high)
    lo, hi = segment_log_bounds(heads(), delta)
    up, down = adv > 0, adv < 0
    assert (hi[up] >= log_high - 1e-9).all()
    assert (lo[down] <= log_low + 1e-9).all()
    # and the rule is tight: the sample that set delta sits on PPO's side
    need = segment_needed_kl(heads(), adv, log_low, log_high)
    i = int(need.argmax())
    edge = hi[i] if adv[i] > 0 else lo[i]
    assert abs(float(edge) - (log_high if adv[i] > 0 else log_low)) < 1e-8


def test_auto_delta_per_run_with_seed_dims():
    a, b, x, _, _, adv = _auto_case(n=40)
    dist = D.Independent(D.Beta(a.reshape(2, 20, 2), b.reshape(2, 20, 2)), 1)
    action = x.reshape(2, 20, 2)
    lp = dist.log_prob(action)
    adv = adv.reshape(2, 20, 1)
    lo, hi = trgppo_log_bounds(
        dist, action, lp, "auto", 0.2, advantage=adv, truncate=False, seed_dims=1
    )
    for run in range(2):
        d_run = D.Independent(D.Beta(a.reshape(2, 20, 2)[run], b.reshape(2, 20, 2)[run]), 1)
        lo_r, hi_r = trgppo_log_bounds(
            d_run, action[run], lp[run], "auto", 0.2, advantage=adv[run], truncate=False
        )
        torch.testing.assert_close(hi[run], hi_r, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(lo[run], lo_r, rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------------------
# Through the loss: actors of every family, one-line swaps of ClipPPOLoss
# --------------------------------------------------------------------------------------


class _Params(torch.nn.Module):
    def __init__(self, n_out: int, n_params: int):
        super().__init__()
        self.n_params = n_params
        self.linear = torch.nn.Linear(3, n_out * n_params)

    def forward(self, obs):
        out = torch.nn.functional.softplus(self.linear(obs)) + 0.3
        return out.chunk(self.n_params, -1)


def independent_beta(concentration1, concentration0):
    return D.Independent(D.Beta(concentration1, concentration0), 1)


def independent_gamma(concentration, rate):
    return D.Independent(D.Gamma(concentration, rate), 1)


def multi_binary(logits):
    return D.Independent(D.Bernoulli(logits=logits), 1)


ACTORS = {
    "beta": (independent_beta, ["concentration1", "concentration0"]),
    "gamma": (independent_gamma, ["concentration", "rate"]),
    "dirichlet": (D.Dirichlet, ["concentration"]),
    "multi_binary": (multi_binary, ["logits"]),
    "truncated_normal": (TruncatedNormal, ["loc", "scale"]),
}


def _actor(kind: str):
    cls, keys = ACTORS[kind]
    module = _Params(3, len(keys))
    if kind == "multi_binary":
        module = torch.nn.Linear(3, 3)
    net = TensorDictModule(module, ["observation"], keys)
    return ProbabilisticActor(net, keys, distribution_class=cls, return_log_prob=True)


def _batch(actor, n=32, seed=0):
    torch.manual_seed(seed)
    # sampled, as a collector does (TorchRL's TruncatedNormal's mean, the deterministic
    # action, leaves its support where the support lies far in a tail)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = actor(TensorDict(observation=torch.randn(n, 3), batch_size=[n]))
    td["advantage"] = torch.randn(n, 1)
    td["value_target"] = torch.randn(n, 1)
    return td


# README's test command keeps one continuous and one discrete family; the slow tests the
# other two
@pytest.mark.parametrize(
    "kind",
    [
        "beta",
        "multi_binary",
        "truncated_normal",
        pytest.param("gamma", marks=pytest.mark.slow),
        pytest.param("dirichlet", marks=pytest.mark.slow),
    ],
)
def test_the_loss_trains_every_family(kind):
    actor = _actor(kind)
    critic = ValueOperator(torch.nn.Linear(3, 1), ["observation"])
    td = _batch(actor)
    loss = TRGClipPPOLoss(actor, critic, delta="auto", clip_epsilon=0.2)
    params = list(actor.parameters())
    opt = torch.optim.Adam(params, lr=0.05)
    for _ in range(5):
        out = loss(td.clone())
        total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
        opt.zero_grad()
        total.backward()
        assert all(torch.isfinite(p.grad).all() for p in params)
        opt.step()
    # after five steps some ratios left PPO's range: the TRGPPO range decided the clip
    stored = KLToClip(actor, delta="auto", clip_epsilon=0.2)(td.clone())
    assert stored["clip_log_high"].shape == td["advantage"].shape[:-1]
    assert (stored["clip_log_high"] >= math.log1p(0.2) - 1e-6).all()
    assert (stored["clip_log_low"] <= math.log1p(-0.2) + 1e-6).all()
    assert torch.isfinite(out["clip_fraction"]) and torch.isfinite(out["kl_approx"])


def beta_gauss_cat_actor(make):
    """A composite actor of a two-coordinate Beta, a Gaussian and a 4-way categorical
    head; ``make(observation)`` gives its five parameter tensors."""
    from tensordict.nn import ProbabilisticTensorDictModule, ProbabilisticTensorDictSequential

    keys = [
        ("params", "beta", "concentration1"),
        ("params", "beta", "concentration0"),
        ("params", "gauss", "loc"),
        ("params", "gauss", "scale"),
        ("params", "cat", "logits"),
    ]

    def composite(params):
        return CompositeDistribution(
            params,
            distribution_map={"beta": independent_beta, "gauss": D.Normal, "cat": D.Categorical},
            name_map={"beta": "a_beta", "gauss": "a_gauss", "cat": "a_cat"},
        )

    return ProbabilisticTensorDictSequential(
        TensorDictModule(make, ["observation"], keys),
        ProbabilisticTensorDictModule(
            ["params"], ["a_beta", "a_gauss", "a_cat"], distribution_class=composite,
            return_log_prob=True,
        ),
    )  # fmt: skip


def test_a_composite_of_beta_gaussian_and_categorical_heads():
    def make(obs):
        n = obs.shape[0]
        return (
            torch.full((n, 2), 2.0),
            torch.full((n, 2), 3.0),
            torch.zeros(n, 1),
            torch.ones(n, 1),
            torch.zeros(n, 4),
        )

    actor = beta_gauss_cat_actor(make)
    td = _batch(actor, n=8)
    dist = actor.get_dist(td)
    out = KLToClip(actor, delta=0.05, clip_epsilon=0.2, truncate=False)(td.clone())
    # the joint range of the three heads by the segment, from the heads' own parts
    beta = dist.dists["a_beta"].base_dist
    z = (td["a_gauss"].double() - 0.0) / 1.0
    heads = [
        GaussianHead(z.reshape(8, -1)),
        CategoricalHead(dist.dists["a_cat"].log_prob(td["a_cat"]).double().reshape(8, 1)),
        BetaHead(beta.concentration1.double(), beta.concentration0.double(),
                 td["a_beta"].double(), torch.float32),
    ]  # fmt: skip
    lo, hi = segment_log_bounds(heads, 0.05)
    torch.testing.assert_close(out["clip_log_high"], hi.float())
    torch.testing.assert_close(out["clip_log_low"], lo.float())


@pytest.mark.parametrize("delta", [pytest.param(0.01, marks=pytest.mark.slow), 1.0])
def test_the_fixed_steps_reach_the_converged_range(monkeypatch, delta):
    """The default steps against 150: six-coordinate Betas and Gammas of random
    concentrations, both sides (the steps' table in families/segment.py), every step
    run as on an accelerator."""
    monkeypatch.setattr(kl2clip, "STOP_WHEN_SETTLED", False)
    g = torch.Generator().manual_seed(3)
    a = torch.exp(torch.randn(256, 6, generator=g, dtype=F64))
    b = torch.exp(torch.randn(256, 6, generator=g, dtype=F64))
    x = D.Beta(a, b).sample().clamp(1e-12, 1 - 1e-12)
    k = torch.exp(torch.randn(256, 6, generator=g, dtype=F64))
    y = D.Gamma(k, torch.ones_like(k)).sample().clamp_min(1e-12)
    for make in (lambda: BetaHead(a, b, x), lambda: GammaHead(k, torch.ones_like(k), y)):
        ours = segment_log_bounds([make()], delta)
        converged = segment_log_bounds([make()], delta, steps=150)
        for u, v in zip(ours, converged):
            torch.testing.assert_close(u, v, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("delta", [1e-4, 0.05, 1.0])
def test_stopping_once_settled_gives_the_fixed_steps_values(monkeypatch, delta):
    """On the CPU the segment solver and the numerical maps under it stop once every
    root has settled: the same ranges as every fixed step run, to 1e-9 (1e-8 at
    delta = 1e-4, where the segment KL cancels to delta and rounding leaves the root
    known to about 4e-10: the fixed steps' last ones bisect in that noise), for Betas with
    concentrations from 0.05 to 300 and actions next to the support's ends, Gammas of
    shapes 0.05 to 500, Dirichlets and a Beta + Gamma + categorical composite, in fewer
    map evaluations. Fails if a root or a map is taken as settled before it is."""
    torch.manual_seed(7)  # the samples below draw from the global generator
    g = torch.Generator().manual_seed(7)
    n = 96
    a = torch.exp(torch.empty(n, 3, dtype=F64).uniform_(-3, 5.7, generator=g))
    b = torch.exp(torch.empty(n, 3, dtype=F64).uniform_(-3, 5.7, generator=g))
    x = D.Beta(a, b).sample().clamp(1e-9, 1 - 1e-9)
    x[:8] = torch.tensor([1e-9, 1 - 1e-9, 0.5], dtype=F64)
    k = torch.exp(torch.empty(n, 2, dtype=F64).uniform_(-3, 6.2, generator=g))
    rate = torch.exp(torch.randn(n, 2, generator=g, dtype=F64))
    y = D.Gamma(k, rate).sample().clamp_min(1e-12)
    alpha = torch.exp(torch.randn(n, 4, generator=g, dtype=F64) * 1.5)
    s = D.Dirichlet(alpha).sample().clamp_min(1e-12)
    p = torch.rand(n, 3, generator=g, dtype=F64).softmax(-1)
    taken = torch.randint(3, (n,), generator=g)
    log_p = p.gather(-1, taken[:, None]).log()
    makers = [
        lambda: [BetaHead(a, b, x)],
        lambda: [GammaHead(k, rate, y)],
        lambda: [DirichletHead(alpha.unsqueeze(-2), s.log().unsqueeze(-2))],
        lambda: [BetaHead(a, b, x), GammaHead(k, rate, y), CategoricalHead(log_p)],
    ]
    calls = []
    solve = dirichlet_family.dirichlet_mean_to_natural

    def counted(*args):
        calls.append(1)
        return solve(*args)

    monkeypatch.setattr(dirichlet_family, "dirichlet_mean_to_natural", counted)
    for make in makers:
        out = {}
        for stop in (True, False):
            monkeypatch.setattr(kl2clip, "STOP_WHEN_SETTLED", stop)
            calls.clear()
            out[stop] = (torch.stack(segment_log_bounds(make(), delta)), len(calls))
        rtol = 1e-8 if delta < 1e-3 else 1e-9
        torch.testing.assert_close(out[True][0], out[False][0], rtol=rtol, atol=1e-12)
        assert out[True][1] <= out[False][1]
        if isinstance(make()[0], BetaHead):
            assert out[True][1] < out[False][1]


def test_auto_delta_refuses_a_broken_advantage_by_name():
    dist = D.Independent(D.Beta(torch.full((4, 2), 2.0), torch.full((4, 2), 3.0)), 1)
    action = torch.full((4, 2), 0.4)
    advantage = torch.tensor([[1.0], [math.nan], [-1.0], [0.5]])
    with pytest.raises(ValueError, match="advantage holds NaN"):
        trgppo_log_bounds(dist, action, dist.log_prob(action), "auto", 0.2, advantage=advantage)
    with pytest.raises(KeyError, match="needs the advantage"):
        trgppo_log_bounds(dist, action, dist.log_prob(action), "auto", 0.2)


@pytest.mark.slow  # about four minutes of inductor here
@pytest.mark.compile
def test_a_composite_with_segment_heads_compiles_with_fullgraph():
    """torch.compile(fullgraph=True) of the loss on a Beta + Gaussian + categorical
    composite: no graph break (the segment solver and the Beta's map run their fixed
    steps while tracing), and the eager loss's values."""
    from torch import nn

    torch.manual_seed(0)
    lin = nn.Linear(3, 9)

    def make(obs):
        out = lin(obs)
        pos = nn.functional.softplus
        return (pos(out[:, :2]) + 0.5, pos(out[:, 2:4]) + 0.5, out[:, 4:5],
                pos(out[:, 5:6]) + 0.1, out[:, 5:9])  # fmt: skip

    actor = beta_gauss_cat_actor(make)
    td = _batch(actor, n=16)
    td["value_target"] = torch.randn(16, 1)
    critic = ValueOperator(nn.Linear(3, 1), in_keys=["observation"])

    def loss():
        out = TRGClipPPOLoss(actor, critic, delta=0.05, clip_epsilon=0.2, validate=False,
                             entropy_bonus=False)  # fmt: skip
        names = ["a_beta", "a_gauss", "a_cat"]
        out.set_keys(action=names, sample_log_prob=[f"{n}_log_prob" for n in names])
        return out

    eager, compiled = loss()(td.clone()), torch.compile(loss(), fullgraph=True)(td.clone())
    for key in ("loss_objective", "loss_critic"):
        torch.testing.assert_close(compiled[key], eager[key], rtol=1e-5, atol=1e-6)
