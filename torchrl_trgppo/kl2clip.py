"""KL-to-clip: TRGPPO's trust-region-guided clipping ranges, batch-wise, in pure torch.

For every sampled state-action pair TRGPPO (Wang et al., NeurIPS 2019, Eq. 3) clips the
probability ratio to

.. math::

    l^\\delta_{s,a} = \\min_\\pi \\Big\\{ \\frac{\\pi(a|s)}{\\pi_{old}(a|s)} :
        D^s_{KL}(\\pi_{old}, \\pi) \\le \\delta \\Big\\}, \\qquad
    u^\\delta_{s,a} = \\max_\\pi \\{ \\ldots \\}

followed by PPO's truncation ``l <- min(l, 1-eps)``, ``u <- max(u, 1+eps)``.

Everything here works on log-ratios (``log l``, ``log u``), is batched over any leading
shape, runs a fixed number of safeguarded Newton steps (no data-dependent loop, no host
synchronisation) and knows nothing of TorchRL. The derivations are in
``docs/math.rst``.

Public functions:

* :func:`discrete_log_bounds` -- any categorical policy (Eq. 4 of the paper).
* :func:`gaussian_log_bounds` -- diagonal Gaussian (and tanh-squashed Gaussian) policies,
  exact solution (default), the paper's isotropic reduction as its text states it, or
  the released code's (``"reference"``: reverse KL, untruncated).
* :func:`discrete_delta_from_epsilon`, :func:`gaussian_delta_from_epsilon` -- the
  epsilon-matched choices of ``delta``.
* :func:`truncate_log_bounds` -- PPO's truncation.
* :func:`bernoulli_kl`, :func:`gaussian_family_kl` -- the divergences the bounds solve for,
  exposed for checks and plots.

The file reads in sections: the discrete actions; the diagonal Gaussian's optimal family,
the root solver its methods share, ``method="exact"`` (and ``"isotropic"``),
``method="reference"``, the Gaussian entry points; the truncation. One file, not one per
method: both Gaussian methods solve along a one-parameter family with the same
safeguarded Newton iteration and constants, which separate files would share as private
names across modules.
"""

from __future__ import annotations

import functools
import math

import torch

__all__ = [
    "bernoulli_kl",
    "discrete_delta_from_epsilon",
    "discrete_log_bounds",
    "gaussian_delta_from_epsilon",
    "gaussian_family_kl",
    "gaussian_log_bounds",
    "truncate_log_bounds",
]

GAUSSIAN_METHODS = ("exact", "isotropic", "reference")
DELTA_SIDES = ("upper", "lower")
DELTA_RULES = ("consistent", "reference")

# Newton steps. The discrete solver starts from a second-order estimate and reaches
# float64 round-off in 4 steps; two more are margin (tests/test_kl2clip.py checks it).
_DISCRETE_NEWTON_STEPS = 6
# Newton steps of the Gaussian solvers by the delta they solve for (delta / d for the
# reductions), known on the host: (largest delta, steps). Each row brings the log bound
# within 1e-9 (relative) of the converged one for any z, |z| up to 1e6 and d up to 100
# (tests/test_kl2clip.py::test_gaussian_steps_table); a tensor delta gets the last row.
# At 64-sample minibatches every step is dispatch cost: from the fourth-order start the
# deltas that delta="auto" gives at eps = 0.2 (0.0003-0.038 for d = 100 to 1) take one
# up to 0.006 (d >= 6 there; 6e-10 at worst, 2e-9 at 0.008) and two above; a tensor eps
# at d = 6 (its rule's bound, 0.087) takes two.
_MAX_GAUSSIAN_DELTA = 10.0
_GAUSSIAN_STEPS = (
    (0.006, 1),
    (0.1, 2),
    (0.5, 3),
    (1.0, 4),
    (2.0, 5),
    (5.0, 7),
    (_MAX_GAUSSIAN_DELTA, 11),
)
# method="reference": along its family KL(new || old) stops increasing for rho < 0.25
# once delta/d > 0.259 (a second root appears); 7 steps are checked up to 0.18 (4e-15)
_REFERENCE_MAX_DELTA_PER_DIM = 0.18
_REFERENCE_STEPS = ((0.005, 3), (0.05, 4), (0.1, 6), (_REFERENCE_MAX_DELTA_PER_DIM, 7))
# z^2 beyond this is capped in the Gaussian solver's start where the computation runs in
# float32 (z^8 must stay finite); float64 needs no cap.
_START_MAX_Z2 = 1e4
# Whitened distances beyond this are treated as this: no policy samples there and
# z**4 must stay finite in float32.
_MAX_ABS_Z = 1e6
# below this delta the bounds come from their sqrt(delta) asymptote (see _small_delta)
_MIN_DELTA = 1e-10
_MIN_DELTA_FLOAT32 = 1e-6
# log_prob may exceed 0 by rounding (e.g. log_softmax of a near-deterministic policy).
_LOG_PROB_TOL = 1e-5


def _compute_dtype(device: torch.device) -> torch.dtype:
    # The KL residual cancels to ~delta out of terms ~sqrt(delta): float32 would lose
    # three digits at delta = 1e-4, half precision all of them. Work in float64 (a batch
    # is a few thousand scalars) except where the backend has none; return in kind.
    if device.type == "mps":
        return torch.float32
    return torch.float64


def _check_delta(delta, like: torch.Tensor, validate: bool) -> torch.Tensor:
    if isinstance(delta, torch.Tensor):
        if delta.is_floating_point() or delta.dtype in (torch.int32, torch.int64):
            delta_t = delta.to(device=like.device, dtype=like.dtype)
        else:
            raise ValueError(f"delta must be a real tensor, got dtype {delta.dtype}.")
        if validate and not bool(torch.isfinite(delta_t).all() & (delta_t >= 0).all()):
            raise ValueError(
                "delta must be non-negative and finite everywhere; got a tensor with "
                "negative or non-finite entries."
            )
        return delta_t
    try:
        delta_f = float(delta)
    except (TypeError, ValueError):
        raise ValueError(f"delta must be a positive float or tensor, got {delta!r}.") from None
    # a number must be positive; a tensor (the epsilon rules' output) may hold zeros,
    # the eps -> 0 limit, whose range is empty
    if not (math.isfinite(delta_f) and delta_f > 0):
        raise ValueError(f"delta must be positive and finite, got {delta!r}.")
    return torch.tensor(delta_f, device=like.device, dtype=like.dtype)


def _too_big_delta(delta, scale: int) -> str:
    per_dim = " per action dimension (delta / d)" if scale != 1 else ""
    return (
        f"delta{per_dim} must be at most {_MAX_GAUSSIAN_DELTA} for the Gaussian bounds, got "
        f"{delta!r}: a trust region that wide lets the ratio grow by e^{_MAX_GAUSSIAN_DELTA}"
        f" and more, and the fixed Newton steps are checked only up to it."
    )


def _small_delta(delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(delta_solved, factor)``: below ``_MIN_DELTA`` solve at ``_MIN_DELTA`` and scale.

    The KL residuals cancel to ~delta out of terms ~sqrt(delta), so below about 1e-12
    (float64) the solvers lose every digit. The log bounds are ``c sqrt(delta) +
    O(delta)`` as delta -> 0, so those at ``_MIN_DELTA`` times
    ``sqrt(delta / _MIN_DELTA)`` are right to a relative ``O(sqrt(_MIN_DELTA))``, and
    ``delta = 0`` (PPO's range annealed to eps = 0) gives the empty range ``(0, 0)``.
    """
    floor = _MIN_DELTA if delta.dtype == torch.float64 else _MIN_DELTA_FLOAT32
    solved = delta.clamp_min(floor)
    return solved, torch.sqrt(delta / solved)


def _check_finite(name: str, x: torch.Tensor, validate: bool) -> None:
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}.")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}.")
    if validate and x.numel() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} holds NaN or infinite entries.")


# --------------------------------------------------------------------------------------
# Discrete actions
# --------------------------------------------------------------------------------------


def bernoulli_kl(log_p: torch.Tensor, log_q: torch.Tensor) -> torch.Tensor:
    """KL(Bern(p) || Bern(q)) from log-probabilities, the paper's :math:`g` of Eq. 4.

    With ``X = q/p`` this is :math:`g(\\pi_{old}(a|s), X) = (1-p)\\log\\frac{1-p}{1-pX}
    - p\\log X`, the KL between the old policy and the optimal new policy that moves the
    taken action's probability from ``p`` to ``q`` and rescales the others.

    Args:
        log_p: ``log p``, any shape, ``<= 0``.
        log_q: ``log q``, broadcastable against ``log_p``, ``<= 0``.

    Returns:
        The divergence, broadcast shape.

    Example:
        >>> import torch
        >>> kl = bernoulli_kl(torch.tensor(0.5).log(), torch.tensor(0.6).log())
        >>> round(kl.item(), 6)
        0.020411
    """
    p = log_p.exp()
    log1m_p = torch.log(-torch.expm1(log_p))
    log1m_q = torch.log(-torch.expm1(log_q))
    # 0 * log(0/..) terms are 0 by continuity; a NaN stays NaN (never a silent 0)
    first = torch.where(p == 0, torch.zeros_like(p), p * (log_p - log_q))
    second = torch.where(p == 1, torch.zeros_like(p), -torch.expm1(log_p) * (log1m_p - log1m_q))
    return first + second


def _bernoulli_lower_root(
    log_p: torch.Tensor, log1m_p: torch.Tensor, delta: torch.Tensor
) -> torch.Tensor:
    """``y = log(q/p) < 0`` solving ``KL_bern(p || p e^y) = delta`` (the root with q < p).

    ``F(y) = -p y + (1-p) [log(1-p) - log(1-p e^y)]`` is convex and decreasing on y < 0
    with F(0) = F'(0) = 0 and F''' > 0, so the quadratic estimate lies right of the root.
    Newton from it lands left of the root after one step (convexity) and then increases
    monotonically to it, so no bracket is needed.
    """
    p = log_p.exp()
    one_m_p = log1m_p.exp()
    tiny = torch.finfo(p.dtype).tiny
    # second-order start, F ~ p / (2 (1-p)) y^2
    y = -torch.sqrt(2 * delta * one_m_p / p.clamp_min(tiny))
    # first-order start, exact as y -> -inf: F ~ -p y + (1-p) log(1-p); left of the root
    y_lin = (
        one_m_p * torch.where(one_m_p > 0, log1m_p, torch.zeros_like(p)) - delta
    ) / p.clamp_min(tiny)
    # at p = 1 the quadratic start degenerates to the double root y = 0
    y = torch.where(y < 0, y, y_lin)
    for _ in range(_DISCRETE_NEWTON_STEPS):
        log1m_pe = torch.log(-torch.expm1(log_p + y))  # log(1 - p e^y)
        f = -p * y + torch.where(one_m_p > 0, one_m_p * (log1m_p - log1m_pe), torch.zeros_like(p))
        fprime = p * torch.expm1(y) / (-torch.expm1(log_p + y))
        step = (f - delta) / fprime
        y_new = y - step
        # rounding at convergence can produce a 0/0 or a step to y >= 0: keep y
        y = torch.where(torch.isfinite(y_new) & (y_new < 0), y_new, y)
    return y


def discrete_log_bounds(
    log_prob: torch.Tensor,
    delta: float | torch.Tensor,
    *,
    validate: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Log clipping range of TRGPPO for a discrete action, before truncation (Eq. 3-4).

    Solves the paper's Eq. 4, :math:`g(\\pi_{old}(a|s), X) = \\delta`, whose two roots
    ``X in (0, 1)`` and ``X in (1, 1/p)`` are the lower and upper clipping ratios
    :math:`l^\\delta_{s,a}` and :math:`u^\\delta_{s,a}` of Eq. 3 for a categorical policy
    with any number of actions. Only ``p = pi_old(a|s)`` of the taken action matters, so
    the bounds need nothing but the stored sample log-probability.

    Limits: ``p = 1`` gives ``(-delta, 0)``; as ``p -> 0``, ``log_low ~ -delta/p``
    (finite where ``exp`` of it underflows; clamped to the dtype's range only for p below
    about 1e-300) and ``log_high -> log(delta/p)``, never above ``-log p``.

    Args:
        log_prob: :math:`\\log\\pi_{old}(a|s)` of the taken action, any shape, ``<= 0``.
        delta: the trust-region radius :math:`\\delta > 0`, a float or a tensor that
            broadcasts against ``log_prob``.
        validate: check the inputs (one host synchronisation). Turn off inside
            compiled or GPU-bound code once the pipeline is known to be sane.

    Returns:
        ``(log_low, log_high)``: :math:`\\log l^\\delta` and :math:`\\log u^\\delta`, the
        broadcast shape of ``log_prob`` and ``delta``, in ``log_prob``'s dtype and device.

    Raises:
        ValueError: ``delta`` not positive and finite; ``log_prob`` above 0 (beyond
            rounding), NaN or infinite.

    Example:
        >>> import torch
        >>> log_low, log_high = discrete_log_bounds(torch.tensor([0.9, 0.1]).log(), 0.02)
        >>> log_high.exp()  # the rare action may grow much more than PPO's 1.2
        tensor([1.0549, 1.7038])
    """
    _check_finite("log_prob", log_prob, validate)
    if validate and log_prob.numel() and bool((log_prob > _LOG_PROB_TOL).any()):
        raise ValueError(
            f"log_prob must be a log-probability (<= 0); got a maximum of "
            f"{log_prob.max().item():.3g}."
        )
    out_dtype = log_prob.dtype
    dtype = _compute_dtype(log_prob.device)
    lp = log_prob.to(dtype)
    delta_t = _check_delta(delta, lp, validate)
    lp, delta_t = torch.broadcast_tensors(lp, delta_t)
    delta_t, factor = _small_delta(delta_t)
    lp = lp.clamp(max=0.0)
    log1m_p = torch.log(-torch.expm1(lp))  # -inf at p = 1

    # lower root: q = p e^y. Upper root by the symmetry KL(p||q) = KL(1-p||1-q):
    # 1-q = (1-p) e^y' is the lower root for 1-p. Both sides run as one stacked batch.
    at_one = torch.isneginf(log1m_p)
    safe_log1m_p = torch.where(at_one, torch.zeros_like(lp), log1m_p)
    # p below `tiny` (lp < -708; a float32 log_softmax reaches it) is solved at `tiny` on
    # the lower side, whose bound -delta/p is then beyond any ratio, but not on the upper
    # side, whose bound log(1 - (1-p) e^y) - lp grows with -lp without limit
    lp_low = lp.clamp_min(math.log(torch.finfo(dtype).tiny))
    y_low, y_up = _bernoulli_lower_root(
        torch.stack([lp_low, safe_log1m_p]), torch.stack([log1m_p, lp]), delta_t
    )
    log_high = torch.log(-torch.expm1(log1m_p + y_up)) - lp
    log_high = torch.where(at_one, torch.zeros_like(lp), log_high.clamp_min(0.0))

    finfo = torch.finfo(out_dtype)
    log_low = (factor * y_low).clamp(min=finfo.min)  # y_low < 0 by construction
    return log_low.to(out_dtype), (factor * log_high).clamp(max=finfo.max).to(out_dtype)


def discrete_delta_from_epsilon(
    log_prob: torch.Tensor,
    advantage: torch.Tensor,
    clip_epsilon: float,
    dim: int | None = None,
) -> torch.Tensor:
    """The paper's per-batch choice of delta for discrete actions (Section 5.2).

    .. math::

        \\delta = \\max\\big( g(p^+, 1+\\epsilon),\\; g(p^-, 1-\\epsilon) \\big),\\quad
        p^+ = \\max_{t: \\hat A_t > 0} \\pi_{old}(a_t|s_t),\\;
        p^- = \\max_{t: \\hat A_t < 0} \\pi_{old}(a_t|s_t)

    with :math:`g` of Eq. 4. With it TRGPPO's ranges are never narrower than PPO's and its
    maximal KL equals PPO's (Theorem 4). Samples with ``p (1+eps) >= 1`` cannot reach
    PPO's upper ratio at all and take no part in ``p+``. A batch with no usable sample
    on either side gives delta 0, an empty range, so truncation yields PPO's range.

    Args:
        log_prob: :math:`\\log\\pi_{old}(a_t|s_t)` of the batch, any shape.
        advantage: :math:`\\hat A_t`, same number of elements as ``log_prob``.
        clip_epsilon: PPO's :math:`\\epsilon` in [0, 1), a float or a 0-d tensor (e.g.
            ``ClipPPOLoss``'s annealed ``clip_epsilon`` buffer; its value is not checked,
            which would synchronise). ``eps = 0`` gives delta 0.
        dim: reduce over this dimension only (one batch per remaining index, e.g. one
            per independent run), keeping it with size 1. Default: the whole tensor.

    Returns:
        A 0-d tensor (or, with ``dim``, ``log_prob``'s shape with ``dim`` of size 1) in
        ``log_prob``'s dtype.

    Example:
        >>> import torch
        >>> lp = torch.tensor([0.5, 0.2, 0.7]).log()
        >>> adv = torch.tensor([1.0, 1.0, -1.0])
        >>> round(discrete_delta_from_epsilon(lp, adv, 0.2).item(), 4)
        0.0413
    """
    check_clip_epsilon(clip_epsilon)
    if log_prob.numel() != advantage.numel():
        raise ValueError(
            f"advantage must have one entry per log_prob; got {advantage.numel()} and "
            f"{log_prob.numel()}."
        )
    dtype = _compute_dtype(log_prob.device)
    if dim is None:
        lp = log_prob.reshape(-1).to(dtype).clamp(max=0.0)
        adv = advantage.reshape(-1).to(device=lp.device)
        reduce = {"dim": 0}
    else:
        lp = log_prob.to(dtype).clamp(max=0.0)
        adv = advantage.reshape(log_prob.shape).to(device=lp.device)
        reduce = {"dim": dim, "keepdim": True}
    # a number's sides exact, a tensor's in the computation's dtype
    sides_dtype = dtype if isinstance(clip_epsilon, torch.Tensor) else None
    log_down, log_up = log_epsilon_sides(clip_epsilon, sides_dtype)
    ninf = torch.full_like(lp, -math.inf)
    usable_up = (adv > 0) & (lp + log_up < 0)
    lp_plus = torch.where(usable_up, lp, ninf).amax(**reduce)
    lp_minus = torch.where(adv < 0, lp, ninf).amax(**reduce)
    kl_up = torch.where(
        torch.isfinite(lp_plus),
        bernoulli_kl(lp_plus.clamp_min(-1e30), lp_plus.clamp_min(-1e30) + log_up),
        torch.zeros_like(lp_plus),
    )
    kl_down = torch.where(
        torch.isfinite(lp_minus),
        bernoulli_kl(lp_minus.clamp_min(-1e30), lp_minus.clamp_min(-1e30) + log_down),
        torch.zeros_like(lp_minus),
    )
    # finite: the -1e30 floor keeps p = 0 out of 0 * inf, the strict `< 0` above q = 1
    delta = torch.maximum(kl_up, kl_down).clamp_min(0.0)
    # a NaN log-prob or advantage anywhere in a batch makes its delta NaN, which the bound
    # functions reject by name (validate=True), instead of being left out of p+ / p-
    bad = (torch.isnan(lp) | torch.isnan(adv)).any(**reduce)
    return torch.where(bad, torch.full_like(delta, math.nan), delta).to(log_prob.dtype)


# --------------------------------------------------------------------------------------
# Diagonal Gaussian actions: the optimal family
# --------------------------------------------------------------------------------------


def gaussian_family_kl(tau: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """KL(N(0, I) || N(tau z, diag((1-tau)(1+tau z^2)))) of the optimal family.

    In whitened coordinates the old policy is N(0, I); the Lagrangian of Eq. 3 solved per
    dimension gives the new policies ``mu_i = tau z_i``,
    ``sigma_i^2 = (1-tau)(1+tau z_i^2)`` for ``tau in (-1/max z_i^2, 1)``. This is their
    KL divergence from the old policy, summed over the action dimension.

    Args:
        tau: family parameter, shape ``z.shape[:-1]`` (or broadcastable).
        z: whitened action, shape ``[..., d]``.

    Example:
        >>> import torch
        >>> round(gaussian_family_kl(torch.tensor(0.1), torch.tensor([1.0, 2.0])).item(), 6)
        0.03333
    """
    kl2, _ = _gaussian_kl2_and_slope(tau.unsqueeze(-1), z * z, _constants(z.dtype, z.device))
    return 0.5 * kl2.squeeze(-1)


class _Constants:
    """0-d tensors of one dtype and device. An op with a Python number costs about 1.3 us
    more than with a tensor (the number is wrapped on every call); at 64-sample
    minibatches that is a third of the bounds' cost."""

    def __init__(self, dtype: torch.dtype, device: torch.device):
        def c(value):
            return torch.tensor(value, dtype=dtype, device=device)

        self.one = c(1.0)
        self.half = c(0.5)
        self.two = c(2.0)
        self.four = c(4.0)
        self.sides = torch.tensor([-1.0, 1.0], dtype=dtype, device=device)
        self.tiny = torch.finfo(dtype).tiny
        self._dtype, self._device = dtype, device
        self._start: dict = {}

    def start_coefficients(self, d: int, ndim: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(offsets, signs)`` of :func:`_gaussian_start`'s series, ``[4, 1, ...]``."""
        key = (d, ndim)
        if key not in self._start:
            signs = torch.tensor([1.0, -4 / 3, 1.5, -1.6], dtype=self._dtype, device=self._device)
            signs = signs.view(4, *([1] * ndim))
            self._start[key] = (signs.abs() * d, signs)
        return self._start[key]


_CONSTANTS: dict = {}


def _constants(dtype: torch.dtype, device) -> _Constants:
    if torch.compiler.is_compiling():  # traced once into the graph, no global state
        return _Constants(dtype, torch.device(device))
    key = (dtype, str(device))
    consts = _CONSTANTS.get(key)
    if consts is None:
        consts = _CONSTANTS[key] = _Constants(dtype, torch.device(device))
    return consts


# --------------------------------------------------------------------------------------
# The root solver both Gaussian methods share (safeguarded Newton on log KL in the odds)
# --------------------------------------------------------------------------------------


# Step size cap of the Newton iteration in eta (a factor e^4 in the odds |tau| / p).
_MAX_ETA_STEP = 4.0


def _family_ends(p_low: torch.Tensor, c: _Constants) -> tuple[torch.Tensor, torch.Tensor]:
    """``(ends, signed_ends)`` of shape ``[2, *batch, 1]``: ``|tau|`` and ``tau`` at the
    two ends of the family, below (``-p_low``) and above (1). The trailing 1 broadcasts
    against the action dimension."""
    p_low = p_low.unsqueeze(-1)
    ends = torch.stack([p_low, torch.ones_like(p_low)])
    return ends, ends * c.sides.view(2, *([1] * p_low.ndim))


def _quadratic_start(
    z2: torch.Tensor, delta: torch.Tensor, ends: torch.Tensor, c: _Constants
) -> torch.Tensor:
    """``eta`` at the second-order root ``KL ~ tau^2/4 sum(z^4 + 1)``."""
    log_tq = torch.log(delta * c.four / (z2 * z2 + c.one).sum(-1, keepdim=True)) * c.half
    return log_tq - torch.log(ends)


def _family_roots(
    kl2_and_slope,
    z2: torch.Tensor,
    delta: torch.Tensor,
    signed_ends: torch.Tensor,
    eta: torch.Tensor,
    steps: int,
) -> torch.Tensor:
    """``tau`` of shape ``[2, ...]``: the roots of ``KL(tau) = delta`` below and above 0.

    KL is increasing in ``|tau|`` on each side and blows up at the ends of the family
    (``tau -> 1`` and ``tau -> -p_low``). Newton runs on ``log KL`` against
    ``eta = logit(|tau| / p)``, ``p`` the end of the side, from the start ``eta``: the
    domain becomes the whole line, so no step can leave it, and ``log KL`` is nearly
    linear in ``eta`` at both ends (slope 2 as ``tau -> 0``, where ``KL ~ tau^2``; slope
    1 at a pole, where ``KL ~ 1/(p - |tau|)``), so Newton converges from a series start
    in a few steps for small and large delta alike. Steps are capped at
    ``_MAX_ETA_STEP`` (the safeguard against a flat stretch). Both sides run as one
    stacked batch to halve the kernel launches.
    """
    c = _constants(z2.dtype, z2.device)
    if delta.ndim:
        delta = delta.unsqueeze(-1)
    inv_2delta = (delta * c.two).reciprocal()
    for _ in range(steps):
        y = torch.sigmoid(eta)
        kl2, slope = kl2_and_slope(signed_ends * y, z2, c)
        # log KL - log delta, times KL: d log KL / d eta = (tau KL' / KL) (1 - y)
        kl2 = kl2.clamp_min(c.tiny)
        excess = torch.xlogy(kl2, kl2 * inv_2delta)
        step = (excess / (slope * (c.one - y))).clamp(-_MAX_ETA_STEP, _MAX_ETA_STEP)
        eta = eta - step
    return (signed_ends * torch.sigmoid(eta)).squeeze(-1)


# --------------------------------------------------------------------------------------
# method="exact" (and "isotropic": the same family at the reduced z): KL(old || new)
# --------------------------------------------------------------------------------------


def _gaussian_kl2_and_slope(t: torch.Tensor, z2: torch.Tensor, c: _Constants):
    """``(2 KL(tau), 2 tau KL'(tau))`` along the exact family, ``t = tau[..., None]``;
    both results keep that trailing dimension of size 1.

    With ``w_i = tau z_i^2`` and ``u_i = 1 + w_i``:
    ``2 KL = d (log(1-tau) + tau/(1-tau)) + sum_i (log1p(w_i) - w_i/u_i)`` (each bracket
    is ``O(tau^2)`` and written so that it keeps its digits at small tau) and
    ``2 tau KL' = tau^2 (d/(1-tau)^2 + sum_i (z_i^2/u_i)^2)``.
    """
    w = t * z2
    u = w + c.one
    per_dim = (torch.log1p(w) - w / u).sum(-1, keepdim=True)
    xr = z2 / u
    q = (c.one - t).reciprocal()
    d = z2.shape[-1]
    kl2 = torch.add(per_dim, torch.log1p(-t) + t * q, alpha=d)
    slope = torch.addcmul((xr * xr).sum(-1, keepdim=True), q, q, value=d) * (t * t)
    return kl2, slope


def _gaussian_family_log_ratio(tau: torch.Tensor, z2: torch.Tensor, c: _Constants):
    # log r = sum_i -1/2 log((1-tau)(1+tau z_i^2)) + 1/2 z_i^2 tau (1+z_i^2)/(1+tau z_i^2)
    t = tau.unsqueeze(-1)
    w = t * z2
    per_dim = (w * (z2 + c.one) / (w + c.one) - torch.log1p(w)).sum(-1)
    return torch.add(per_dim, torch.log1p(-tau), alpha=-z2.shape[-1]) * c.half


def _gaussian_start(
    z2: torch.Tensor, delta: torch.Tensor, ends: torch.Tensor, signs: torch.Tensor, c
) -> torch.Tensor:
    """Starting ``eta`` of the exact family: its root to fourth order in the odds.

    ``2 KL = sum_n (n-1)/n tau^n (d + (-1)^n S_2n)``, ``S_k = sum_i z_i^k`` (the series
    of both brackets of :func:`_gaussian_kl2_and_slope`). In the odds
    ``u = |tau| / (p - |tau|) = e^eta`` of a side it inverts to ``u = u0 h``,
    ``h = c0 + c1 u0 + c2 u0^2 + u0^3`` with

    * ``c2 = 1 - 3/2 s k3``,
    * ``c1 = 1 + 3/2 k3^2 - k4 - s k3``,
    * ``c0 = 1 + 5/8 k3^2 - k4/2 - s (k3/2 + k3^3 - 3/2 k3 k4 + k5/2)``,

    ``s`` the side's sign, ``q = sqrt(4 delta / (d + S4))``, ``u0 = q / p``,
    ``k3 = 4/3 q (d - S6) / (d + S4)``, ``k4 = 3/2 q^2 (d + S8) / (d + S4)`` and
    ``k5 = 8/5 q^3 (d - S10) / (d + S4)`` (each term of ``h`` is of its order in
    ``sqrt(delta)``; the error of ``eta`` falls as ``delta^2``). Where one coordinate
    dominates below it is the Lambert-W series of ``u - log(1 + u) = 2 delta``,
    ``u = q + q^2/3 + q^3/36 - q^4/270``. From it one Newton step reaches 1e-9 up to
    delta = 0.006 and two up to 0.1, where the third-order start reached 0.001 and 0.04:
    the start's extra terms are products, a step is a dozen ops with logarithms. ``h`` is
    bounded to ``[1/4, 4]`` for the large deltas where the series does not hold (Newton
    then takes more steps).
    """
    if z2.dtype != torch.float64:  # keep z^10 finite in float32: a start needs no tails
        z2 = z2.clamp(max=_START_MAX_Z2)
    # products, not pow: a tensor exponent costs 30 us here, a product 1.6 us
    z4 = z2 * z2
    z8 = z4 * z4
    sums = torch.stack([z4, z4 * z2, z8, z8 * z2]).sum(-1, keepdim=True)  # S4 ... S10
    offsets, signs4 = c.start_coefficients(z2.shape[-1], z2.ndim)
    # (d + S4, 4/3 (d - S6), 3/2 (d + S8), 8/5 (d - S10)), each [*batch, 1]
    den, n3, n4, n5 = torch.addcmul(offsets, sums, signs4).unbind(0)
    if delta.ndim:
        delta = delta.unsqueeze(-1)
    q2 = delta * c.four / den
    q = q2.sqrt()
    g = q / den
    k3 = n3 * g
    k4 = n4 * g * q
    k5 = n5 * g * q2
    k3sq = k3 * k3
    e0 = torch.add(c.one, k3sq, alpha=0.625).sub_(k4, alpha=0.5)
    e1 = torch.add(c.one, k3sq, alpha=1.5).sub_(k4)
    # 2 (k3/2 + k3^3 - 3/2 k3 k4 + k5/2), the odd part of c0 over -s/2
    odd0 = torch.addcmul(k5, k3, (k3sq + c.half).sub_(k4, alpha=1.5), value=2.0)
    c0 = torch.addcmul(e0, signs, odd0, value=-0.5)  # [2, *batch, 1]
    c1 = torch.addcmul(e1, signs, k3, value=-1.0)
    c2 = torch.addcmul(c.one, signs, k3, value=-1.5)
    u0 = q / ends
    h = torch.addcmul(c1, u0, u0 + c2)
    h = torch.addcmul(c0, u0, h).clamp_(0.25, 4.0)
    return torch.log(u0 * h)


def _gaussian_roots(
    z2: torch.Tensor, delta: torch.Tensor, steps: int, host_delta: float | None = None
) -> torch.Tensor:
    # The lower end is the pole -1/max z_i^2, capped where the z-independent part of the
    # KL alone, d/2 (log(1+s) - s/(1+s)) at tau = -s, exceeds delta by a margin: that
    # part is below the whole KL, so the root lies inside, and a cap far beyond the root
    # keeps log KL steep there (z = 0 has no pole at all). host_delta: delta as a
    # number, when known, so the cap costs no tensor op.
    c = _constants(z2.dtype, z2.device)
    d = z2.shape[-1]
    z2_max = z2.amax(-1)
    if host_delta is not None:
        no_pole = math.exp(2.0 * host_delta / d + 1.0) * 8.0
        p_low = z2_max.reciprocal().clamp(max=no_pole)
    else:
        no_pole = torch.exp(delta * (2.0 / d) + c.one) * 8.0
        p_low = torch.minimum(z2_max.reciprocal(), no_pole)
    ends, signed_ends = _family_ends(p_low, c)
    eta = _gaussian_start(z2, delta, ends, c.sides.view(2, *([1] * z2.ndim)), c)
    return _family_roots(_gaussian_kl2_and_slope, z2, delta, signed_ends, eta, steps)


def _gaussian_root_log_ratio(tau: torch.Tensor, z2: torch.Tensor, delta, c: _Constants):
    """``log r`` at a root of ``KL(tau) = delta``, from the identity
    ``log r(tau) = -KL(tau) + tau/2 (d/(1-tau) + sum_i z_i^4/(1+tau z_i^2))`` (the two
    share their ``log`` terms), so at the root it needs no logarithm: fewer ops than
    :func:`_gaussian_family_log_ratio`, to which it is equal there."""
    u = torch.addcmul(c.one, tau.unsqueeze(-1), z2)
    inner = torch.add((z2 * z2 / u).sum(-1), (c.one - tau).reciprocal(), alpha=z2.shape[-1])
    return (tau * inner).mul_(0.5).sub_(delta)


# --------------------------------------------------------------------------------------
# method="reference": the released code's reverse KL(new || old) along its family
# --------------------------------------------------------------------------------------


def _reverse_family_kl2_and_slope(t: torch.Tensor, a2: torch.Tensor, c: _Constants):
    """``(2 KL, 2 tau KL')`` of ``KL(new || old)`` along the released code's 1-D family,
    ``t = tau[..., None]``, keeping that trailing dimension.

    Old policy N(0, 1), new N(m, v); the Lagrangian of ``max/min log r`` subject to
    ``KL(new || old) = (v + m^2 - 1 - log v) / 2 <= delta`` gives ``m = tau a`` and
    ``v = (1 - tau)(1 + tau (1 - tau) a^2)``. ``v - 1 = tau((1-tau)^2 a^2 - 1)`` is
    formed directly so that ``v - 1 - log v`` keeps its digits at small delta.
    """
    one_m_t = c.one - t
    vm1 = t * (one_m_t * one_m_t * a2 - c.one)
    ta2 = t * a2
    kl2 = (vm1 - torch.log1p(vm1) + t * ta2).sum(-1, keepdim=True)
    dv = one_m_t * (one_m_t - t) * a2 - (c.one + ta2 * one_m_t)
    slope = (t * (dv * vm1 / (vm1 + c.one) + c.two * ta2)).sum(-1, keepdim=True)
    return kl2, slope


def _reverse_family_log_ratio(tau: torch.Tensor, a2: torch.Tensor, c: _Constants):
    t = tau.unsqueeze(-1)
    one_m_t = c.one - t
    ta2 = t * a2
    w = ta2 * one_m_t + c.one
    vm1 = t * (one_m_t * one_m_t * a2 - c.one)
    return ((ta2 * (one_m_t * a2 + c.one) / w - torch.log1p(vm1)) * c.half).sum(-1)


def _reverse_roots(a2: torch.Tensor, delta: torch.Tensor, steps: int) -> torch.Tensor:
    # v = 0 at tau = (1 - sqrt(1 + 4/a^2))/2, written without cancellation; at a = 0 the
    # family has no pole below: v = 1 - tau grows and KL ~ (-tau - log(1 - tau))/2.
    a2s = a2.squeeze(-1)
    pole = 2 / (a2s + torch.sqrt(a2s * a2s + 4 * a2s))
    p_low = torch.where(a2s > 0, pole, torch.exp(2 * delta + 1) * 8.0)
    c = _constants(a2.dtype, a2.device)
    ends, signed_ends = _family_ends(p_low, c)
    eta = _quadratic_start(a2, delta.unsqueeze(-1) if delta.ndim else delta, ends, c)
    return _family_roots(_reverse_family_kl2_and_slope, a2, delta, signed_ends, eta, steps)


# --------------------------------------------------------------------------------------
# The Gaussian entry points
# --------------------------------------------------------------------------------------


def gaussian_log_bounds(
    z: torch.Tensor,
    delta: float | torch.Tensor,
    method: str = "exact",
    *,
    validate: bool = True,
    delta_max: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Log clipping range of TRGPPO for a diagonal Gaussian policy, before truncation (Eq. 3).

    The old policy is whitened to N(0, I): ``z_i = (x_i - loc_i) / scale_i`` with ``x``
    the pre-squash action (a tanh squash changes neither the ratio nor the KL). The
    optimal new policies of Eq. 3 form the one-parameter family of
    :func:`gaussian_family_kl`; each side of ``tau = 0`` holds one root of
    ``KL(tau) = delta`` and the log ratio there is the bound:

    .. math::

        \\log r(\\tau) = \\sum_i -\\tfrac12 \\log\\big((1-\\tau)(1+\\tau z_i^2)\\big)
          + \\tfrac12 z_i^2 \\tau \\frac{1+z_i^2}{1+\\tau z_i^2}

    Args:
        z: whitened pre-squash action, shape ``[..., d]`` with ``d >= 1``.
        delta: trust-region radius, a positive float or a tensor broadcasting against
            ``z.shape[:-1]``.
        method: ``"exact"`` (default): the exact solution above. ``"isotropic"``: the
            reduction the paper's text describes, ``rho = ||z|| / sqrt(d)``, the 1-D
            problem at ``z = rho`` with budget ``delta / d`` for ``KL(old || new)``, the
            ratio raised to the power ``d``; exact for ``d = 1`` and equal ``|z_i|``,
            otherwise narrower. ``"reference"``: the paper's released code
            (``KL2Clip_reduce.py``), the same reduction but the 1-D problem solved for the
            REVERSE divergence ``KL(new || old) = (v + m^2 - 1 - log v) / 2``, here
            exactly (the code reads a float32 table); its new policies form the family
            ``m = tau rho``, ``v = (1 - tau)(1 + tau (1 - tau) rho^2)``; it needs
            ``delta / d <= 0.18`` (along the family the reverse KL is not monotone for
            small ``rho`` beyond 0.26). The released code does not truncate these bounds
            to PPO's range: callers that reproduce it skip :func:`truncate_log_bounds`.
        validate: check the inputs (one host synchronisation).
        delta_max: for a tensor ``delta``, an upper bound on it known without reading it
            (e.g. the epsilon rule's value at ``eps -> 1``): it picks the number of Newton
            steps, which a tensor otherwise gets for the largest delta accepted. Not
            checked: a ``delta`` above it is solved less accurately.

    Returns:
        ``(log_low, log_high)`` of shape ``z.shape[:-1]`` (broadcast with ``delta``), in
        ``z``'s dtype and device.

    Raises:
        ValueError: bad ``delta``, ``method``, NaN/infinite ``z`` or ``z`` without an
            action dimension.

    Example:
        >>> import torch
        >>> z = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
        >>> log_low, log_high = gaussian_log_bounds(z, 0.05)
        >>> log_high.exp()  # two standard deviations out, the range is wider
        tensor([1.4497, 2.2945])
    """
    log_ratio = gaussian_log_ratios(z, delta, method, validate, delta_max).to(z.dtype)
    log_low, log_high = log_ratio.unbind(0)
    return log_low.clamp(max=0.0), log_high.clamp(min=0.0)


def gaussian_log_ratios(
    z, delta, method: str, validate: bool, delta_max: float | None = None
) -> torch.Tensor:
    """:func:`gaussian_log_bounds` (Eq. 3) before the clamp to the right side of 0 (rounding) and
    the cast back: the log ratios at both roots stacked, ``[2, *batch]``, in the
    computation's dtype. Callers that truncate clamp once, to PPO's sides."""
    _check_finite("z", z, validate)
    if z.ndim < 1 or z.shape[-1] < 1:
        raise ValueError(
            f"z must have a trailing action dimension of size >= 1, got shape {tuple(z.shape)}."
        )
    if method not in GAUSSIAN_METHODS:
        raise ValueError(f"method must be one of {GAUSSIAN_METHODS}, got {method!r}.")
    dtype = _compute_dtype(z.device)
    zc = z.to(dtype).clamp(-_MAX_ABS_Z, _MAX_ABS_Z)
    delta_t = _check_delta(delta, zc, validate)
    d = zc.shape[-1]
    if method == "reference":
        too_big = None
        if not isinstance(delta, torch.Tensor):
            too_big = float(delta) / d > _REFERENCE_MAX_DELTA_PER_DIM
        elif validate:
            too_big = bool((delta_t / d > _REFERENCE_MAX_DELTA_PER_DIM).any())
        if too_big:
            raise ValueError(
                f"delta / action_dim must be at most {_REFERENCE_MAX_DELTA_PER_DIM} for "
                f"method='reference' (got delta {delta!r} for d = {d}): beyond about 0.26 "
                f"its reverse-KL problem has several stationary points. The released "
                f"code's rule gives 0.03 at eps = 0.2."
            )
    if method == "exact":
        z2 = zc * zc
        scale = 1
    else:
        z2 = (zc * zc).mean(-1, keepdim=True)
        delta_t = delta_t / d
        scale = d
    if delta_t.ndim == 0:  # the common case, without broadcast_shapes' Python cost
        batch_shape = z2.shape[:-1]
    else:
        batch_shape = torch.broadcast_shapes(z2.shape[:-1], delta_t.shape)
        z2 = z2.expand(*batch_shape, z2.shape[-1])
    factor = None
    table = _REFERENCE_STEPS if method == "reference" else _GAUSSIAN_STEPS
    if isinstance(delta, torch.Tensor):
        if validate and bool((delta_t > _MAX_GAUSSIAN_DELTA).any()):
            raise ValueError(_too_big_delta(delta, scale))
        delta_t, factor = _small_delta(delta_t.expand(batch_shape))
        steps = table[-1][1]
        if delta_max is not None:  # a bound known on the host picks fewer steps
            top = float(delta_max) / scale
            steps = next((n for t, n in table if top <= t), steps)
    else:  # a number: decided here, no tensor ops
        solved = float(delta) / scale
        if solved > _MAX_GAUSSIAN_DELTA:
            raise ValueError(_too_big_delta(delta, scale))
        if solved < _MIN_DELTA:
            delta_t, factor = _small_delta(delta_t.expand(batch_shape))
        steps = next(n for top, n in table if solved <= top)
    c = _constants(dtype, zc.device)
    # tau is [2, *batch]: both sides broadcast against z2's [*batch, d]
    if method == "reference":
        tau = _reverse_roots(z2, delta_t, steps)
        log_ratio = _reverse_family_log_ratio(tau, z2, c)
    else:
        host = None if isinstance(delta, torch.Tensor) or factor is not None else solved
        tau = _gaussian_roots(z2, delta_t, steps, host)
        log_ratio = _gaussian_root_log_ratio(tau, z2, delta_t, c)
    if scale != 1:
        log_ratio = log_ratio * scale
    if factor is not None:
        log_ratio = factor * log_ratio
    return log_ratio


def gaussian_delta_from_epsilon(
    clip_epsilon: float,
    action_dim: int,
    side: str = "upper",
    rule: str = "consistent",
) -> float:
    """Delta that makes TRGPPO's Gaussian range equal PPO's at the mode ``z = 0``.

    The range is narrowest at the mode, so matching one side there keeps that side of
    every other sample's range at least as wide as PPO's (before truncation). With
    ``d = action_dim`` and ``r = 1 + eps`` (``side="upper"``, the side the authors
    chose: ``u(0) = 1 + eps``) or ``r = 1 - eps`` (``side="lower"``: ``l(0) = 1 - eps``,
    the larger delta of the two):

    * ``rule="consistent"``, for the paper's ``KL(old || new)`` (methods ``"exact"`` and
      ``"isotropic"``, which agree at the mode):
      :math:`\\delta = -\\log r + \\frac d2 (r^{2/d} - 1)`;
    * ``rule="reference"``, the released code's ``cliprange2delta`` for its reverse
      ``KL(new || old)`` (method ``"reference"``):
      :math:`L = -2\\log(r)/d,\\ \\delta = \\frac d2 (-L + e^L - 1)`. With the upper side
      (the code's ``adjusttype='base_clip_upper'``) it gives exactly ``u(0) = 1 + eps``
      under ``method="reference"`` (and ``l(0)`` about 0.84 at eps = 0.2); eps = 0.2:
      0.010645 (d = 3), 0.005430 (d = 6), 0.001941 (d = 17).

    This is the continuous-action counterpart of the discrete rule of Section 5.2.

    Args:
        clip_epsilon: PPO's :math:`\\epsilon` in [0, 1); a 0-d tensor gives a tensor
            (its value unchecked, so that a scheduled ``clip_epsilon`` buffer costs no
            host synchronisation). ``eps = 0`` gives 0.
        action_dim: the action dimension ``d >= 1``.
        side: ``"upper"`` (default) or ``"lower"``.
        rule: ``"consistent"`` (default) or ``"reference"``.

    Example:
        >>> round(gaussian_delta_from_epsilon(0.2, 1), 4), round(
        ...     gaussian_delta_from_epsilon(0.2, 3, rule="reference"), 6)
        (0.0377, 0.010645)
    """
    check_clip_epsilon(clip_epsilon)
    if isinstance(action_dim, bool) or not isinstance(action_dim, int) or action_dim < 1:
        raise ValueError(f"action_dim must be a positive integer, got {action_dim!r}.")
    if side not in DELTA_SIDES:
        raise ValueError(f"side must be one of {DELTA_SIDES}, got {side!r}.")
    if rule not in DELTA_RULES:
        raise ValueError(f"rule must be one of {DELTA_RULES}, got {rule!r}.")
    d = action_dim
    if isinstance(clip_epsilon, torch.Tensor):
        dtype = _compute_dtype(clip_epsilon.device)
        log_down, log_up = log_epsilon_sides(clip_epsilon, dtype)
        log_r, expm1 = (log_up if side == "upper" else log_down), torch.expm1
    else:
        log_r = math.log1p(clip_epsilon) if side == "upper" else math.log1p(-clip_epsilon)
        expm1 = math.expm1
    if rule == "reference":
        big_l = -2 * log_r / d
        return d * (-big_l + expm1(big_l)) / 2
    return -log_r + d / 2 * expm1(2 / d * log_r)


# --------------------------------------------------------------------------------------
# Truncation
# --------------------------------------------------------------------------------------


def check_clip_epsilon(clip_epsilon, read: bool = False) -> None:
    """PPO's epsilon: a number in [0, 1) (a schedule may anneal it to 0), or a one-element
    floating-point tensor, whose value is checked only with ``read=True`` (at a module's
    construction: reading an accelerator's tensor per batch would synchronise).

    The one check of ``clip_epsilon`` in the package: the math, ``KLToClip`` and the
    loss all call it.
    """
    if isinstance(clip_epsilon, (tuple, list)):
        raise ValueError("clip_epsilon must be a single float for TRGPPO, not a tuple.")
    if isinstance(clip_epsilon, torch.Tensor):
        if clip_epsilon.numel() != 1 or not clip_epsilon.is_floating_point():
            raise ValueError(
                f"clip_epsilon must be a number or a one-element floating-point tensor, got "
                f"shape {tuple(clip_epsilon.shape)} and dtype {clip_epsilon.dtype}."
            )
        if not read or clip_epsilon.device.type == "meta":
            return
        value = float(clip_epsilon)
    else:
        value = clip_epsilon
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0 <= value < 1):
        raise ValueError(f"clip_epsilon must lie in [0, 1), got {clip_epsilon!r}.")


def log_epsilon_sides(clip_epsilon, dtype: torch.dtype | None = None) -> tuple:
    """PPO's log range ``(log(1-eps), log(1+eps))``, low side first as everywhere here.

    A tensor epsilon gives 0-d tensors of ``dtype`` on its own device (a 0-d tensor mixes
    with tensors on any device); a number gives numbers: exact (float64) for
    ``dtype=None``, else rounded as ``dtype`` rounds them, so that a clamp to them and a
    comparison with them agree bit for bit.
    """
    if isinstance(clip_epsilon, torch.Tensor):
        eps = clip_epsilon.to(dtype=dtype).reshape(())
        return torch.log1p(-eps), torch.log1p(eps)
    if dtype is None:
        return math.log1p(-clip_epsilon), math.log1p(clip_epsilon)
    return _rounded_log_sides(float(clip_epsilon), dtype)


def truncate_log_bounds(
    log_low: torch.Tensor,
    log_high: torch.Tensor,
    clip_epsilon: float | torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO's truncation of the TRGPPO range (Section 4.1, after Eq. 3).

    :math:`l^{\\delta,\\epsilon} = \\min(l^\\delta, 1-\\epsilon)`,
    :math:`u^{\\delta,\\epsilon} = \\max(u^\\delta, 1+\\epsilon)`, in log space, so the
    range is never narrower than PPO's.

    Args:
        log_low: :math:`\\log l^\\delta`, any shape.
        log_high: :math:`\\log u^\\delta`, same shape.
        clip_epsilon: PPO's :math:`\\epsilon` in [0, 1), a float (checked) or a 0-d
            tensor (a schedule's buffer: not value-checked, which would synchronise).

    Raises:
        ValueError: ``clip_epsilon`` outside [0, 1) or not one number; ``log_high`` of
            another shape than ``log_low``.

    Example:
        >>> import torch
        >>> low, high = truncate_log_bounds(
        ...     torch.tensor([-0.1, -0.5]), torch.tensor([0.1, 0.5]), 0.2)
        >>> high.exp()
        tensor([1.2000, 1.6487])
    """
    check_clip_epsilon(clip_epsilon)
    if log_low.shape != log_high.shape:
        raise ValueError(
            f"log_low and log_high must have one shape, got {tuple(log_low.shape)} and "
            f"{tuple(log_high.shape)}."
        )
    if not isinstance(clip_epsilon, torch.Tensor) and not torch.compiler.is_compiling():
        # a number: clamp to the sides as the tensor path computes them, two ops
        lower, upper = log_epsilon_sides(float(clip_epsilon), log_low.dtype)
        return log_low.clamp(max=lower), log_high.clamp(min=upper)
    eps = torch.as_tensor(clip_epsilon, dtype=log_low.dtype, device=log_low.device)
    return (
        torch.minimum(log_low, torch.log1p(-eps)),
        torch.maximum(log_high, torch.log1p(eps)),
    )


@functools.lru_cache(maxsize=64)
def truncation_limits(clip_epsilon: float, dtype: torch.dtype, device: str):
    """``(min, max)`` of shape ``[2]`` that truncate stacked ``[log_low, log_high]`` (viewed
    as ``[2, 1, ...]``) in one clamp: the low side to at most ``log(1-eps)``, the high one
    to at least ``log(1+eps)``, as :func:`truncate_log_bounds` rounds them."""
    lower, upper = _rounded_log_sides(clip_epsilon, dtype)
    lo = torch.tensor([-math.inf, upper], dtype=dtype, device=device)
    hi = torch.tensor([lower, math.inf], dtype=dtype, device=device)
    return lo, hi


@functools.lru_cache(maxsize=64)
def _rounded_log_sides(clip_epsilon: float, dtype: torch.dtype) -> tuple[float, float]:
    """``(log(1-eps), log(1+eps))`` rounded as ``dtype`` rounds them: exact as numbers."""
    eps = torch.tensor(clip_epsilon, dtype=dtype)
    return float(torch.log1p(-eps)), float(torch.log1p(eps))
