"""Independent float64 references for the KL-to-clip math (scipy, test-only).

Nothing here reuses the package's formulas: the discrete roots are found by brentq on the
Bernoulli KL written directly, and the Gaussian bounds by SLSQP over the new policy's
(mean, log-std) in every dimension, or by brentq along the closed-form family.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy import optimize


def _bern_kl_from_logs(log_p: float, log_q: float) -> float:
    p = math.exp(log_p)
    one_m_p = -math.expm1(log_p)
    one_m_q = -math.expm1(log_q)
    out = p * (log_p - log_q)
    if one_m_p > 0:
        out += one_m_p * (math.log(one_m_p) - math.log(one_m_q))
    return out


def discrete_bounds_ref(p: float, delta: float) -> tuple[float, float]:
    """(log l, log u) by brentq: lower root in y = log(q/p), upper in t = log((1-q)/(1-p))."""
    log_p = math.log(p)

    def f_low(y):
        return _bern_kl_from_logs(log_p, log_p + y) - delta

    left = -1.0
    while f_low(left) < 0:
        left *= 2.0
    y_low = optimize.brentq(
        f_low, left, 0.0, xtol=1e-300, rtol=4 * np.finfo(float).eps, maxiter=2000
    )
    if p == 1.0:
        return y_low, 0.0
    one_m_p = -math.expm1(log_p)

    def f_up(t):
        # q = 1 - (1-p) e^t  (t < 0 means q > p)
        log_q = math.log1p(-one_m_p * math.exp(t))
        p_ = p
        return p_ * (log_p - log_q) + one_m_p * (-t) - delta

    left = -1.0
    while f_up(left) < 0:
        left *= 2.0
    t_up = optimize.brentq(f_up, left, 0.0, xtol=1e-300, rtol=4 * np.finfo(float).eps, maxiter=2000)
    log_q = math.log1p(-one_m_p * math.exp(t_up))
    return y_low, log_q - log_p


def gaussian_kl(mu: np.ndarray, log_sigma: np.ndarray) -> float:
    """KL(N(0, I) || N(mu, diag(sigma^2)))."""
    var = np.exp(2 * log_sigma)
    return float(np.sum(log_sigma + (1 + mu**2) / (2 * var) - 0.5))


def gaussian_log_ratio(z: np.ndarray, mu: np.ndarray, log_sigma: np.ndarray) -> float:
    """log N(z; mu, sigma) - log N(z; 0, I)."""
    return float(np.sum(-log_sigma - (z - mu) ** 2 / (2 * np.exp(2 * log_sigma)) + z**2 / 2))


def gaussian_bounds_slsqp(z: np.ndarray, delta: float, restarts: int = 6, seed: int = 0):
    """(log l, log u) by SLSQP over (mu, log sigma) with KL <= delta, best of restarts."""
    rng = np.random.default_rng(seed)
    d = z.shape[0]
    out = []
    for sign in (-1.0, 1.0):
        best = None
        for k in range(restarts):
            x0 = np.zeros(2 * d) if k == 0 else rng.normal(0, 0.05, 2 * d)
            res = optimize.minimize(
                lambda x, sign=sign: -sign * gaussian_log_ratio(z, x[:d], x[d:]),
                x0,
                method="SLSQP",
                constraints=[{"type": "ineq", "fun": lambda x: delta - gaussian_kl(x[:d], x[d:])}],
                options={"ftol": 1e-15, "maxiter": 1000},
            )
            val = gaussian_log_ratio(z, res.x[:d], res.x[d:])
            feasible = gaussian_kl(res.x[:d], res.x[d:]) <= delta * (1 + 1e-6)
            if feasible and (best is None or sign * val > sign * best):
                best = val
        out.append(best)
    return out[0], out[1]


def gaussian_bounds_family(z: np.ndarray, delta: float) -> tuple[float, float]:
    """(log l, log u) by brentq along the family mu = tau z, sigma^2 = (1-tau)(1+tau z^2)."""
    z2 = z.astype(np.float64) ** 2

    def kl(tau):
        s = (1 - tau) * (1 + tau * z2)
        return float(np.sum(0.5 * (np.log(s) + (1 + tau**2 * z2) / s - 1)))

    def log_r(tau):
        mu = tau * z
        log_sigma = 0.5 * (np.log1p(-tau) + np.log1p(tau * z2))
        return gaussian_log_ratio(z, mu, log_sigma)

    t_up = optimize.brentq(
        lambda t: kl(t) - delta, 0.0, 1.0 - 1e-16, xtol=1e-300, rtol=1e-15, maxiter=5000
    )
    m = float(z2.max())
    left = -1.0 / m * (1 - 1e-16) if m > 0 else -1.0
    while m == 0 and kl(left) < delta:
        left *= 2.0
    t_low = optimize.brentq(
        lambda t: kl(t) - delta, left, 0.0, xtol=1e-300, rtol=1e-15, maxiter=5000
    )
    return log_r(t_low), log_r(t_up)


def _log_softmax(x: np.ndarray) -> np.ndarray:
    m = x.max()
    return x - m - math.log(np.exp(x - m).sum())


def composite_bounds_slsqp(
    z: np.ndarray, probs: list, taken: list, delta: float, restarts: int = 4, seed: int = 0
):
    """(log l, log u) of a composite policy by SLSQP over every head's own parameters.

    Gaussian coordinates ``z`` (old N(0, 1) each, new (mu, log sigma)) and categorical
    heads (old probabilities ``probs[h]``, new logits, the action ``taken[h]``); the
    joint log ratio maximised/minimised subject to the summed KL <= delta. No family,
    no multiplier: the problem as the issue states it."""
    d = z.shape[0]
    sizes = [len(p) for p in probs]
    old_logits = [np.log(np.asarray(p, dtype=np.float64)) for p in probs]

    def split(x):
        out, k = [], 2 * d
        for size in sizes:
            out.append(x[k : k + size])
            k += size
        return x[:d], x[d : 2 * d], out

    def kl(x):
        mu, log_sigma, logits = split(x)
        total = gaussian_kl(mu, log_sigma) if d else 0.0
        for old, new in zip(old_logits, logits):
            p = np.exp(old)
            total += float(np.sum(p * (old - _log_softmax(new))))
        return total

    def log_r(x):
        mu, log_sigma, logits = split(x)
        total = gaussian_log_ratio(z, mu, log_sigma) if d else 0.0
        for old, new, j in zip(old_logits, logits, taken):
            total += float(_log_softmax(new)[j] - old[j])
        return total

    x_old = np.concatenate([np.zeros(2 * d), *old_logits])
    return bounds_slsqp(
        log_r, kl, x_old, delta, restarts, seed, noise=0.05, ftol=1e-14, maxiter=2000,
        slack=1e-6,
    )  # fmt: skip


# --------------------------------------------------------------------------------------
# Exponential families beyond the Gaussian and the categorical (issue 36): the problem
# over each family's own parameters (their logs), with the closed-form KLs written here
# from scipy.special, not from the package's segment.
# --------------------------------------------------------------------------------------


def _special():
    from scipy import special

    return special


def dirichlet_log_density(alpha: np.ndarray, x: np.ndarray) -> float:
    sp = _special()
    return float(
        sp.gammaln(alpha.sum()) - sp.gammaln(alpha).sum() + ((alpha - 1) * np.log(x)).sum()
    )


def dirichlet_kl(alpha: np.ndarray, beta: np.ndarray) -> float:
    """KL(Dir(alpha) || Dir(beta))."""
    sp = _special()
    a0 = alpha.sum()
    return float(
        sp.gammaln(a0) - sp.gammaln(alpha).sum() - sp.gammaln(beta.sum()) + sp.gammaln(beta).sum()
        + ((alpha - beta) * (sp.digamma(alpha) - sp.digamma(a0))).sum()
    )  # fmt: skip


def gamma_log_density(k: float, b: float, x: float) -> float:
    sp = _special()
    return float(k * math.log(b) - sp.gammaln(k) + (k - 1) * math.log(x) - b * x)


def gamma_kl(k: float, b: float, k2: float, b2: float) -> float:
    """KL(Gamma(k, rate b) || Gamma(k2, rate b2))."""
    sp = _special()
    return float(
        (k - k2) * sp.digamma(k) - sp.gammaln(k) + sp.gammaln(k2)
        + k2 * (math.log(b) - math.log(b2)) + k * (b2 - b) / b
    )  # fmt: skip


def bounds_slsqp(
    log_ratio, kl, x_old: np.ndarray, delta: float, restarts: int = 6, seed: int = 0,
    noise: float = 0.1, ftol: float = 1e-15, maxiter: int = 3000, slack: float = 1e-7,
    bounds=None, starts=(),
):  # fmt: skip
    """(log l, log u): ``log_ratio(x)`` minimised and maximised by SLSQP over the
    parameters ``x`` subject to ``kl(x) <= delta`` (up to a relative ``slack``), best
    feasible of ``restarts`` starts: ``x_old``, then ``x_old`` plus N(0, noise), then each
    of ``starts``."""
    rng = np.random.default_rng(seed)
    out = []
    for sign in (-1.0, 1.0):
        best = None
        firsts = [x_old + (rng.normal(0, noise, x_old.shape) if k else 0) for k in range(restarts)]
        for x0 in [*firsts, *(np.asarray(s, dtype=float) for s in starts)]:
            res = optimize.minimize(
                lambda x, sign=sign: -sign * log_ratio(x),
                x0,
                method="SLSQP",
                constraints=[{"type": "ineq", "fun": lambda x: delta - kl(x)}],
                bounds=bounds,
                options={"ftol": ftol, "maxiter": maxiter},
            )
            val = log_ratio(res.x)
            if kl(res.x) <= delta * (1 + slack) and (best is None or sign * val > sign * best):
                best = val
        out.append(best)
    return out[0], out[1]


def dirichlet_bounds_slsqp(alpha: np.ndarray, x: np.ndarray, delta: float, **kw):
    """Dirichlet (a Beta is ``K = 2`` at ``(x, 1 - x)``), over ``log alpha'``."""
    base = dirichlet_log_density(alpha, x)
    return bounds_slsqp(
        lambda la: dirichlet_log_density(np.exp(la), x) - base,
        lambda la: dirichlet_kl(alpha, np.exp(la)),
        np.log(alpha), delta, **kw,
    )  # fmt: skip


def gamma_bounds_slsqp(k: float, b: float, x: float, delta: float, **kw):
    """Gamma over ``(log k', log b')``."""
    base = gamma_log_density(k, b, x)
    return bounds_slsqp(
        lambda p: gamma_log_density(*np.exp(np.clip(p, -700, 700)), x) - base,
        lambda p: gamma_kl(k, b, *np.exp(np.clip(p, -700, 700))),
        np.log([k, b]), delta, **kw,
    )  # fmt: skip


def truncated_normal_bounds_slsqp(loc, scale, low, high, x, delta, **kw):
    """A truncated normal on ``[low, high]`` over ``(theta_1, log(-2 theta_2))`` of the
    standardised ``u = (x - c) / w`` (``c``, ``w`` the old policy's mean and standard
    deviation by ``scipy.stats.truncnorm``: with the support far in a tail the policy is
    much narrower than ``scale``), ``theta_2`` bounded away from 0 only by
    ``log(-2 theta_2) >= -60`` (the class's closure); log-partition and KL integrated by
    ``scipy.integrate.quad``."""
    import warnings

    from scipy import integrate, stats

    old_tn = stats.truncnorm((low - loc) / scale, (high - loc) / scale, loc=loc, scale=scale)
    c, w = float(old_tn.mean()), float(old_tn.std())
    a, b = (low - c) / w, (high - c) / w
    u_a = (x - c) / w

    def exponent(p, u):
        return p[0] * u - 0.5 * math.exp(p[1]) * u * u

    def breaks(p):
        # the peak and points at 1, 4, 16 and 64 of the density's widths from it: quad
        # then sees a narrow peak wherever it stands
        t2 = 0.5 * math.exp(p[1])
        zc = min(max(p[0] / (2 * t2), a), b)
        width = 1.0 / max(abs(p[0] - 2 * t2 * zc), math.sqrt(2 * t2))
        pts = [zc + s * k * width for k in (0, 1, 4, 16, 64) for s in (-1, 1)]
        return zc, sorted({min(max(z, a), b) for z in pts} - {a, b})

    def integral(f, p):
        _, pts = breaks(p)
        edges = [a, *pts, b]
        return sum(
            integrate.quad(f, lo, hi, epsabs=0, epsrel=1e-13, limit=200)[0]
            for lo, hi in itertools.pairwise(edges)
        )

    def log_partition(p):
        zc, _ = breaks(p)
        top = exponent(p, zc)
        return top + math.log(integral(lambda u: math.exp(exponent(p, u) - top), p))

    # the old policy: exp(-(c + w u - loc)^2 / (2 scale^2)) up to a constant
    old = np.array([-w * (c - loc) / scale**2, math.log(w * w / scale**2)])
    a_old = log_partition(old)

    def log_density(p, u):
        return exponent(p, u) - log_partition(p)

    def kl(p):
        a_new = log_partition(p)
        return integral(
            lambda u: (
                math.exp(exponent(old, u) - a_old)
                * (exponent(old, u) - a_old - exponent(p, u) + a_new)
            ),
            old,
        )

    base = log_density(old, u_a)
    kw.setdefault("bounds", [(-1e3, 1e3), (-60.0, 20.0)])
    # starts at the class's edge too, where the optimum lies when the segment leaves the
    # class and SLSQP creeps towards it from inside
    kw.setdefault("starts", [(old[0], -60.0), (old[0] + 1.0, -60.0), (old[0] - 1.0, -60.0)])
    with warnings.catch_warnings():
        # quad's warnings at the far parameters SLSQP tries on its way
        warnings.simplefilter("ignore", integrate.IntegrationWarning)
        return bounds_slsqp(lambda p: log_density(p, u_a) - base, kl, old, delta, **kw)
