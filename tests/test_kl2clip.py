"""The KL-to-clip math against independent scipy references, and its properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import (
    discrete_bounds_ref,
    gaussian_bounds_family,
    gaussian_bounds_slsqp,
    gaussian_kl,
)
from scipy import optimize
from torch.utils._python_dispatch import TorchDispatchMode

from torchrl_trgppo import kl2clip
from torchrl_trgppo.kl2clip import (
    bernoulli_kl,
    discrete_delta_from_epsilon,
    discrete_log_bounds,
    gaussian_delta_from_epsilon,
    gaussian_family_kl,
    gaussian_log_bounds,
    truncate_log_bounds,
)

PS = [1e-8, 1e-6, 1e-4, 1e-3, 0.01, 0.05, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99, 0.999, 1 - 1e-7, 1.0]
DELTAS = [1e-4, 1e-3, 0.003, 0.02, 0.05, 0.1, 0.3]


def _rel(a: float, b: float) -> float:
    if b == 0:
        return abs(a)
    return abs(a - b) / abs(b)


# --------------------------------------------------------------------------- discrete


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 1e-3)])
def test_discrete_matches_brentq(dtype, tol):
    p = torch.tensor(PS, dtype=torch.float64)
    for delta in DELTAS:
        lp = p.log().to(dtype)
        log_low, log_high = discrete_log_bounds(lp, delta)
        assert log_low.dtype == dtype and log_high.dtype == dtype
        for i, pi in enumerate(PS):
            # the reference runs at the probability the input dtype actually holds
            p_in = math.exp(float(lp[i]))
            p_in = min(p_in, 1.0)
            ref_low, ref_high = discrete_bounds_ref(p_in, delta)
            assert _rel(float(log_low[i]), ref_low) <= tol, (pi, delta)
            if pi < 1.0:
                assert _rel(float(log_high[i]), ref_high) <= tol, (pi, delta)


def test_discrete_kl_at_bounds_equals_delta():
    p = torch.tensor(PS[:-1], dtype=torch.float64)
    for delta in DELTAS:
        log_low, log_high = discrete_log_bounds(p.log(), delta)
        for bound in (log_low, log_high):
            log_q = p.log() + bound
            # where 1 - q is tiny the KL cannot be evaluated from log q to 7 digits
            ok = log_q < -1e-4
            kl = bernoulli_kl(p.log()[ok], log_q[ok])
            torch.testing.assert_close(kl, torch.full_like(kl, delta), rtol=1e-7, atol=0)


@pytest.mark.parametrize("k", [3, 5])
def test_discrete_bounds_are_optimal_over_the_simplex(k):
    """SLSQP over every categorical distribution: proportional rescaling is optimal."""
    rng = np.random.default_rng(k)
    old = rng.dirichlet(np.ones(k))
    delta = 0.05
    log_low, log_high = discrete_log_bounds(torch.tensor(old).log(), delta)

    def kl(x):
        new = np.exp(x) / np.exp(x).sum()
        return float(np.sum(old * (np.log(old) - np.log(new))))

    for a in range(k):
        for sign, ours in ((1.0, log_high[a]), (-1.0, log_low[a])):
            best = -np.inf
            for start in range(3):
                x0 = np.log(old) + rng.normal(0, 0.01 * start, k)
                res = optimize.minimize(
                    lambda x, a=a, sign=sign: (
                        -sign * (x[a] - np.log(np.exp(x).sum()) - np.log(old[a]))
                    ),
                    x0,
                    method="SLSQP",
                    constraints=[{"type": "ineq", "fun": lambda x: delta - kl(x)}],
                    options={"ftol": 1e-14, "maxiter": 500},
                )
                if kl(res.x) <= delta * (1 + 1e-6):
                    best = max(best, -res.fun)
            assert abs(sign * best - float(ours)) <= 1e-5 * max(1.0, abs(float(ours)))


def test_discrete_limits():
    log_low, log_high = discrete_log_bounds(torch.zeros(3, dtype=torch.float64), 0.05)
    torch.testing.assert_close(log_high, torch.zeros(3, dtype=torch.float64))
    torch.testing.assert_close(log_low, torch.full((3,), -0.05, dtype=torch.float64))
    # rare action: log_low ~ -delta/p stays finite where exp underflows
    lp = torch.tensor([math.log(1e-8), math.log(1e-30), -700.0], dtype=torch.float64)
    log_low, log_high = discrete_log_bounds(lp, 0.02)
    assert torch.isfinite(log_low).all() and torch.isfinite(log_high).all()
    assert log_low[0].exp() == 0  # the ratio itself underflows
    assert _rel(float(log_low[0]), -0.02 / 1e-8) < 0.01
    assert (log_high <= -lp).all()  # u <= 1/p
    # tiny positive rounding above 0 is accepted
    log_low, log_high = discrete_log_bounds(torch.tensor([1e-7]), 0.1)
    assert torch.isfinite(log_low).all() and log_high.item() == 0.0


def test_bernoulli_kl_at_the_ends_of_p():
    # the 0 log 0 terms by continuity: KL(Bern(0) || Bern(q)) = -log(1-q), KL(Bern(1) ||
    # Bern(q)) = -log q
    q = torch.tensor([0.5, 0.9], dtype=torch.float64)
    at_0 = bernoulli_kl(torch.full((2,), -math.inf, dtype=torch.float64), q.log())
    torch.testing.assert_close(at_0, -torch.log1p(-q), rtol=1e-14, atol=0)
    at_1 = bernoulli_kl(torch.zeros(2, dtype=torch.float64), q.log())
    torch.testing.assert_close(at_1, -q.log(), rtol=1e-14, atol=0)


def test_discrete_bounds_below_the_smallest_float():
    # p = e^lp underflows below lp = -708 (a float32 log_softmax gets there): the upper
    # bound log(1 - e^-delta) - lp still grows with -lp, the lower stays monotone in p
    delta = 0.02
    lp = torch.tensor([-1000.0, -800.0, -700.0, -600.0], dtype=torch.float64)
    log_low, log_high = discrete_log_bounds(lp, delta)
    want = math.log(-math.expm1(-delta)) - lp
    torch.testing.assert_close(log_high, want, rtol=1e-13, atol=0)
    assert torch.isfinite(log_low).all() and (log_low.diff() >= 0).all()
    assert log_low[0] < -1e305
    lo32, hi32 = discrete_log_bounds(lp.float(), delta)
    assert (lo32 == torch.finfo(torch.float32).min).all()  # finite: clamped, not -inf
    torch.testing.assert_close(hi32, want.float())


def test_discrete_log_prob_checks_at_their_limits():
    tol = kl2clip._LOG_PROB_TOL
    discrete_log_bounds(torch.tensor([tol], dtype=torch.float64), 0.1)  # rounding: accepted
    with pytest.raises(ValueError, match=r"log_prob must be a log-probability \(<= 0\)"):
        discrete_log_bounds(torch.tensor([tol * 1.01], dtype=torch.float64), 0.1)
    with pytest.raises(ValueError, match=r"^log_prob holds NaN or infinite entries"):
        discrete_log_bounds(torch.tensor([-0.1, math.nan]), 0.1)


def test_discrete_delta_rule_at_its_edges():
    eps = 0.2
    with pytest.raises(ValueError, match=r"^advantage must have one entry per log_prob; got 2"):
        discrete_delta_from_epsilon(torch.zeros(3), torch.zeros(2), eps)
    # an advantage of exactly 0 is neither side: the likeliest sample is left out of p+
    lp = torch.tensor([0.7, 0.5], dtype=torch.float64).log()
    got = discrete_delta_from_epsilon(lp, torch.tensor([0.0, 1.0]), eps)
    assert float(got) == pytest.approx(float(bernoulli_kl(lp[1], lp[1] + math.log1p(eps))))
    # p (1+eps) = 1 exactly cannot reach PPO's upper ratio: no usable sample, delta 0
    edge = torch.tensor([-math.log1p(eps)], dtype=torch.float64)
    assert float(edge + math.log1p(eps)) == 0.0
    assert float(discrete_delta_from_epsilon(edge, torch.ones(1), eps)) == 0.0
    # a log-prob just above 0 by rounding is p = 1: g(1, 1 - eps) = -log(1 - eps)
    got = discrete_delta_from_epsilon(torch.tensor([1e-7]), -torch.ones(1), eps)
    assert float(got) == pytest.approx(-math.log1p(-eps), rel=1e-6)
    got = discrete_delta_from_epsilon(torch.tensor([[1e-7]]), -torch.ones(1, 1), eps, dim=-1)
    assert float(got) == pytest.approx(-math.log1p(-eps), rel=1e-6)
    # float32 in: computed in float64, returned rounded to float32
    torch.manual_seed(0)
    lp = torch.rand(64, 32).clamp(1e-6, 1).log()
    adv = torch.randn(64, 32)
    d32 = discrete_delta_from_epsilon(lp, adv, eps, dim=-1)
    d64 = discrete_delta_from_epsilon(lp.double(), adv.double(), eps, dim=-1)
    assert d32.dtype == torch.float32 and d32.shape == (64, 1)  # dim kept, size 1
    assert torch.equal(d32, d64.float())
    whole = [discrete_delta_from_epsilon(lp[k], adv[k], eps) for k in range(64)]
    # the whole-tensor path too: its logs run on one element, the batched path's on 64,
    # which a vectorised kernel (AVX2, AVX-512) may round an ulp of float64 apart, so
    # equal within one float32 ulp after the cast
    torch.testing.assert_close(torch.stack(whole), d32.squeeze(-1), rtol=2.4e-7, atol=0)
    # a tensor epsilon (a schedule's float32 buffer) is taken to float64 before its logs
    e = torch.tensor(eps)
    torch.testing.assert_close(
        discrete_delta_from_epsilon(lp.double(), adv.double(), e, dim=-1),
        discrete_delta_from_epsilon(lp.double(), adv.double(), float(e), dim=-1),
        rtol=1e-12,
        atol=0,
    )


def test_discrete_shape_dtype_broadcast():
    lp = torch.rand(4, 3, 2).clamp_min(1e-3).log()
    delta = torch.tensor([0.01, 0.02])
    log_low, log_high = discrete_log_bounds(lp, delta)
    assert log_low.shape == (4, 3, 2) and log_high.shape == (4, 3, 2)
    for half in (torch.float16, torch.bfloat16):
        lo_h, hi_h = discrete_log_bounds(lp.to(half), 0.02)
        assert lo_h.dtype == half and hi_h.dtype == half
        lo_f, hi_f = discrete_log_bounds(lp.to(half).float(), 0.02)
        torch.testing.assert_close(lo_h, lo_f.to(half))
        torch.testing.assert_close(hi_h, hi_f.to(half))


@settings(max_examples=200, deadline=None)
@given(
    p=st.floats(1e-8, 1.0),
    q=st.floats(1e-8, 1.0),
    delta=st.floats(1e-4, 0.3),
)
def test_discrete_properties(p, q, delta):
    lp = torch.tensor([p, q], dtype=torch.float64).log()
    log_low, log_high = discrete_log_bounds(lp, delta)
    assert (log_low <= 0).all() and (log_high >= 0).all()
    assert torch.isfinite(log_low).all() and torch.isfinite(log_high).all()
    # the paper's Lemma 2: u grows and l shrinks as pi_old(a|s) falls
    if p < q:
        assert log_high[0] >= log_high[1] - 1e-12
        assert log_low[0] <= log_low[1] + 1e-12


def test_delta_to_zero_gives_zero_bounds():
    lp = torch.tensor([0.01, 0.3, 0.9], dtype=torch.float64).log()
    z = torch.tensor([[0.0, 0.0], [1.0, -2.0], [5.0, 0.1]], dtype=torch.float64)
    previous = None
    for delta in (1e-2, 1e-4, 1e-6, 1e-8):
        width = torch.cat(
            [
                torch.stack(discrete_log_bounds(lp, delta)).abs(),
                torch.stack(gaussian_log_bounds(z, delta)).abs(),
            ],
            -1,
        ).max()
        if previous is not None:
            assert width < previous
        previous = width
    assert previous < 1e-2


# --------------------------------------------------------------------------- gaussian


def _z_cases(rng):
    cases = []
    for d in (1, 2, 3, 6, 11, 17, 21):
        cases.append(np.zeros(d))
        cases.append(np.full(d, 10.0))
        cases.append(np.eye(d)[0] * 10.0)
        for _ in range(3):
            cases.append(rng.uniform(-10, 10, d) * rng.uniform(0, 1, d))
    return cases


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 1e-3)])
def test_gaussian_matches_brentq_family(dtype, tol):
    rng = np.random.default_rng(0)
    for z in _z_cases(rng):
        for delta in (1e-4, 0.003, 0.03, 0.3):
            zt = torch.tensor(z, dtype=dtype)
            log_low, log_high = gaussian_log_bounds(zt[None], delta)
            ref_low, ref_high = gaussian_bounds_family(zt.double().numpy(), delta)
            assert log_low.dtype == dtype
            assert _rel(float(log_low[0]), ref_low) <= tol, (z, delta)
            assert _rel(float(log_high[0]), ref_high) <= tol, (z, delta)


@pytest.mark.parametrize("d", [1, 2, 3, 6, pytest.param(17, marks=pytest.mark.slow)])
def test_gaussian_is_optimal_against_slsqp(d):
    """The closed-form family is not assumed: SLSQP searches all diagonal Gaussians."""
    rng = np.random.default_rng(d)
    for scale, delta in ((0.5, 0.01), (1.5, 0.05), (3.0, 0.3)):
        z = rng.normal(size=d) * scale
        log_low, log_high = gaussian_log_bounds(torch.tensor(z)[None], delta)
        ref_low, ref_high = gaussian_bounds_slsqp(z, delta)
        assert _rel(float(log_high[0]), ref_high) < 1e-6
        assert _rel(float(log_low[0]), ref_low) < 1e-6


def test_gaussian_kl_at_bounds_equals_delta():
    rng = np.random.default_rng(1)
    z = torch.tensor(rng.normal(size=(64, 6)) * 2)
    delta = 0.04
    for tau in kl2clip._gaussian_roots(z * z, torch.full((64,), delta, dtype=z.dtype), 3):
        torch.testing.assert_close(
            gaussian_family_kl(tau, z), torch.full((64,), delta, dtype=z.dtype)
        )
        # and the KL of the new policy itself, computed independently
        for i in range(3):
            t = float(tau[i])
            zi = z[i].numpy()
            mu, log_sigma = t * zi, 0.5 * np.log((1 - t) * (1 + t * zi**2))
            assert abs(gaussian_kl(mu, log_sigma) - delta) < 1e-10


@pytest.mark.parametrize("delta", [1e-4, 0.05, 0.3])
def test_discrete_newton_converges_within_budget(delta, monkeypatch):
    """The discrete solver's fixed steps are enough: two fewer agree to 1e-9."""
    lp = torch.tensor(PS, dtype=torch.float64).log()
    full = discrete_log_bounds(lp, delta)
    monkeypatch.setattr(kl2clip, "_DISCRETE_NEWTON_STEPS", kl2clip._DISCRETE_NEWTON_STEPS - 2)
    for a, b in zip(full, discrete_log_bounds(lp, delta)):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=0)


def _hard_z(d: int, seed: int) -> torch.Tensor:
    """Whitened samples a policy draws, far tails up to 1e6, zeros, one large coordinate
    among tiny ones and equal coordinates: where each regime of the solver is slowest."""
    g = torch.Generator().manual_seed(seed)
    tails = torch.randn(600, d, generator=g, dtype=torch.float64)
    tails = tails * torch.logspace(-6, 6, 600, dtype=torch.float64).unsqueeze(-1)
    one_big = torch.zeros(40, d, dtype=torch.float64)
    one_big[:, 0] = torch.logspace(-8, 2, 40, dtype=torch.float64)
    equal = torch.ones(40, d, dtype=torch.float64) * torch.logspace(-3, 2, 40).unsqueeze(-1)
    return torch.cat([torch.randn(400, d, generator=g), tails, torch.zeros(2, d), one_big,
                      equal.double()])  # fmt: skip


@pytest.mark.parametrize("method", ["exact", "reference"])
def test_gaussian_steps_table(method):
    """Each row of the Newton-steps table reaches 1e-9 of the converged bound at its
    largest delta (the slowest) and inside it, for d from 1 to 100 (the reductions solve
    d = 1). Fails if a row's steps are cut or the solver converges more slowly."""
    table = kl2clip._REFERENCE_STEPS if method == "reference" else kl2clip._GAUSSIAN_STEPS
    roots = kl2clip._reverse_roots if method == "reference" else kl2clip._gaussian_roots
    ratio = (
        kl2clip._reverse_family_log_ratio
        if method == "reference"
        else kl2clip._gaussian_family_log_ratio
    )
    c = kl2clip._constants(torch.float64, "cpu")
    dims = (1,) if method == "reference" else (1, 3, 17, 100)
    for top, steps in table:
        for delta in (top, top / 3):
            for d in dims:
                z2 = _hard_z(d, seed=d).pow(2).clamp(max=1e12)
                dl = torch.tensor(delta, dtype=torch.float64)
                sides = z2.expand(2, *z2.shape)
                converged = ratio(roots(z2, dl, 60), sides, c)
                got = ratio(roots(z2, dl, steps), sides, c)
                err = ((got - converged).abs() / converged.abs()).max().item()
                assert err < 1e-9, (method, delta, d, steps, err)


def test_gaussian_start_is_fourth_order():
    """The solver's start inverts the KL series to fourth order in the odds: its error
    falls as delta^2 (the third-order start's as delta^(3/2), the second-order's as
    delta^(1/2)), on each side, for spread-out and for one-coordinate z. Fails if a
    coefficient of the series is off or a term is dropped."""
    c = kl2clip._constants(torch.float64, "cpu")
    z2 = _hard_z(6, seed=3)[:400].pow(2)
    z2 = torch.cat([z2, torch.tensor([[25.0, 0, 0, 0, 0, 0], [1e4, 1e-3, 0, 0, 0, 0]])])
    errors = []
    for delta in (1e-4, 1e-6):
        dl = torch.tensor(delta, dtype=torch.float64)
        root = kl2clip._gaussian_roots(z2, dl, 40)  # [2, n]
        p_low = z2.amax(-1).reciprocal().clamp(max=math.exp(2 * delta / 6 + 1) * 8)
        ends, _ = kl2clip._family_ends(p_low, c)
        eta = kl2clip._gaussian_start(z2, dl, ends, c.sides.view(2, 1, 1), c).squeeze(-1)
        odds = root.abs() / (ends.squeeze(-1) - root.abs())
        err = (eta - odds.log()).abs()
        # lower side, upper side, the one-coordinate rows
        errors.append(torch.stack([err[0].max(), err[1].max(), err[:, -2:].max()]))
    assert (errors[0] < 1e-7).all(), errors
    assert (errors[0] / errors[1] > 3000).all(), errors  # delta / 100 -> error / 10^4


def test_gaussian_bounds_do_not_depend_on_the_batch_layout():
    """Samples laid out as [T, B, d] get the bounds they get as [T * B, d] (a batch
    dimension is never read as the action dimension)."""
    z = _hard_z(6, seed=5)[:120].float()
    flat = gaussian_log_bounds(z, 0.02)
    folded = gaussian_log_bounds(z.view(4, 30, 6), 0.02)
    for a, b in zip(flat, folded):
        torch.testing.assert_close(b.reshape(-1), a, rtol=1e-6, atol=0)


def test_gaussian_start_in_float32():
    """Where the solver runs in float32 (Apple's MPS has no float64) the series start
    caps z^2 so that z^8 stays finite: the start is finite out to |z| = 1e6 and equal to
    the float64 start where no cap applies."""
    c32, c64 = kl2clip._constants(torch.float32, "cpu"), kl2clip._constants(torch.float64, "cpu")
    z2 = _hard_z(6, seed=9).pow(2).clamp(max=1e12)
    delta = torch.tensor(0.02)
    p_low = z2.amax(-1).reciprocal().clamp(max=math.exp(2 * 0.02 / 6 + 1) * 8)
    out = []
    for c, dtype in ((c32, torch.float32), (c64, torch.float64)):
        ends, _ = kl2clip._family_ends(p_low.to(dtype), c)
        sides = c.sides.view(2, 1, 1)
        out.append(kl2clip._gaussian_start(z2.to(dtype), delta.to(dtype), ends, sides, c))
    assert torch.isfinite(out[0]).all()
    small = z2.amax(-1) < 1e4
    torch.testing.assert_close(out[0][:, small].double(), out[1][:, small], rtol=1e-4, atol=1e-4)


def test_gaussian_bounds_are_accurate_for_large_delta():
    """Up to delta = 10 the bounds' KL equals delta (a wide trust region takes more
    steps, chosen from the delta); beyond it the bounds refuse, by name."""
    z = _hard_z(3, seed=7)
    for delta in (0.3, 2.0, 10.0):
        tau = kl2clip._gaussian_roots(
            z * z, torch.tensor(delta, dtype=torch.float64),
            next(n for top, n in kl2clip._GAUSSIAN_STEPS if delta <= top),
        )  # fmt: skip
        kl = gaussian_family_kl(tau, z)
        torch.testing.assert_close(kl, torch.full_like(kl, delta), rtol=1e-9, atol=0)
        low, high = gaussian_log_bounds(z, delta)
        assert torch.isfinite(low).all() and (low < 0).all() and (high > 0).all()
    with pytest.raises(ValueError, match="delta"):
        gaussian_log_bounds(z, 10.5)
    with pytest.raises(ValueError, match="delta"):
        gaussian_log_bounds(z, torch.tensor(10.5, dtype=torch.float64))
    with pytest.raises(ValueError, match="per action dimension"):
        gaussian_log_bounds(z, 40.0, "isotropic")


def test_gaussian_limits_and_dtypes():
    z = torch.zeros(5, 3)
    log_low, log_high = gaussian_log_bounds(z, 0.05)
    assert torch.isfinite(log_low).all() and torch.isfinite(log_high).all()
    big = torch.tensor([[1e4, 0.0], [-1e4, 1e4], [1e4, 3.0]])
    for t in gaussian_log_bounds(big, 0.05):
        assert torch.isfinite(t).all()
    for half in (torch.float16, torch.bfloat16):
        lo, hi = gaussian_log_bounds(torch.randn(7, 4).to(half), 0.05)
        assert lo.dtype == half and hi.dtype == half and lo.shape == (7,)
    # delta that broadcasts against the batch
    lo, hi = gaussian_log_bounds(torch.randn(4, 1, 3).expand(4, 2, 3), torch.tensor([0.01, 0.1]))
    assert lo.shape == (4, 2)
    assert (hi[:, 1] > hi[:, 0]).all()


@settings(max_examples=100, deadline=None)
@given(
    z=st.lists(st.floats(-10, 10), min_size=1, max_size=8),
    delta=st.floats(1e-4, 0.3),
    seed=st.integers(0, 2**16),
)
def test_gaussian_properties(z, delta, seed):
    zt = torch.tensor(z, dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(len(z), generator=g)
    signs = torch.randint(0, 2, (len(z),), generator=g).double() * 2 - 1
    batch = torch.stack([zt, zt[perm] * signs])
    log_low, log_high = gaussian_log_bounds(batch, delta)
    assert (log_low <= 0).all() and (log_high >= 0).all()
    # invariant to the sign and order of the components
    torch.testing.assert_close(log_low[0], log_low[1], rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(log_high[0], log_high[1], rtol=1e-9, atol=1e-12)
    # the isotropic reduction is never wider than the exact range
    iso_low, iso_high = gaussian_log_bounds(batch, delta, "isotropic")
    assert (iso_high <= log_high + 1e-9).all()
    assert (iso_low >= log_low - 1e-9).all()
    # equal |z_i|: the reduction is exact
    eq = zt.abs().mean().expand(len(z)) * signs
    lo_e, hi_e = gaussian_log_bounds(eq[None], delta)
    lo_i, hi_i = gaussian_log_bounds(eq[None], delta, "isotropic")
    torch.testing.assert_close(lo_e, lo_i, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(hi_e, hi_i, rtol=1e-9, atol=1e-12)


def test_gaussian_lemma_in_one_dimension():
    # farther from the mode = less likely under pi_old = wider range
    z = torch.linspace(0, 6, 61, dtype=torch.float64)[:, None]
    log_low, log_high = gaussian_log_bounds(z, 0.03)
    assert (log_high.diff() > 0).all()
    assert (log_low.diff() < 0).all()


def test_isotropic_equals_exact_in_one_dimension():
    z = torch.linspace(-8, 8, 33, dtype=torch.float64)[:, None]
    for a, b in zip(gaussian_log_bounds(z, 0.05), gaussian_log_bounds(z, 0.05, "isotropic")):
        torch.testing.assert_close(a, b)


def test_math_note_example_exact_beats_reduction():
    # kl2clip-math.md: d = 3 the reduction is much narrower than the exact range for an
    # action far out along one axis
    z = torch.tensor([[4.0, 0.0, 0.0]], dtype=torch.float64)
    _, exact = gaussian_log_bounds(z, 0.05)
    _, iso = gaussian_log_bounds(z, 0.05, "isotropic")
    assert exact.exp() > 1.5 * iso.exp()


# --------------------------------------------------------------------------- delta, truncation


def test_gaussian_delta_rules_match_the_mode():
    for d in (1, 3, 6, 17):
        for eps in (0.1, 0.2, 0.3):
            zero = torch.zeros(1, d, dtype=torch.float64)
            for method in ("exact", "isotropic"):
                up = gaussian_delta_from_epsilon(eps, d, "upper")
                _, log_high = gaussian_log_bounds(zero, up, method)
                log_low, _ = gaussian_log_bounds(zero, gaussian_delta_from_epsilon(eps, d, "lower"))
                assert abs(log_high.exp().item() - (1 + eps)) < 1e-9
                assert abs(log_low.exp().item() - (1 - eps)) < 1e-9
            # the released code's rule with its reverse-KL bounds: u(0) = 1 + eps exactly
            ref = gaussian_delta_from_epsilon(eps, d, rule="reference")
            log_low, log_high = gaussian_log_bounds(zero, ref, "reference")
            assert abs(log_high.exp().item() - (1 + eps)) < 1e-9
            assert 1 - eps < log_low.exp().item() < 1  # narrower than PPO below: ~0.84
            ref_low = gaussian_delta_from_epsilon(eps, d, "lower", rule="reference")
            log_low, _ = gaussian_log_bounds(zero, ref_low, "reference")
            assert abs(log_low.exp().item() - (1 - eps)) < 1e-9
    # the upper side is the default
    assert gaussian_delta_from_epsilon(0.2, 6) == gaussian_delta_from_epsilon(0.2, 6, "upper")
    # the released code's values (reference-code.md): eps = 0.2, d = 3, 6, 17
    assert round(gaussian_delta_from_epsilon(0.2, 3, rule="reference"), 6) == 0.010645
    assert round(gaussian_delta_from_epsilon(0.2, 6, rule="reference"), 6) == 0.005430
    assert round(gaussian_delta_from_epsilon(0.2, 17, rule="reference"), 6) == 0.001941
    # written out independently: L = -2 log(1.2)/d, delta = d(-L + e^L - 1)/2
    for d in (3, 6, 17):
        big_l = -2 * math.log(1.2) / d
        want = d * (-big_l + math.exp(big_l) - 1) / 2
        assert gaussian_delta_from_epsilon(0.2, d, rule="reference") == pytest.approx(want, 1e-12)
    # the consistent rule's figures: d = 1 upper 0.0377, lower 0.0431; d = 6 lower 0.0081
    assert round(gaussian_delta_from_epsilon(0.2, 1), 4) == 0.0377
    assert round(gaussian_delta_from_epsilon(0.2, 1, "lower"), 4) == 0.0431
    assert round(gaussian_delta_from_epsilon(0.2, 6, "lower"), 4) == 0.0081


def _reverse_kl_1d(m: float, log_v: float) -> float:
    # KL(N(m, v) || N(0, 1)), written out
    return 0.5 * (math.exp(log_v) + m * m - 1.0 - log_v)


def _log_ratio_1d(a: float, m: float, log_v: float) -> float:
    # log N(a; m, v) - log N(a; 0, 1)
    return -0.5 * log_v - (a - m) ** 2 / (2 * math.exp(log_v)) + a * a / 2


def _reference_bounds_scipy(a: float, budget: float) -> tuple[float, float]:
    """The released code's 1-D problem solved independently: for each side, SLSQP over
    (m, log v) of the log ratio at ``a`` subject to KL(new || old) <= budget, then polished
    by brentq on the active constraint along the optimiser's own direction."""
    out = []
    for sign in (-1.0, 1.0):
        best = None
        for x0 in ([0.0, 0.0], [sign * 0.1 * a, -sign * 0.05], [0.05, 0.05], [-0.05, -0.05]):
            res = optimize.minimize(
                lambda x, sign=sign: -sign * _log_ratio_1d(a, x[0], x[1]),
                np.array(x0),
                method="SLSQP",
                constraints=[{"type": "ineq", "fun": lambda x: budget - _reverse_kl_1d(*x)}],
                options={"ftol": 1e-15, "maxiter": 2000},
            )
            if _reverse_kl_1d(*res.x) <= budget * (1 + 1e-6):
                val = _log_ratio_1d(a, *res.x)
                if best is None or sign * val > sign * best[0]:
                    best = (val, res.x)
        # the optimum lies on the constraint: scale the optimiser's point onto it exactly
        x = best[1]
        s = optimize.brentq(lambda s, x=x: _reverse_kl_1d(*(s * x)) - budget, 0.5, 1.5, xtol=1e-15)
        out.append(_log_ratio_1d(a, *(s * x)))
    return out[0], out[1]


@pytest.mark.parametrize("d", [1, 3, 6, 17])
def test_reference_method_matches_an_independent_reverse_kl_solve(d):
    """method='reference': rho = ||z||/sqrt(d), budget delta/d, KL(new||old), ratio ** d."""
    rng = np.random.default_rng(d)
    delta = gaussian_delta_from_epsilon(0.2, d, rule="reference")
    zs = [np.zeros(d), np.full(d, 0.5), rng.normal(size=d), 3 * rng.normal(size=d)]
    zs.append(np.eye(d)[0] * 3.5 * math.sqrt(d))  # rho = 3.5
    z = torch.tensor(np.stack(zs))
    log_low, log_high = gaussian_log_bounds(z, delta, "reference")
    for i, zi in enumerate(zs):
        rho = float(np.linalg.norm(zi)) / math.sqrt(d)
        ref_low, ref_high = _reference_bounds_scipy(rho, delta / d)
        assert _rel(float(log_high[i]), d * ref_high) <= 1e-6, (d, rho)
        assert _rel(float(log_low[i]), d * ref_low) <= 1e-6, (d, rho)


@pytest.mark.parametrize("rho", [0.3, 1.0])
def test_reference_method_at_its_largest_delta(rho):
    """At delta / d = 0.18, the limit, the lower root lies nearest the family's pole
    (v = 0) and the budget is the widest: still the independent solve's bounds."""
    top = kl2clip._REFERENCE_MAX_DELTA_PER_DIM
    z = torch.tensor([[rho]], dtype=torch.float64)
    log_low, log_high = gaussian_log_bounds(z, top, "reference")
    ref_low, ref_high = _reference_bounds_scipy(rho, top)
    assert _rel(float(log_high[0]), ref_high) <= 1e-6
    assert _rel(float(log_low[0]), ref_low) <= 1e-6


def test_reference_method_against_the_released_code_figure():
    # reference-code.md: a = 3.5, budget 0.01 gives u = 2.928 (new||old) vs 3.125 (old||new)
    z = torch.tensor([[3.5]], dtype=torch.float64)
    assert round(gaussian_log_bounds(z, 0.01, "reference")[1].exp().item(), 3) == 2.928
    assert round(gaussian_log_bounds(z, 0.01, "isotropic")[1].exp().item(), 3) == 3.125
    # float32 in, float32 out, same answer to float32 precision
    _, hi32 = gaussian_log_bounds(z.float(), 0.01, "reference")
    assert hi32.dtype == torch.float32
    assert abs(hi32.exp().item() - 2.928) < 1e-3


def test_reference_method_is_isotropic_in_z_and_batched():
    torch.manual_seed(0)
    z = torch.randn(4, 7, 6, dtype=torch.float64)
    lo, hi = gaussian_log_bounds(z, 0.005, "reference")
    assert lo.shape == hi.shape == (4, 7)
    # only ||z|| matters: a rotated z gives the same bounds
    q, _ = torch.linalg.qr(torch.randn(6, 6, dtype=torch.float64))
    lo_r, hi_r = gaussian_log_bounds(z @ q, 0.005, "reference")
    torch.testing.assert_close(hi_r, hi)
    torch.testing.assert_close(lo_r, lo)
    # wider for less likely actions, never below 1 above / above 1 below
    radii = torch.linspace(0, 5, 50, dtype=torch.float64)[:, None] * torch.ones(1, 6)
    lo, hi = gaussian_log_bounds(radii, 0.005, "reference")
    assert bool((hi.diff() > 0).all()) and bool((lo.diff() < 0).all())
    assert bool((hi >= 0).all()) and bool((lo <= 0).all())


def test_discrete_delta_rule_never_narrower_than_ppo():
    torch.manual_seed(0)
    lp = torch.rand(2048).clamp(1e-6, 1).log().double()
    adv = torch.randn(2048).double()
    eps = 0.2
    delta = discrete_delta_from_epsilon(lp, adv, eps)
    log_low, log_high = discrete_log_bounds(lp, delta)
    usable = lp + math.log1p(eps) < 0
    assert (log_high[usable & (adv > 0)] >= math.log1p(eps) - 1e-9).all()
    assert (log_low[adv < 0] <= math.log1p(-eps) + 1e-9).all()
    # the maximiser hits PPO's range exactly
    assert torch.isclose(
        log_high[usable & (adv > 0)].min(), torch.tensor(math.log1p(eps)).double()
    ) or torch.isclose(log_low[adv < 0].max(), torch.tensor(math.log1p(-eps)).double())
    # degenerate batch: no usable sample gives delta 0, an empty range, and PPO's range
    zero = discrete_delta_from_epsilon(torch.zeros(4), torch.zeros(4), eps)
    assert zero.item() == 0.0
    low, high = truncate_log_bounds(*discrete_log_bounds(torch.full((4,), -0.5), zero), eps)
    torch.testing.assert_close(high.exp(), torch.full((4,), 1 + eps))
    torch.testing.assert_close(low.exp(), torch.full((4,), 1 - eps))


@pytest.mark.parametrize("method", ["exact", "isotropic", "reference"])
def test_epsilon_to_zero_collapses_the_range(method):
    """ClipPPOLoss's annealed eps reaching 0: delta -> 0 and the range -> PPO's [1, 1]."""
    z = torch.randn(16, 6, dtype=torch.float64)
    lp = -torch.rand(16, dtype=torch.float64)
    rule = "reference" if method == "reference" else "consistent"
    prev = None
    for eps in (0.2, 1e-2, 1e-4, 1e-6, 0.0):
        eps_t = torch.tensor(eps, dtype=torch.float64)
        delta = gaussian_delta_from_epsilon(eps_t, 6, rule=rule)
        assert isinstance(delta, torch.Tensor) and delta.item() >= 0
        assert delta.item() == pytest.approx(gaussian_delta_from_epsilon(eps, 6, rule=rule))
        lo, hi = gaussian_log_bounds(z, delta, method)
        width = (hi - lo).max().item()
        assert math.isfinite(width) and (prev is None or width < prev)
        prev = width
        d_lo, d_hi = discrete_log_bounds(lp, discrete_delta_from_epsilon(lp, -lp, eps_t))
        assert torch.isfinite(d_lo).all() and torch.isfinite(d_hi).all()
    assert prev == 0.0  # eps = 0 exactly: the empty range
    assert (d_lo == 0).all() and (d_hi == 0).all()
    # and continuously: at tiny delta the bounds follow their sqrt(delta) asymptote
    a = gaussian_log_bounds(z, 1e-12, method)[1]
    b = gaussian_log_bounds(z, 1e-16, method)[1]
    torch.testing.assert_close(a / 1e-6, b / 1e-8, rtol=1e-4, atol=0)


def test_truncation():
    log_low, log_high = truncate_log_bounds(
        torch.tensor([-0.01, -1.0]), torch.tensor([0.01, 1.0]), 0.2
    )
    torch.testing.assert_close(log_low, torch.tensor([math.log(0.8), -1.0]))
    torch.testing.assert_close(log_high, torch.tensor([math.log(1.2), 1.0]))


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("delta", [0.0, -0.1, math.nan, math.inf, "a", torch.tensor([0.1, -1.0])])
def test_bad_delta(delta):
    with pytest.raises(ValueError, match="delta"):
        discrete_log_bounds(torch.tensor([-0.5, -0.1]), delta)
    with pytest.raises(ValueError, match="delta"):
        gaussian_log_bounds(torch.zeros(2, 3), delta)


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="log_prob"):
        discrete_log_bounds(torch.tensor([0.1]), 0.1)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError, match="log_prob"):
            discrete_log_bounds(torch.tensor([bad]), 0.1)
        with pytest.raises(ValueError, match="z"):
            gaussian_log_bounds(torch.tensor([[bad, 0.0]]), 0.1)
    with pytest.raises(ValueError, match="z"):
        gaussian_log_bounds(torch.tensor(1.0), 0.1)
    with pytest.raises(ValueError, match="z"):
        gaussian_log_bounds(torch.zeros(3, 0), 0.1)
    with pytest.raises(ValueError, match="method"):
        gaussian_log_bounds(torch.zeros(3, 2), 0.1, "iso")
    with pytest.raises(ValueError, match="log_prob"):
        discrete_log_bounds(torch.tensor([1]), 0.1)
    with pytest.raises(ValueError, match="clip_epsilon"):
        gaussian_delta_from_epsilon(1.5, 3)
    with pytest.raises(ValueError, match="action_dim"):
        gaussian_delta_from_epsilon(0.2, 0)
    with pytest.raises(ValueError, match="side"):
        gaussian_delta_from_epsilon(0.2, 2, side="both")


class _NoHostSync(TorchDispatchMode):
    """Raises on any read of a tensor's value by the host (``.item()``, ``bool()``,
    ``float()``, ``.tolist()``): they all dispatch ``aten._local_scalar_dense``."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in (torch.ops.aten._local_scalar_dense.default, torch.ops.aten.item.default):
            raise AssertionError(f"host synchronisation: {func}")
        return func(*args, **(kwargs or {}))


def test_no_host_sync_without_validation(monkeypatch):
    """With validate=False the hot path never reads a tensor on the host where a read
    would wait (an accelerator, a compiled graph: the fixed step counts, as here with
    STOP_WHEN_SETTLED off; on the CPU the solvers read to stop early)."""
    monkeypatch.setattr(kl2clip, "STOP_WHEN_SETTLED", False)
    lp = torch.rand(16).clamp_min(1e-4).log()
    z = torch.randn(16, 6)
    delta = torch.tensor(0.02)
    with _NoHostSync():
        discrete_log_bounds(lp, 0.02, validate=False)
        discrete_log_bounds(lp, delta, validate=False)
        for method in ("exact", "isotropic", "reference"):
            gaussian_log_bounds(z, 0.02, method, validate=False)
        truncate_log_bounds(*gaussian_log_bounds(z, delta, validate=False), torch.tensor(0.2))
    # and the guard does catch one: validation reads the inputs
    with pytest.raises(AssertionError, match="host synchronisation"), _NoHostSync():
        gaussian_log_bounds(z, 0.02, validate=True)


def test_nan_and_out_of_range_inputs_are_never_silent():
    """Issue 13's library findings: NaN stays NaN or raises, bad eps raises by name."""
    nan = torch.tensor(math.nan)
    assert torch.isnan(bernoulli_kl(nan, torch.tensor(-0.1)))
    assert torch.isnan(bernoulli_kl(torch.tensor(-0.1), nan))
    lp = torch.tensor([-0.5, math.nan, -0.2])
    adv = torch.tensor([1.0, 1.0, -1.0])
    assert torch.isnan(discrete_delta_from_epsilon(lp, adv, 0.2))
    assert torch.isnan(discrete_delta_from_epsilon(lp.nan_to_num(-0.3), adv * math.nan, 0.2))
    # per run: only the broken row's delta is NaN
    rows = discrete_delta_from_epsilon(
        torch.stack([lp.nan_to_num(-0.3), lp]), torch.stack([adv, adv]), 0.2, dim=-1
    )
    assert torch.isfinite(rows[0]).all() and torch.isnan(rows[1]).all()
    with pytest.raises(ValueError, match="delta"):
        discrete_log_bounds(lp.nan_to_num(-0.3), discrete_delta_from_epsilon(lp, adv, 0.2))
    for eps in (1.5, -0.2, 1.0, True):
        with pytest.raises(ValueError, match="clip_epsilon"):
            truncate_log_bounds(torch.zeros(2), torch.zeros(2), eps)
    with pytest.raises(ValueError, match="clip_epsilon"):
        truncate_log_bounds(torch.zeros(2), torch.zeros(2), torch.tensor([0.1, 0.2]))
    with pytest.raises(ValueError, match="shape"):
        truncate_log_bounds(torch.zeros(2), torch.zeros(3), 0.2)


@pytest.mark.parametrize("method", ["exact", "isotropic"])
def test_the_newton_steps_never_leave_the_family_domain(method):
    """Large deltas and far tails make plain Newton overshoot past the family's pole
    (NaN); the safeguard bisects inside the bracket instead."""
    torch.manual_seed(0)
    z = torch.cat([torch.randn(500, 3) * s for s in (0.1, 1.0, 5.0, 30.0)]).double()
    for delta in (0.001, 0.3, 2.0):
        low, high = gaussian_log_bounds(z, delta, method)
        assert torch.isfinite(low).all() and torch.isfinite(high).all(), delta
        assert (low < 0).all() and (high > 0).all()


class _CountOps(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops += 1
        return func(*args, **(kwargs or {}))


def test_delta_max_reaches_the_solver():
    # the public function passes delta_max on: fewer Newton steps, the same bounds
    z = _hard_z(6, seed=3)
    delta = torch.tensor(0.0054, dtype=torch.float64)
    counts = []
    for delta_max in (None, 0.01):
        with _CountOps() as mode:
            gaussian_log_bounds(z, delta, delta_max=delta_max, validate=False)
        counts.append(mode.ops)
    assert counts[1] < counts[0]


def test_too_big_delta_says_per_dimension_only_for_the_reductions():
    z = torch.zeros(4, 2, dtype=torch.float64)
    big = kl2clip._MAX_GAUSSIAN_DELTA
    start = rf"^delta must be at most {big} for the Gaussian bounds, got"
    with pytest.raises(ValueError, match=start + " 15.0: "):
        gaussian_log_bounds(z, big * 1.5)
    with pytest.raises(ValueError, match=start + r" tensor\(15\."):
        gaussian_log_bounds(z, torch.tensor(big * 1.5, dtype=torch.float64))
    with pytest.raises(
        ValueError,
        match=rf"^delta per action dimension \(delta / d\) must be at most {big} for the",
    ):
        gaussian_log_bounds(z, big * 2.5, "isotropic")


def test_discrete_bounds_below_the_solver_floor_are_scaled():
    # below _MIN_DELTA the bounds are solved at it and scaled by sqrt(delta / floor): right
    # to O(sqrt(floor)) relative; a float32 floor (1e-6) there would be off by 1e-3
    delta = 1e-11
    p = torch.tensor([0.3, 0.9], dtype=torch.float64)
    log_low, log_high = discrete_log_bounds(p.log(), delta)
    for k in range(2):
        pk = float(p[k])
        lp = torch.tensor(math.log(pk), dtype=torch.float64)

        def g(x, lp=lp):
            return float(bernoulli_kl(lp, lp + math.log(x))) - delta

        lo = optimize.brentq(g, 1 - 1e-3, 1 - 1e-12, xtol=1e-300, rtol=1e-15)
        hi = optimize.brentq(g, 1 + 1e-12, 1 + 1e-3, xtol=1e-300, rtol=1e-15)
        assert _rel(float(log_low[k]), math.log(lo)) < 1e-4
        assert _rel(float(log_high[k]), math.log(hi)) < 1e-4


def test_gaussian_family_kl_keeps_the_batch_shape():
    tau = torch.full((2, 3), 0.1, dtype=torch.float64)
    z = torch.randn(2, 3, 4, dtype=torch.float64)
    kl = gaussian_family_kl(tau, z)
    assert kl.shape == (2, 3)
    torch.testing.assert_close(kl[1, 2], gaussian_family_kl(tau[1, 2:], z[1, 2:])[0])


def test_a_tensor_epsilon_gives_the_number_s_results():
    # a schedule's float32 buffer: its value taken to float64 before the logarithms, each
    # side its own, as the same number would give
    e = torch.tensor(0.2)
    for side in ("upper", "lower"):
        for rule in ("consistent", "reference"):
            got = gaussian_delta_from_epsilon(e, 3, side=side, rule=rule)
            want = gaussian_delta_from_epsilon(float(e), 3, side=side, rule=rule)
            assert got.dtype == torch.float64
            assert float(got) == pytest.approx(want, rel=1e-13)
    low = torch.full((3,), -0.01, dtype=torch.float64)
    for eps in (e, float(e), 0.2):
        lo, hi = truncate_log_bounds(low, -low, eps)
        e64 = torch.tensor(float(eps), dtype=torch.float64)  # as float64 rounds it
        assert (lo == torch.log1p(-e64)).all() and (hi == torch.log1p(e64)).all()
    with pytest.raises(ValueError, match=r"^action_dim must be a positive integer, got True"):
        gaussian_delta_from_epsilon(0.2, True)
    with pytest.raises(ValueError, match=r"^rule must be one of"):
        gaussian_delta_from_epsilon(0.2, 3, rule="released")


def test_gaussian_input_checks_at_their_limits():
    with pytest.raises(ValueError, match=r"^z holds NaN or infinite entries"):
        gaussian_log_bounds(torch.tensor([[math.nan, 0.0]]), 0.1)
    # one sample without a batch dimension, and empty batches in any position
    low, high = gaussian_log_bounds(torch.tensor([1.0, -2.0], dtype=torch.float64), 0.05)
    want = gaussian_log_bounds(torch.tensor([[1.0, -2.0]], dtype=torch.float64), 0.05)
    assert low.shape == () and float(high) == float(want[1][0])
    for shape in ((0, 3), (2, 0, 3)):
        low, high = gaussian_log_bounds(torch.zeros(shape), 0.05)
        assert low.shape == shape[:-1] and high.shape == shape[:-1]
    # whitened distances beyond _MAX_ABS_Z count as it, on either side
    far = kl2clip._MAX_ABS_Z
    z = torch.tensor([[1e12, 1.0], [-1e12, 1.0], [far, 1.0]], dtype=torch.float64)
    low, high = gaussian_log_bounds(z, 0.05)
    assert torch.isfinite(low).all() and torch.isfinite(high).all()
    assert (low == low[2]).all() and (high == high[2]).all()


@pytest.mark.parametrize("method", ["exact", "isotropic", "reference"])
def test_gaussian_bounds_of_any_batch_layout_and_delta_shape(method):
    torch.manual_seed(0)
    z = torch.randn(2, 3, 4, dtype=torch.float64)
    flat = z.reshape(6, 4)
    for delta in (0.02, 1e-12):  # 1e-12: below the solver's floor, scaled
        got = gaussian_log_bounds(z, delta, method)
        for a, b in zip(got, gaussian_log_bounds(flat, delta, method)):
            assert a.shape == (2, 3)
            torch.testing.assert_close(a.reshape(6), b, rtol=1e-12, atol=0)
    # a delta per sample, and one that broadcasts the batch
    deltas = torch.linspace(0.001, 0.03, 6, dtype=torch.float64)
    got = gaussian_log_bounds(flat, deltas, method)
    for k in range(6):
        one = gaussian_log_bounds(flat[k : k + 1], float(deltas[k]), method)
        torch.testing.assert_close(got[1][k : k + 1], one[1], rtol=1e-9, atol=0)
        torch.testing.assert_close(got[0][k : k + 1], one[0], rtol=1e-9, atol=0)
    wide = gaussian_log_bounds(flat[:1], deltas, method)
    assert wide[0].shape == (6,)
    torch.testing.assert_close(
        wide[1], gaussian_log_bounds(flat[:1].expand(6, 4), deltas, method)[1]
    )


def test_reference_method_refuses_a_delta_beyond_its_limit():
    top = kl2clip._REFERENCE_MAX_DELTA_PER_DIM
    z = torch.randn(5, 2, dtype=torch.float64)
    gaussian_log_bounds(z, top * 2, "reference")  # exactly at the limit, per dimension
    gaussian_log_bounds(z, torch.tensor(top * 2, dtype=torch.float64), "reference")
    gaussian_log_bounds(z, 0.3, "reference")  # 0.15 per dimension
    msg = rf"^delta / action_dim must be at most {top} for method='reference' \(got delta"
    for delta in (top * 2.02, torch.tensor([0.01, top * 2.02], dtype=torch.float64)):
        with pytest.raises(ValueError, match=msg):
            gaussian_log_bounds(z[:2], delta, "reference")
    gaussian_log_bounds(z, top * 2.02, "exact")  # the limit is the reference method's only
    with _NoHostSync():  # unchecked without validation, and never read on the host
        gaussian_log_bounds(z, torch.tensor(0.02, dtype=torch.float64), "reference", validate=False)


def test_the_solver_gets_the_steps_and_host_delta_it_should(monkeypatch):
    # white-box: the speed paths (steps from the table, the pole cap from a host number)
    # must pick what a number delta would pick, or the bounds lose accuracy or time
    seen = []
    roots = kl2clip._gaussian_roots

    def spy(z2, delta, steps, host_delta=None):
        seen.append((steps, host_delta))
        return roots(z2, delta, steps, host_delta)

    monkeypatch.setattr(kl2clip, "_gaussian_roots", spy)
    z = torch.randn(8, 6, dtype=torch.float64)
    table = kl2clip._GAUSSIAN_STEPS

    def picked(delta, method="exact", **kw):
        seen.clear()
        gaussian_log_bounds(z, delta, method, **kw)
        return seen[0]

    for top, n in table:
        assert picked(top) == (n, top)  # a number at a row's limit takes that row
        t = torch.tensor(top / 2, dtype=torch.float64)
        assert picked(t, delta_max=top) == (n, None)
    assert picked(torch.tensor(0.01, dtype=torch.float64)) == (table[-1][1], None)
    assert picked(torch.tensor(0.01, dtype=torch.float64), delta_max=50.0) == (table[-1][1], None)
    assert picked(1e-12) == (table[0][1], None)  # below the floor: solved at it, scaled
    # the reductions solve for delta / d
    assert picked(15.0, "isotropic") == (7, 2.5)
    assert picked(torch.tensor(0.1, dtype=torch.float64), "isotropic", delta_max=0.24)[0] == 2
    top, n = table[-1]
    assert picked(torch.tensor(top, dtype=torch.float64)) == (n, None)  # the limit passes


def test_delta_and_input_types_are_checked_by_name():
    z = torch.randn(4, 3, dtype=torch.float64)
    # integer tensors are deltas too; a float32 one is solved in z's float64
    want = gaussian_log_bounds(z, 1.0)
    for delta in (torch.tensor(1), torch.tensor(1, dtype=torch.int32)):
        for a, b in zip(gaussian_log_bounds(z, delta), want):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=0)
    d32 = torch.tensor(0.0123)
    for a, b in zip(gaussian_log_bounds(z, d32), gaussian_log_bounds(z, float(d32))):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match=r"^delta must be a real tensor, got dtype torch.bool"):
        gaussian_log_bounds(z, torch.tensor(True))
    with pytest.raises(
        ValueError,
        match=r"^delta must be non-negative and finite everywhere; got a tensor with negative "
        r"or non-finite entries\.$",
    ):
        gaussian_log_bounds(z, torch.tensor([0.1, -0.1, 0.1, 0.1], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"^z must be a torch.Tensor, got ndarray\.$"):
        gaussian_log_bounds(np.zeros((2, 3)), 0.1)


def test_outputs_stay_on_the_inputs_device():
    # the "meta" device computes shapes without values (validation reads values: off):
    # an input the functions move to the computation's device must end up there, and
    # every output on it (tensors left on the CPU would not mix with non-scalar ones)
    meta = torch.device("meta")
    z = torch.empty(4, 3, device=meta)
    for method in ("exact", "isotropic", "reference"):
        for delta in (0.02, torch.full((4,), 0.02)):  # a per-sample delta from the CPU
            for out in gaussian_log_bounds(z, delta, method, validate=False):
                assert out.device == meta and out.shape == (4,) and out.dtype == z.dtype
    lp = torch.empty(5, device=meta)
    assert discrete_log_bounds(lp, torch.full((5,), 0.02), validate=False)[1].device == meta
    for eps in (0.2, torch.tensor(0.2, device=meta)):
        delta = discrete_delta_from_epsilon(lp, torch.randn(5), eps)  # advantage on the CPU
        assert delta.device == meta and delta.dtype == lp.dtype
    delta = discrete_delta_from_epsilon(lp.view(1, 5), torch.randn(1, 5), 0.2, dim=-1)
    assert delta.device == meta and delta.shape == (1, 1)
    assert gaussian_delta_from_epsilon(torch.tensor(0.2, device=meta), 3).device == meta
    for eps in (0.2, torch.tensor(0.2, device=meta)):
        for out in truncate_log_bounds(
            torch.empty(4, device=meta), torch.empty(4, device=meta), eps
        ):
            assert out.device == meta


def test_the_constants_cache_holds_each_dtype_and_device_apart():
    # white-box: the solver's 0-d constants and start coefficients are built once per
    # (dtype, device) and per (d, ndim); a cache that mixed them would round float64
    # work to float32 constants (-4/3) or put constants on the wrong device
    kl2clip._CONSTANTS.clear()
    c64 = kl2clip._constants(torch.float64, "cpu")
    assert kl2clip._constants(torch.float64, torch.device("cpu")) is c64
    c32 = kl2clip._constants(torch.float32, "cpu")
    cmeta = kl2clip._constants(torch.float32, "meta")
    assert c32 is not c64 and cmeta is not c32 and cmeta.one.device.type == "meta"
    for c, dtype in ((c64, torch.float64), (c32, torch.float32)):
        assert (c.one.dtype, c.half.dtype, c.two.dtype, c.four.dtype, c.sides.dtype) == (dtype,) * 5
        assert (float(c.one), float(c.half), float(c.two), float(c.four)) == (1.0, 0.5, 2.0, 4.0)
        assert c.sides.tolist() == [-1.0, 1.0] and c.tiny == torch.finfo(dtype).tiny
    offsets, signs = c64.start_coefficients(6, 2)
    assert signs.shape == offsets.shape == (4, 1, 1) and signs.dtype == torch.float64
    assert signs.flatten().tolist() == [1.0, -4 / 3, 1.5, -1.6]
    assert offsets.flatten().tolist() == [6.0, 6 * 4 / 3, 9.0, 6 * 1.6]
    assert c64.start_coefficients(6, 2)[0] is offsets  # cached
    assert c64.start_coefficients(3, 1)[0].shape == (4, 1)
    assert cmeta.start_coefficients(2, 1)[1].device.type == "meta"
    # and the bounds computed from a cleared cache are the bounds
    z = _hard_z(3, seed=0)
    want = gaussian_log_bounds(z, 0.02)
    kl2clip._CONSTANTS.clear()
    for a, b in zip(gaussian_log_bounds(z, 0.02), want):
        assert torch.equal(a, b)


def test_the_family_log_ratio_is_the_identity_s_at_the_roots():
    """_gaussian_family_log_ratio (the explicit formula, for tests and the benchmark)
    and _gaussian_root_log_ratio (the identity the solver uses) agree at the roots."""
    c = kl2clip._constants(torch.float64, "cpu")
    for d in (1, 3, 17):
        z2 = _hard_z(d, seed=d).pow(2).clamp(max=1e8)
        for delta in (0.001, 0.05, 2.0):
            dl = torch.tensor(delta, dtype=torch.float64)
            tau = kl2clip._gaussian_roots(z2, dl, 60)
            explicit = kl2clip._gaussian_family_log_ratio(tau, z2, c)
            identity = kl2clip._gaussian_root_log_ratio(tau, z2, dl, c)
            torch.testing.assert_close(explicit, identity, rtol=1e-9, atol=1e-12)
        zero = torch.zeros(2, z2.shape[0], dtype=torch.float64)
        assert (kl2clip._gaussian_family_log_ratio(zero, z2, c) == 0).all()
        # d is the last axis whatever the batch layout
        z2_3d, tau_3d = z2[:1080].reshape(2, 540, d), tau[:, :1080].reshape(2, 2, 540)
        torch.testing.assert_close(
            kl2clip._gaussian_family_log_ratio(tau_3d, z2_3d, c),
            explicit[:, :1080].reshape(2, 2, 540),
        )


def test_a_tensor_delta_takes_the_steps_of_its_known_bound():
    """A tensor delta (a compiled graph's, an accelerator's) cannot be read for the
    Newton steps: ``delta_max`` picks them, and the epsilon rule's bound holds for every
    eps < 1 on the upper side (none on the lower side, which grows without bound)."""
    from torchrl_trgppo.bounds import gaussian_auto_delta, gaussian_auto_delta_max

    z = _hard_z(6, seed=3)
    for d in (1, 3, 6, 17):
        bound = gaussian_auto_delta_max(d, "exact")
        for eps in np.linspace(0.0, 0.999, 50):
            assert gaussian_auto_delta(float(eps), d, "exact") <= bound
    assert gaussian_auto_delta_max(6, "exact", "lower") is None
    delta = 0.0054
    want = gaussian_log_bounds(z, delta)
    for delta_max in (None, gaussian_auto_delta_max(6, "exact"), 0.01):
        got = gaussian_log_bounds(z, torch.tensor(delta, dtype=torch.float64), delta_max=delta_max)
        for a, b in zip(got, want):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=0)


@pytest.mark.parametrize("delta", [1e-10, 1e-4, 0.02, 0.5, 5.0])
def test_discrete_bounds_stopping_early_give_the_fixed_steps_values(monkeypatch, delta):
    """On the CPU the discrete solver stops once the quadratic model puts its error
    below the result's rounding (kl2clip.converged): the fixed six steps' bounds to
    1e-10 in float64 and to float32's rounding in float32, from p = 1e-300 to 1 - 1e-15.
    Fails if it stops before it has converged."""
    lp = torch.cat([
        -torch.logspace(-15, math.log10(690.0), 200, dtype=torch.float64),
        torch.tensor([0.0, -1e-300], dtype=torch.float64),
    ])  # fmt: skip
    out = {}
    for stop in (True, False):
        monkeypatch.setattr(kl2clip, "STOP_WHEN_SETTLED", stop)
        out[stop] = [torch.stack(discrete_log_bounds(x, delta)) for x in (lp, lp.float())]
    torch.testing.assert_close(out[True][0], out[False][0], rtol=1e-10, atol=1e-300)
    torch.testing.assert_close(out[True][1], out[False][1], rtol=2.4e-7, atol=1e-38)
