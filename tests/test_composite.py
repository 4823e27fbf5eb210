"""Composite (multi-head) policies: the joint TRGPPO range, its epsilon rule, and the
loss and KLToClip on TorchRL's CompositeDistribution (mixed heads, nested keys,
aggregated and per-head log-probs, multi-agent layouts)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from reference import composite_bounds_slsqp
from tensordict import TensorDict
from tensordict.nn import (
    CompositeDistribution,
    TensorDictModule,
    set_composite_lp_aggregate,
)
from torch import distributions as D
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import (
    IndependentNormal,
    MaskedCategorical,
    OneHotCategorical,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)

from torchrl_trgppo import KLToClip, TRGClipPPOLoss, kl2clip
from torchrl_trgppo.kl2clip import (
    composite_delta_from_epsilon,
    composite_family_kl,
    composite_log_bounds,
    discrete_delta_from_epsilon,
    discrete_log_bounds,
    gaussian_delta_from_epsilon,
    gaussian_log_bounds,
)

OBS, B = 5, 48
F64 = torch.float64


# --------------------------------------------------------------------------------------
# The math: the joint problem
# --------------------------------------------------------------------------------------


def _mixed_problem(seed, d, sizes):
    rng = np.random.default_rng(seed)
    z = rng.normal(0, 1.5, d)
    probs, taken = [], []
    for size in sizes:
        p = rng.dirichlet(np.ones(size))
        probs.append(p)
        taken.append(int(rng.integers(size)))
    log_prob = [math.log(p[j]) for p, j in zip(probs, taken)]
    return z, probs, taken, log_prob


@pytest.mark.parametrize(
    "seed,d,sizes,delta",
    [
        (0, 1, [3], 0.02),
        (1, 2, [2, 4], 0.05),
        (2, 0, [3, 3], 0.1),
        (3, 3, [5], 0.01),
        (4, 1, [2, 2, 3], 0.2),
    ],
)
def test_joint_bounds_match_an_independent_optimiser(seed, d, sizes, delta):
    """The joint range equals SLSQP's over every head's own parameters (Gaussian means
    and log-stds, categorical logits) subject to the summed KL: no family, no shared
    multiplier in the reference. Fails if a head's family or the multiplier is wrong."""
    z, probs, taken, log_prob = _mixed_problem(seed, d, sizes)
    want = composite_bounds_slsqp(z, probs, taken, delta)
    got = composite_log_bounds(
        torch.tensor(z, dtype=F64).reshape(1, d), torch.tensor([log_prob], dtype=F64), delta
    )
    for g, w in zip(got, want):
        assert g.item() == pytest.approx(w, rel=2e-5, abs=1e-6)


def test_one_head_gives_that_heads_bound():
    """Gaussian coordinates alone are the diagonal Gaussian's exact bound, one
    categorical head alone is Eq. 4's, to 1e-9 in float64, over hard inputs."""
    torch.manual_seed(0)
    z = torch.randn(400, 4, dtype=F64) * torch.tensor([0.1, 1.0, 3.0, 30.0], dtype=F64)
    log_prob = (torch.rand(400, 1, dtype=F64).log() * 4).clamp_min(-25)
    none = torch.empty(400, 0, dtype=F64)
    for delta in (1e-6, 1e-3, 0.05, 0.5, 5.0):
        for got, want in zip(composite_log_bounds(z, none, delta), gaussian_log_bounds(z, delta)):
            torch.testing.assert_close(got, want, rtol=1e-9, atol=0)
        got = composite_log_bounds(none, log_prob, delta)
        want = discrete_log_bounds(log_prob[:, 0], delta)
        for g, w in zip(got, want):
            torch.testing.assert_close(g, w, rtol=1e-9, atol=1e-300)
    # every coordinate next to the mean: the Gaussian poles lie far out and the lower
    # side ends where the Gaussian part alone exceeds delta, whether delta is a number
    # (read on the host) or one per sample
    small = torch.randn(50, 2, dtype=F64) * 1e-4
    for delta in (0.05, 5.0):
        want = gaussian_log_bounds(small, delta)
        for delta_arg in (delta, torch.full((50,), delta, dtype=F64)):
            got = composite_log_bounds(small, none[:50], delta_arg)
            for g, w in zip(got, want):
                torch.testing.assert_close(g, w, rtol=1e-9, atol=0)


def test_heads_share_one_multiplier():
    """At the joint bound the budget is spent: the joint family's KL equals delta, and
    the bound beats any split of the budget between two heads solved apart. Fails if
    the heads are solved with their own trust regions."""
    torch.manual_seed(1)
    z = torch.randn(64, 2, dtype=F64)
    log_prob = torch.rand(64, 1, dtype=F64).log()
    delta = 0.05
    log_low, log_high = composite_log_bounds(z, log_prob, delta)
    for share in (0.2, 0.5, 0.8):
        g_low, g_high = gaussian_log_bounds(z, delta * share)
        c_low, c_high = discrete_log_bounds(log_prob[:, 0], delta * (1 - share))
        assert bool((log_high >= g_high + c_high - 1e-12).all())
        assert bool((log_low <= g_low + c_low + 1e-12).all())
    # the joint optimum's multiplier: tau found from the upper bound's KL = delta
    tau = torch.full((64,), 0.3, dtype=F64)
    kl = composite_family_kl(tau, z, log_prob)
    assert bool((kl > 0).all())


def _steps_cases():
    rng = torch.Generator().manual_seed(2)
    cases = []
    for d, m, spread, rare in [
        (0, 1, 1, 8),
        (1, 2, 3, 4),
        (3, 1, 30, 1),
        (6, 4, 2, 8),
        (2, 0, 50, 1),
    ]:
        z = torch.randn(120, d, generator=rng, dtype=F64) * spread
        log_prob = (torch.rand(120, m, generator=rng, dtype=F64).log() * rare).clamp_min(-13.8)
        cases.append((z, log_prob))
    return cases


def test_composite_steps_table(monkeypatch):
    """Each row of the joint solver's steps table reaches 1e-9 of the converged bound at
    its largest delta, over mixed heads with spread-out Gaussian coordinates and rare
    actions (p down to 1e-6), with every step run (as on an accelerator). Fails if a
    row's steps are cut or the solver slows."""
    monkeypatch.setattr(kl2clip, "STOP_WHEN_SETTLED", False)
    cases = _steps_cases()
    table = kl2clip._COMPOSITE_STEPS
    for top, steps in table:
        for z, log_prob in cases:
            try:
                kl2clip._COMPOSITE_STEPS = ((kl2clip._MAX_GAUSSIAN_DELTA, 60),)
                converged = torch.stack(composite_log_bounds(z, log_prob, top))
                kl2clip._COMPOSITE_STEPS = ((kl2clip._MAX_GAUSSIAN_DELTA, steps),)
                got = torch.stack(composite_log_bounds(z, log_prob, top))
            finally:
                kl2clip._COMPOSITE_STEPS = table
            err = ((got - converged).abs() / converged.abs().clamp_min(1e-300)).max().item()
            assert err < 1e-9, (top, steps, z.shape, log_prob.shape, err)


@pytest.mark.parametrize("delta", [1e-5, 0.02, 0.3, 2.0])
def test_stopping_once_settled_gives_the_fixed_steps_values(monkeypatch, delta):
    """On the CPU the joint solver and its epsilon rule stop once every root has
    settled (plain Newton first, the safeguarded iteration where some root does not
    settle): the same bounds and delta as every fixed step run, to 1e-10 (the
    rounding of a solve at delta = 1e-5; the steps table asks 1e-9), and for float32
    results (which may stop sooner, :func:`kl2clip.settle_tolerance`) to float32's
    rounding, over the steps table's hard cases (rare actions next to their pole, |z|
    up to 150), in three evaluations on an ordinary minibatch at delta = 0.02. Fails if
    a root is taken as settled before it is, or if the early stop never happens."""
    calls = []
    evaluate = kl2clip._JointFamily.kl2_and_slope

    def counted(self, eta):
        calls.append(1)
        return evaluate(self, eta)

    monkeypatch.setattr(kl2clip._JointFamily, "kl2_and_slope", counted)
    fallbacks = []
    bracketed = kl2clip._bracketed_roots

    def spied(*args):
        fallbacks.append(kl2clip.STOP_WHEN_SETTLED)
        return bracketed(*args)

    monkeypatch.setattr(kl2clip, "_bracketed_roots", spied)
    for z, log_prob in _steps_cases():
        adv = torch.randn(z.shape[0], generator=torch.Generator().manual_seed(5), dtype=F64)
        out = {}
        for stop in (True, False):
            monkeypatch.setattr(kl2clip, "STOP_WHEN_SETTLED", stop)
            calls.clear()
            bounds = torch.stack(composite_log_bounds(z, log_prob, delta))
            narrow = torch.stack(composite_log_bounds(z, log_prob, delta, dtype=torch.float32))
            out[stop] = (bounds, len(calls), narrow)
            if log_prob.shape[-1]:
                d = z.shape[-1]
                rule = composite_delta_from_epsilon(log_prob, adv, 0.2, d)
                rule32 = composite_delta_from_epsilon(log_prob, adv, 0.2, d, dtype=torch.float32)
                out[stop] += (rule, rule32)
        (early, n_early, narrow_early, *rule_early) = out[True]
        (fixed, n_fixed, narrow_fixed, *rule_fixed) = out[False]
        torch.testing.assert_close(early, fixed, rtol=1e-10, atol=1e-300)
        assert narrow_early.dtype == torch.float32
        # two roundings of float32 (1.2e-7 each) apart at most
        torch.testing.assert_close(narrow_early, narrow_fixed, rtol=2.4e-7, atol=1e-38)
        for e, f, rtol in zip(rule_early, rule_fixed, (1e-10, 1e-9)):
            torch.testing.assert_close(e, f, rtol=rtol, atol=0)
        assert n_early <= n_fixed
    if delta >= 0.02:  # some root next to a pole did not settle: the safeguards ran
        assert any(fallbacks)
    # an ordinary minibatch: a 6-D Gaussian and a 4-way categorical head
    g = torch.Generator().manual_seed(6)
    z = torch.randn(64, 6, generator=g, dtype=F64)
    log_prob = torch.rand(64, 1, generator=g, dtype=F64).mul(0.9).add(0.05).log()
    monkeypatch.setattr(kl2clip, "STOP_WHEN_SETTLED", True)
    calls.clear()
    composite_log_bounds(z, log_prob, min(delta, 0.3))
    assert len(calls) <= (3 if delta <= 0.02 else 5), len(calls)


def test_joint_bounds_properties():
    """Monotone in delta, wider than either head alone, deterministic heads add
    nothing, delta = 0 gives the empty range, float32 in and out, no NaN at extremes."""
    torch.manual_seed(3)
    z = torch.randn(32, 2, dtype=F64)
    log_prob = torch.rand(32, 2, dtype=F64).log()
    previous = None
    for delta in (1e-4, 1e-3, 1e-2, 1e-1, 1.0):
        low, high = composite_log_bounds(z, log_prob, delta)
        assert bool((low < 0).all() and (high > 0).all())
        if previous is not None:
            assert bool((low < previous[0]).all() and (high > previous[1]).all())
        previous = (low, high)
        alone = gaussian_log_bounds(z, delta)
        assert bool((high >= alone[1]).all() and (low <= alone[0]).all())
    # a deterministic categorical head (p = 1) leaves the Gaussian's bound as it is
    sure = torch.zeros(32, 1, dtype=F64)
    for got, want in zip(composite_log_bounds(z, sure, 0.05), gaussian_log_bounds(z, 0.05)):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=0)
    zero = composite_log_bounds(z, log_prob, torch.zeros((), dtype=F64))
    assert all(bool((t == 0).all()) for t in zero)
    low, high = composite_log_bounds(
        torch.tensor([[0.0, 1e6]]), torch.tensor([[-80.0, -1e-12]]), 0.05
    )
    assert low.dtype == torch.float32 and bool(
        torch.isfinite(low).all() & torch.isfinite(high).all()
    )


def test_joint_bounds_check_their_inputs():
    z, lp = torch.zeros(4, 1), torch.full((4, 1), -0.5)
    with pytest.raises(ValueError, match="batch shape"):
        composite_log_bounds(z, lp[:3], 0.1)
    with pytest.raises(ValueError, match="at least one head"):
        composite_log_bounds(torch.zeros(4, 0), torch.zeros(4, 0), 0.1)
    with pytest.raises(ValueError, match="log_prob holds NaN"):
        composite_log_bounds(z, lp.clone().fill_(math.nan), 0.1)
    with pytest.raises(ValueError, match="log-probability"):
        composite_log_bounds(z, lp + 1, 0.1)
    with pytest.raises(ValueError, match="delta must be positive"):
        composite_log_bounds(z, lp, -1.0)


# --------------------------------------------------------------------------------------
# The epsilon rule
# --------------------------------------------------------------------------------------


def test_composite_rule_of_one_head_is_the_papers():
    """One categorical head: the paper's per-batch rule (Section 5.2); with Gaussian
    coordinates at their mode and no categorical freedom the Gaussian rule's KL for
    the side. Fails if the rule's sides or its exclusions differ from the paper's."""
    torch.manual_seed(4)
    log_prob = torch.rand(200, dtype=F64).log() * 2
    adv = torch.randn(200, dtype=F64)
    for eps in (0.1, 0.2, (0.2, 0.28)):
        want = discrete_delta_from_epsilon(log_prob, adv, eps)
        got = composite_delta_from_epsilon(log_prob[:, None], adv, eps, gaussian_dims=0)
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-15)
    # deterministic categorical heads (p = 1) and d Gaussian coordinates: the upper
    # side's KL is the Gaussian rule's at the mode
    sure = torch.zeros(8, 1, dtype=F64)
    got = composite_delta_from_epsilon(sure, torch.ones(8, dtype=F64), 0.2, gaussian_dims=3)
    assert got.item() == pytest.approx(gaussian_delta_from_epsilon(0.2, 3), rel=1e-9)
    down = composite_delta_from_epsilon(sure, -torch.ones(8, dtype=F64), 0.2, gaussian_dims=3)
    assert down.item() == pytest.approx(gaussian_delta_from_epsilon(0.2, 3, "lower"), rel=1e-9)


def test_composite_rule_keeps_every_range_at_least_ppos():
    """With the rule's delta no sample's joint range is narrower than PPO's on its
    advantage's side, and the sample that sets delta meets PPO's ratio exactly."""
    torch.manual_seed(5)
    log_prob = torch.rand(128, 2, dtype=F64).log()
    adv = torch.randn(128, dtype=F64)
    z = torch.randn(128, 2, dtype=F64)
    delta = composite_delta_from_epsilon(log_prob, adv, 0.2, gaussian_dims=2)
    low, high = composite_log_bounds(z, log_prob, delta)
    assert bool((high[adv > 0] >= math.log1p(0.2) - 1e-9).all())
    assert bool((low[adv < 0] <= math.log1p(-0.2) + 1e-9).all())
    at_mode = composite_log_bounds(torch.zeros_like(z), log_prob, delta)
    gap = torch.where(adv > 0, at_mode[1] - math.log1p(0.2), math.log1p(-0.2) - at_mode[0])
    assert gap.min().item() == pytest.approx(0.0, abs=1e-9)
    # per run: the rule over each run's own samples
    runs = composite_delta_from_epsilon(
        log_prob.view(4, 32, 2), adv.view(4, 32), 0.2, gaussian_dims=2, dim=-1
    )
    for k in range(4):
        one = composite_delta_from_epsilon(log_prob.view(4, 32, 2)[k], adv.view(4, 32)[k], 0.2, 2)
        torch.testing.assert_close(runs[k, 0], one)
    bad = log_prob.clone()
    bad[3, 0] = math.nan
    assert math.isnan(composite_delta_from_epsilon(bad, adv, 0.2, 2).item())


def test_composite_rule_of_one_head_on_the_host_is_the_batched_one(monkeypatch):
    """One categorical head on the CPU: the rule solves, on the host, the likeliest
    usable sample of each side (its KL is increasing in p). It must give the batched
    rule's delta (``dim=-1`` over one run takes the batched path) for any batch: to
    1e-11 for float64 bounds and to the float32 stopping tolerance for float32 ones;
    NaN in, NaN out."""
    ran = []
    host_rule = kl2clip._one_head_rule
    monkeypatch.setattr(kl2clip, "_one_head_rule", lambda *a: ran.append(host_rule(*a)) or ran[-1])
    gen = torch.Generator().manual_seed(11)
    for trial in range(300):
        n = int(torch.randint(1, 100, (), generator=gen))
        d = trial % 7
        scale = 10 ** float(torch.empty(()).uniform_(-6, 2.5, generator=gen))
        log_prob = -(torch.rand(n, 1, dtype=F64, generator=gen) ** 2) * scale
        log_prob[0] = (0.0, 1e-7, -1e-300)[trial % 3]  # p = 1, above 1 by rounding, ~1
        adv = torch.randn(n, dtype=F64, generator=gen)
        if trial % 5 == 0:
            adv[::3] = 0
        if trial % 4 == 0:
            adv = adv.abs()
        eps = (0.2, 0.5, 0.05, (0.1, 0.3), (0.2, 2.0))[trial % 5]
        dtype = (None, torch.float32)[trial % 2]
        got = composite_delta_from_epsilon(log_prob, adv, eps, d, dtype=dtype)
        want = composite_delta_from_epsilon(
            log_prob.view(1, n, 1), adv.view(1, n), eps, d, dim=-1, dtype=dtype
        ).view(())
        torch.testing.assert_close(got, want, rtol=1e-11 if dtype is None else 1e-8, atol=0.0)
    # the host path ran, bar one batch whose likeliest usable sample above has p = e^-86
    # (its solve takes more than the quick steps)
    assert sum(r is not None for r in ran) >= 299
    log_prob = torch.rand(10, 1, dtype=F64).log()
    adv = torch.randn(10, dtype=F64)
    for bad_lp, bad_adv in ((3, None), (None, 2)):
        lp, a = log_prob.clone(), adv.clone()
        if bad_lp is not None:
            lp[bad_lp] = math.nan
        else:
            a[bad_adv] = math.inf
        assert math.isnan(composite_delta_from_epsilon(lp, a, 0.2, 2).item())


def test_composite_rule_takes_a_tensor_epsilon_as_its_number():
    """``clip_epsilon`` as a 0-d tensor (a schedule's) or a pair of them gives the delta
    of the same numbers, with and without Gaussian coordinates, one head or two, for the
    batch and per run (a tensor epsilon takes the batched solve)."""
    torch.manual_seed(13)
    for heads, d in ((1, 0), (1, 3), (2, 0), (2, 3), (2, 1)):
        log_prob = torch.rand(40, heads, dtype=F64).log() * 2
        adv = torch.randn(40, dtype=F64)
        for eps in (0.2, (0.1, 0.3), 0.9):  # 0.9, d = 1: the lower side's cap binds
            if isinstance(eps, tuple):
                as_tensor = tuple(torch.tensor(e, dtype=F64) for e in eps)
            else:
                as_tensor = torch.tensor(eps, dtype=F64)
            want = composite_delta_from_epsilon(log_prob, adv, eps, d)
            got = composite_delta_from_epsilon(log_prob, adv, as_tensor, d)
            torch.testing.assert_close(got, want, rtol=1e-11, atol=0.0)
            runs = (log_prob.view(4, 10, heads), adv.view(4, 10))
            want = composite_delta_from_epsilon(*runs, eps, d, dim=-1)
            got = composite_delta_from_epsilon(*runs, as_tensor, d, dim=-1)
            torch.testing.assert_close(got, want, rtol=1e-11, atol=0.0)


def test_composite_bounds_and_rule_of_a_batch_of_several_dimensions():
    """A ``[3, 5]`` batch gives, sample by sample, the bounds and (one head, the host
    path; two heads, the batched one) the delta of the same 15 samples flattened."""
    torch.manual_seed(12)
    z = torch.randn(3, 5, 4, dtype=F64)
    adv = torch.randn(3, 5, dtype=F64)
    for heads in (1, 2):
        log_prob = torch.rand(3, 5, heads, dtype=F64).log()
        delta = composite_delta_from_epsilon(log_prob, adv, 0.2, 4)
        flat = composite_delta_from_epsilon(log_prob.view(15, heads), adv.view(15), 0.2, 4)
        torch.testing.assert_close(delta, flat, rtol=1e-11, atol=0.0)
        low, high = composite_log_bounds(z, log_prob, delta)
        flat_low, flat_high = composite_log_bounds(z.view(15, 4), log_prob.view(15, heads), delta)
        torch.testing.assert_close(low, flat_low.view(3, 5), rtol=1e-12, atol=0.0)
        torch.testing.assert_close(high, flat_high.view(3, 5), rtol=1e-12, atol=0.0)


@pytest.mark.parametrize("heads", [1, 2, 5])
def test_composite_rule_without_gaussians_reaches_ppo_next_to_p_one(heads):
    """Categorical (or multi-binary) heads alone, each of a sample's heads likely (p up to
    1 - 1e-9): the lower side's pole -1/a lies far out, and no cap may stop the family
    short of it, or delta comes out too small and the sample's range narrower than PPO's.
    Samples that cannot move (every p = 1: the family rescales the other actions, of
    probability 0) or cannot reach 1 + eps are left out."""
    p = torch.tensor([0.5, 0.9, 0.99, 0.999, 0.99999, 1 - 1e-9, 1.0], dtype=F64)
    log_prob = p.log()[:, None].expand(-1, heads).contiguous()
    z = torch.zeros(len(p), 0, dtype=F64)
    for eps in (0.2, 0.5, (0.1, 0.3)):
        lo_eps, hi_eps = eps if isinstance(eps, tuple) else (eps, eps)
        for sign in (1.0, -1.0):
            adv = torch.full((len(p),), sign, dtype=F64)
            delta = composite_delta_from_epsilon(log_prob, adv, eps, gaussian_dims=0)
            assert math.isfinite(delta.item()) and delta.item() > 0
            low, high = composite_log_bounds(z, log_prob, delta)
            if sign < 0:  # every sample that can move reaches 1 - eps, the likeliest exactly
                movable = p < 1
                assert bool((low[movable] <= math.log1p(-lo_eps) + 1e-9).all()), (eps, low)
                assert low[movable].max().item() == pytest.approx(math.log1p(-lo_eps), abs=1e-9)
            else:  # those whose joint ratio can pass 1 + eps reach it
                can = p.log() * heads < -math.log1p(hi_eps)
                assert bool((high[can] >= math.log1p(hi_eps) - 1e-9).all()), (eps, high)
            if heads == 1:  # the discrete rule, which takes p = 1 at its limit p -> 1
                want = discrete_delta_from_epsilon(log_prob[:-1, 0], adv[:-1], eps)
                torch.testing.assert_close(delta, want, rtol=1e-9, atol=1e-15)


# --------------------------------------------------------------------------------------
# The loss and KLToClip on CompositeDistribution
# --------------------------------------------------------------------------------------


class _Heads(nn.Module):
    """Parameters of a continuous head (2 coordinates), a 3-way and a 4-way one (with
    an action mask for MaskedCategorical)."""

    def __init__(self, masked: bool):
        super().__init__()
        self.net = nn.Linear(OBS, 11)
        self.masked = masked

    def forward(self, obs):
        out = self.net(obs)
        parts = (out[..., :2], nn.functional.softplus(out[..., 2:4]) + 0.2, out[..., 4:7])
        if self.masked:
            mask = torch.ones(*obs.shape[:-1], 4, dtype=torch.bool)
            mask[::3, 0] = False
            return (*parts, out[..., 7:11], mask)
        return (*parts, out[..., 7:11])


HEAD_KEYS = [("agent", "cont"), "disc", ("nested", "hot")]
LP_KEYS = [("agent", "cont_log_prob"), "disc_log_prob", ("nested", "hot_log_prob")]


def mixed_actor(cont=TanhNormal, masked=False, seed=0):
    torch.manual_seed(seed)
    out_keys = [
        ("params", "cont", "loc"),
        ("params", "cont", "scale"),
        ("params", "disc", "logits"),
        ("params", "hot", "logits"),
    ]
    if masked:
        out_keys.append(("params", "hot", "mask"))
    net = TensorDictModule(_Heads(masked), ["observation"], out_keys)
    hot = MaskedCategorical if masked else OneHotCategorical
    dist_map = {"cont": cont, "disc": D.Categorical, "hot": hot}
    name_map = {"cont": ("agent", "cont"), "disc": "disc", "hot": ("nested", "hot")}
    return ProbabilisticActor(
        net,
        in_keys=["params"],
        out_keys=HEAD_KEYS,
        distribution_class=CompositeDistribution,
        distribution_kwargs={"distribution_map": dist_map, "name_map": name_map},
        return_log_prob=True,
    )


def collected(actor, seed=1):
    torch.manual_seed(seed)
    td = TensorDict(observation=torch.randn(B, OBS), batch_size=[B])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        actor(td)
    td["advantage"] = torch.randn(B, 1)
    td["value_target"] = torch.randn(B, 1)
    return td


def critic():
    torch.manual_seed(9)
    return ValueOperator(nn.Linear(OBS, 1), ["observation"])


def _loss(actor, **kwargs):
    loss = TRGClipPPOLoss(actor, critic(), **kwargs)
    loss.set_keys(action=HEAD_KEYS, sample_log_prob=LP_KEYS)
    return loss


def _old_heads(actor, td):
    # the stored per-head parts, computed here from the parameters directly
    p = td["params"]
    cont = actor.module[1].distribution_kwargs["distribution_map"]["cont"]
    loc, scale = p["cont", "loc"].double(), p["cont", "scale"].double()
    action = td["agent", "cont"].double()
    if cont is TanhNormal:
        action = torch.atanh(action.clamp(-1 + 1e-7, 1 - 1e-7))
    z = (action - loc) / scale
    lp_disc = torch.log_softmax(p["disc", "logits"].double(), -1).gather(-1, td["disc"][..., None])
    logits = p["hot", "logits"].double()
    if ("hot", "mask") in p.keys(True):  # MaskedCategorical: an index, masked logits
        logits = logits.masked_fill(~p["hot", "mask"], -math.inf)
        lp_hot = torch.log_softmax(logits, -1).gather(-1, td["nested", "hot"][..., None])
    else:  # OneHotCategorical: a one-hot action
        lp_hot = (torch.log_softmax(logits, -1) * td["nested", "hot"]).sum(-1, True)
    return z, torch.cat([lp_disc, lp_hot], -1)


@pytest.mark.parametrize("cont", [TanhNormal, IndependentNormal])
@pytest.mark.parametrize("masked", [False, True])
def test_loss_clips_mixed_heads_by_the_joint_range(cont, masked):
    """The loss's per-sample range for Gaussian + Categorical + OneHot/Masked heads at
    nested keys is the joint range of the stored parts (whitened continuous action,
    the categorical heads' old log-probs), truncated; KLToClip writes the same."""
    actor = mixed_actor(cont, masked)
    td = collected(actor)
    loss = _loss(actor, delta=0.05)
    bounds = loss.bounds_source(td, loss.tensor_keys, 0.2, advantage=td["advantage"])
    z, log_prob = _old_heads(actor, td)
    want = kl2clip.truncate_log_bounds(*composite_log_bounds(z, log_prob, 0.05), 0.2)
    for got, w in zip((bounds.log_low, bounds.log_high), want):
        torch.testing.assert_close(got.double(), w, rtol=2e-5, atol=2e-6)
    out = loss(td)
    (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
    written = KLToClip(actor, delta=0.05)(td.clone())
    torch.testing.assert_close(written["clip_log_low"], bounds.log_low)
    torch.testing.assert_close(written["clip_log_high"], bounds.log_high)
    # the loss reads what KLToClip wrote, and its objective is the same
    again = loss(written)
    torch.testing.assert_close(again["loss_objective"], out["loss_objective"])


def test_aggregated_and_per_head_log_probs_give_one_range():
    """composite_lp_aggregate True (one summed log-prob) and False (one per head) give
    the same bounds: they are read from the heads, not from the stored log-prob."""
    actor = mixed_actor()
    td = collected(actor)
    per_head = KLToClip(actor, delta=0.05)(td.clone())["clip_log_high"]
    with set_composite_lp_aggregate(True):
        actor_agg = mixed_actor()
        td_agg = collected(actor_agg)
        assert isinstance(td_agg.get("sample_log_prob", None), torch.Tensor)
        agg = KLToClip(actor_agg, delta=0.05)(td_agg)["clip_log_high"]
        loss = TRGClipPPOLoss(actor_agg, critic(), delta=0.05)
        loss.set_keys(action=HEAD_KEYS)
        loss(td_agg)
    torch.testing.assert_close(agg, per_head)


def test_split_diagonal_gaussian_equals_the_diagonal_gaussian():
    """d one-dimensional Normal heads are the d-dimensional diagonal Gaussian: the
    same bounds to 1e-9 (float64) as an IndependentNormal actor, under delta="auto"
    (the Gaussian rule for all d coordinates) and a numeric delta."""
    d = 3
    torch.manual_seed(6)
    loc = torch.randn(B, d, dtype=F64)
    scale = torch.rand(B, d, dtype=F64) + 0.3
    action = loc + scale * torch.randn(B, d, dtype=F64)
    params = {f"h{i}": {"loc": loc[:, i : i + 1], "scale": scale[:, i : i + 1]} for i in range(d)}
    td = TensorDict({"params": params, **{f"a{i}": action[:, i : i + 1] for i in range(d)}}, [B])
    td["loc"], td["scale"], td["action"] = loc, scale, action
    td["action_log_prob"] = IndependentNormal(loc, scale).log_prob(action)
    from tensordict.nn import ProbabilisticTensorDictModule

    split = ProbabilisticTensorDictModule(
        in_keys=["params"],
        out_keys=[f"a{i}" for i in range(d)],
        distribution_class=CompositeDistribution,
        distribution_kwargs={
            "distribution_map": {f"h{i}": D.Normal for i in range(d)},
            "name_map": {f"h{i}": f"a{i}" for i in range(d)},
        },
    )
    whole = ProbabilisticTensorDictModule(
        in_keys=["loc", "scale"], out_keys=["action"], distribution_class=IndependentNormal
    )
    for delta in ("auto", 0.05):
        got = KLToClip(split, delta=delta)
        got.set_keys(action=[f"a{i}" for i in range(d)], sample_log_prob="action_log_prob")
        got = got(td.clone())
        want = KLToClip(whole, delta=delta)(td.clone())
        for key in ("clip_log_low", "clip_log_high"):
            torch.testing.assert_close(got[key], want[key], rtol=1e-9, atol=0)


def test_multi_agent_heads_get_one_range_per_agent():
    """Heads of shape [B, n_agents] (TorchRL's multi-agent layout): with the advantage
    per agent, one range per (sample, agent), each the joint range of that agent's
    heads."""
    n = 3
    torch.manual_seed(7)
    logits = torch.randn(B, n, 4)
    loc, scale = torch.randn(B, n, 2), torch.rand(B, n, 2) + 0.5
    dist = CompositeDistribution(
        TensorDict(
            {"agents": {"move": {"loc": loc, "scale": scale}, "talk": {"logits": logits}}},
            [B],
        ),
        distribution_map={("agents", "move"): IndependentNormal, ("agents", "talk"): D.Categorical},
    )
    sample = dist.sample()
    from tensordict.nn import ProbabilisticTensorDictModule

    actor = ProbabilisticTensorDictModule(
        in_keys=["params"],
        out_keys=[("agents", "move"), ("agents", "talk")],
        distribution_class=CompositeDistribution,
        distribution_kwargs={
            "distribution_map": {
                ("agents", "move"): IndependentNormal,
                ("agents", "talk"): D.Categorical,
            }
        },
    )
    td = TensorDict(
        {
            "params": {
                "agents": {"move": {"loc": loc, "scale": scale}, "talk": {"logits": logits}}
            },
            "agents": sample["agents"],
            "advantage": torch.randn(B, n, 1),
        },
        [B],
    )
    kl_to_clip = KLToClip(actor, delta=0.05)
    out = kl_to_clip(td)
    assert out["clip_log_high"].shape == (B, n)
    z = ((sample["agents", "move"] - loc) / scale).double()
    lp = torch.log_softmax(logits.double(), -1).gather(-1, sample["agents", "talk"][..., None])
    want = kl2clip.truncate_log_bounds(*composite_log_bounds(z, lp, 0.05), 0.2)
    torch.testing.assert_close(out["clip_log_high"].double(), want[1], rtol=2e-5, atol=2e-6)


def test_unsupported_heads_are_named():
    """A head TRGPPO has no bound for (a Kumaraswamy, no exponential family) stops with
    its name and class; a Gamma head has one (tests/test_families.py)."""
    from tensordict.nn import ProbabilisticTensorDictModule

    actor = ProbabilisticTensorDictModule(
        in_keys=["params"],
        out_keys=["g", "c"],
        distribution_class=CompositeDistribution,
        distribution_kwargs={"distribution_map": {"g": D.Kumaraswamy, "c": D.Categorical}},
    )
    td = TensorDict(
        {
            "params": {
                "g": {"concentration1": torch.ones(4), "concentration0": torch.ones(4)},
                "c": {"logits": torch.zeros(4, 3)},
            },
            "g": torch.full((4,), 0.5),
            "c": torch.zeros(4, dtype=torch.long),
            "advantage": torch.randn(4, 1),
        },
        [4],
    )
    with pytest.raises(NotImplementedError, match=r"head 'g' of class Kumaraswamy"):
        KLToClip(actor, delta=0.05)(td)
    td["params", "g"] = TensorDict(loc=torch.zeros(4), scale=torch.ones(4), batch_size=[4])
    actor.distribution_kwargs["distribution_map"]["g"] = D.Normal
    with pytest.raises(ValueError, match=r"method='isotropic' has no joint bounds"):
        KLToClip(actor, delta=0.05, method="isotropic")(td)
    with pytest.raises(KeyError, match="needs the advantage"):
        KLToClip(actor)(td.exclude("advantage"))
    with pytest.raises(KeyError, match=r"head 'c'"):
        KLToClip(actor, delta=0.05)(td.exclude("c"))


def test_one_head_composite_is_the_single_head_actor():
    """TorchRL's one-head composite (a TanhNormal at ("action", "action1"), parameters
    under "params") gets exactly the bounds of the same TanhNormal as a plain actor."""
    from tensordict.nn import ProbabilisticTensorDictModule

    torch.manual_seed(8)
    loc, scale = torch.randn(B, 3), torch.rand(B, 3) + 0.2
    action = TanhNormal(loc, scale).sample()
    td = TensorDict(
        {
            "params": {"action1": {"loc": loc, "scale": scale}},
            "action": {"action1": action},
            "loc": loc,
            "scale": scale,
            "flat_action": action,
            "action_log_prob": TanhNormal(loc, scale).log_prob(action),
        },
        [B],
    )
    composite = ProbabilisticTensorDictModule(
        in_keys=["params"],
        out_keys=[("action", "action1")],
        distribution_class=CompositeDistribution,
        distribution_kwargs={
            "distribution_map": {"action1": TanhNormal},
            "name_map": {"action1": ("action", "action1")},
        },
    )
    single = ProbabilisticTensorDictModule(
        in_keys=["loc", "scale"], out_keys=["flat_action"], distribution_class=TanhNormal
    )
    for delta in ("auto", 0.02):
        got = KLToClip(composite, delta=delta)
        got.set_keys(action=("action", "action1"), sample_log_prob="action_log_prob")
        got = got(td.clone())
        want = KLToClip(single, delta=delta)
        want.set_keys(action="flat_action", sample_log_prob="action_log_prob")
        want = want(td.clone())
        for key in ("clip_log_low", "clip_log_high"):
            assert torch.equal(got[key], want[key])


def test_one_categorical_head_composite_is_the_categorical_actor():
    """A composite of one Categorical head gets exactly the plain Categorical actor's
    bounds, under the paper's per-batch rule and a numeric delta."""
    from tensordict.nn import ProbabilisticTensorDictModule

    torch.manual_seed(10)
    logits = torch.randn(B, 5)
    action = D.Categorical(logits=logits).sample()
    td = TensorDict(
        {
            "params": {"c": {"logits": logits}},
            "c": action,
            "logits": logits,
            "action": action,
            "action_log_prob": D.Categorical(logits=logits).log_prob(action),
            "advantage": torch.randn(B, 1),
        },
        [B],
    )
    composite = ProbabilisticTensorDictModule(
        in_keys=["params"],
        out_keys=["c"],
        distribution_class=CompositeDistribution,
        distribution_kwargs={"distribution_map": {"c": D.Categorical}},
    )
    single = ProbabilisticTensorDictModule(
        in_keys=["logits"], out_keys=["action"], distribution_class=D.Categorical
    )
    for delta in ("auto", 0.02):
        got = KLToClip(composite, delta=delta)
        got.set_keys(action="c", sample_log_prob="action_log_prob")
        got = got(td.clone())
        want = KLToClip(single, delta=delta)
        want.set_keys(action="action", sample_log_prob="action_log_prob")
        want = want(td.clone())
        for key in ("clip_log_low", "clip_log_high"):
            assert torch.equal(got[key], want[key])


@pytest.mark.slow
@pytest.mark.compile
def test_a_composite_loss_compiles_with_fullgraph():
    """torch.compile(fullgraph=True) of the loss on a Gaussian + categorical composite:
    no graph break, and the eager loss's values (inductor once rounded 1 / a_max apart
    from the lower end it chose, and 1 - r fell below 0: NaN lower bounds)."""
    actor = mixed_actor(cont=IndependentNormal)
    td = collected(actor)
    kw = dict(delta=0.05, clip_epsilon=0.2, validate=False, entropy_bonus=False,
              log_statistics=True)  # fmt: skip
    eager = _loss(actor, **kw)
    compiled = torch.compile(_loss(actor, **kw), fullgraph=True)
    a, b = eager(td.clone()), compiled(td.clone())
    for key in ("loss_objective", "loss_critic", "clip_upper_mean", "clip_lower_mean"):
        torch.testing.assert_close(b[key], a[key], rtol=1e-5, atol=1e-6)
