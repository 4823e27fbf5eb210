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
synchronisation) on an accelerator and under ``torch.compile``, stops the composite
solvers once every root has settled on the CPU, where reading a value waits for nothing
(:func:`settled`: the fixed count's values to rounding, in a fraction of the ops), and
knows nothing of TorchRL. The derivations are in ``docs/math.rst``.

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
import sys

import torch
from torch import nn

__all__ = [
    "bernoulli_kl",
    "composite_delta_from_epsilon",
    "composite_family_kl",
    "composite_log_bounds",
    "discrete_delta_from_epsilon",
    "discrete_log_bounds",
    "gaussian_delta_from_epsilon",
    "gaussian_family_kl",
    "gaussian_log_bounds",
    "max_gaussian_delta",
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
    if isinstance(delta, bool):  # a flag where a radius belongs, not the number 1
        raise ValueError(f"delta must be a positive float or tensor, got {delta!r}.")
    if isinstance(delta, torch.Tensor):
        if delta.is_floating_point() or delta.dtype in (torch.int32, torch.int64):
            delta_t = delta.to(device=like.device, dtype=like.dtype)
        else:
            raise ValueError(f"delta must be a real tensor, got dtype {delta.dtype}.")
        if (
            validate
            and delta_t.device.type != "meta"
            and not bool(torch.isfinite(delta_t).all() & (delta_t >= 0).all())
        ):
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


def max_gaussian_delta(method: str, action_dim: int) -> float:
    """The largest ``delta`` :func:`gaussian_log_bounds` takes for ``method`` in ``action_dim``
    dimensions: 10 for ``"exact"`` (its Newton steps are checked up to there), ``10 d`` for
    ``"isotropic"`` (it solves for ``delta / d``) and ``0.18 d`` for ``"reference"`` (whose
    reverse-KL problem has several stationary points beyond ``delta / d`` of about 0.26).
    For a configuration's checks, before any environment is built."""
    if method not in GAUSSIAN_METHODS:
        raise ValueError(f"method must be one of {GAUSSIAN_METHODS}, got {method!r}.")
    if isinstance(action_dim, bool) or not isinstance(action_dim, int) or action_dim < 1:
        raise ValueError(f"action_dim must be a positive integer, got {action_dim!r}.")
    if method == "exact":
        return _MAX_GAUSSIAN_DELTA
    per_dim = _REFERENCE_MAX_DELTA_PER_DIM if method == "reference" else _MAX_GAUSSIAN_DELTA
    return per_dim * action_dim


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
    # the meta device has shapes, not values: the value checks skip it
    if validate and x.numel() and x.device.type != "meta" and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} holds NaN or infinite entries.")


def _check_log_prob(log_prob: torch.Tensor, validate: bool, finite: bool = True) -> None:
    # a log-probability: at most 0, up to rounding (_LOG_PROB_TOL), and finite unless
    # finite=False (the per-batch rule lets a NaN through, to a NaN delta of its run)
    _check_finite("log_prob", log_prob, validate and finite)
    if (
        validate
        and log_prob.numel()
        and log_prob.device.type != "meta"
        and bool((log_prob > _LOG_PROB_TOL).any())
    ):
        raise ValueError(
            f"log_prob must be a log-probability (<= 0); got a maximum of "
            f"{log_prob.max().item():.3g}."
        )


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
    # numbers as float64 tensors; computed in float64 (float16 would round a KL of 1e-6
    # to 0) and returned in the inputs' dtype
    log_p, log_q = (
        x if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=torch.float64)
        for x in (log_p, log_q)
    )
    out_dtype = torch.promote_types(log_p.dtype, log_q.dtype)
    if not out_dtype.is_floating_point:
        raise ValueError(f"bernoulli_kl needs floating-point log-probabilities, got {out_dtype}.")
    dtype = _compute_dtype(log_p.device)
    log_p, log_q = log_p.to(dtype), log_q.to(dtype)
    p = log_p.exp()
    log1m_p = torch.log(-torch.expm1(log_p))
    log1m_q = torch.log(-torch.expm1(log_q))
    # 0 * log(0/..) terms are 0 by continuity; a NaN stays NaN (never a silent 0)
    first = torch.where(p == 0, torch.zeros_like(p), p * (log_p - log_q))
    second = torch.where(p == 1, torch.zeros_like(p), -torch.expm1(log_p) * (log1m_p - log1m_q))
    return (first + second).to(out_dtype)


def _bernoulli_lower_root(
    log_p: torch.Tensor, log1m_p: torch.Tensor, delta: torch.Tensor, tol: float = 1e-12
) -> torch.Tensor:
    """``y = log(q/p) < 0`` solving ``KL_bern(p || p e^y) = delta`` (the root with q < p).

    ``F(y) = -p y + (1-p) [log(1-p) - log(1-p e^y)]`` is convex and decreasing on y < 0
    with F(0) = F'(0) = 0 and F''' > 0, so the quadratic estimate lies right of the root.
    Newton from it lands left of the root after one step (convexity) and then increases
    monotonically to it, so no bracket is needed. Where :func:`reads_are_free` it stops
    once the iteration has :func:`converged` to ``tol``.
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
    # on the CPU stop once the quadratic model puts the error below tol (converged)
    early, previous = reads_are_free(y), None
    for i in range(_DISCRETE_NEWTON_STEPS):
        log1m_pe = torch.log(-torch.expm1(log_p + y))  # log(1 - p e^y)
        f = -p * y + torch.where(one_m_p > 0, one_m_p * (log1m_p - log1m_pe), torch.zeros_like(p))
        fprime = p * torch.expm1(y) / (-torch.expm1(log_p + y))
        step = (f - delta) / fprime
        y_new = y - step
        # rounding at convergence can produce a 0/0 or a step to y >= 0: keep y
        y_new = torch.where(torch.isfinite(y_new) & (y_new < 0), y_new, y)
        if early:
            step = y - y_new
            # a kept iterate (step 0) has converged: 0 / 0 there would fail the test
            if i >= 1 and converged(previous.where(step != 0, 1.0), step, y_new, tol):
                return y_new
            previous = step
        y = y_new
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
    _check_log_prob(log_prob, validate)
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
        torch.stack([lp_low, safe_log1m_p]),
        torch.stack([log1m_p, lp]),
        delta_t,
        settle_tolerance(out_dtype),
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
    validate: bool = True,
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
            which would synchronise). ``eps = 0`` gives delta 0. A pair ``(low, high)``
            (``ClipPPOLoss``'s asymmetric range): ``g(p+, 1+high)`` and ``g(p-, 1-low)``.
        dim: reduce over this dimension only (one batch per remaining index, e.g. one
            per independent run), keeping it with size 1. Default: the whole tensor.
        validate: check that ``log_prob`` is finite and at most 0 up to rounding, as
            :func:`discrete_log_bounds` does (a host synchronisation); the bounds layer,
            which checks it there, passes False.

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
    _check_log_prob(log_prob, validate, finite=False)
    if log_prob.numel() != advantage.numel():
        raise ValueError(
            f"advantage must have one entry per log_prob; got {advantage.numel()} and "
            f"{log_prob.numel()}."
        )
    if not advantage.is_floating_point():
        raise ValueError(f"advantage must be a floating-point tensor, got dtype {advantage.dtype}.")
    dtype = _compute_dtype(log_prob.device)
    if log_prob.numel() == 0:  # an empty batch: no sample to match, delta 0
        shape = () if dim is None else (*log_prob.shape[:dim % log_prob.ndim], 1,
                                        *log_prob.shape[dim % log_prob.ndim + 1 :])  # fmt: skip
        return log_prob.new_zeros(shape)
    if dim is None:
        lp = log_prob.reshape(-1).to(dtype).clamp(max=0.0)
        adv = advantage.reshape(-1).to(device=lp.device)
        reduce = {"dim": 0}
    else:
        lp = log_prob.to(dtype).clamp(max=0.0)
        adv = advantage.reshape(log_prob.shape).to(device=lp.device)
        reduce = {"dim": dim, "keepdim": True}
    # a number's sides exact, a tensor's in the computation's dtype
    sides_dtype = dtype if is_tensor_epsilon(clip_epsilon) else None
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
        self.minus_one = c(-1.0)
        self.half = c(0.5)
        self.two = c(2.0)
        self.four = c(4.0)
        self.sides = torch.tensor([-1.0, 1.0], dtype=dtype, device=device)
        self.tiny = torch.finfo(dtype).tiny
        self._dtype, self._device = dtype, device
        self._start: dict = {}

    def upper(self, ndim: int) -> torch.Tensor:
        """``[False, True]`` viewed ``[2, 1, ...]`` (``ndim`` dimensions): the upper side
        of the stacked solvers."""
        key = ("upper", ndim)
        if key not in self._start:
            self._start[key] = (self.sides > 0).view(2, *([1] * (ndim - 1)))
        return self._start[key]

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


def _gaussian_kl2_and_slope(t: torch.Tensor, z2: torch.Tensor, c: _Constants, log_omt=None):
    """``(2 KL(tau), 2 tau KL'(tau))`` along the exact family, ``t = tau[..., None]``;
    both results keep that trailing dimension of size 1.

    With ``w_i = tau z_i^2`` and ``u_i = 1 + w_i``:
    ``2 KL = d (log(1-tau) + tau/(1-tau)) + sum_i (log1p(w_i) - w_i/u_i)`` (each bracket
    is ``O(tau^2)`` and written so that it keeps its digits at small tau) and
    ``2 tau KL' = tau^2 (d/(1-tau)^2 + sum_i (z_i^2/u_i)^2)``. ``log_omt``: ``log(1 - tau)``
    where the caller has it.
    """
    w = t * z2
    u = w + c.one
    per_dim = (torch.log1p(w) - w / u).sum(-1, keepdim=True)
    xr = z2 / u
    q = (c.one - t).reciprocal()
    d = z2.shape[-1]
    log_omt = torch.log1p(-t) if log_omt is None else log_omt
    kl2 = torch.add(per_dim, log_omt + t * q, alpha=d)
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
            host synchronisation). ``eps = 0`` gives 0. A pair ``(low, high)``: the
            upper side matches ``1 + high``, the lower ``1 - low``.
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
    low, high = epsilon_sides(clip_epsilon)
    eps = high if side == "upper" else low  # the side matched: 1 + high or 1 - low
    if isinstance(eps, torch.Tensor):
        dtype = _compute_dtype(eps.device)
        log_down, log_up = log_epsilon_sides(eps, dtype)
        log_r, expm1 = (log_up if side == "upper" else log_down), torch.expm1
    else:
        log_r = math.log1p(eps) if side == "upper" else math.log1p(-eps)
        expm1 = math.expm1
    if rule == "reference":
        big_l = -2 * log_r / d
        return d * (-big_l + expm1(big_l)) / 2
    return -log_r + d / 2 * expm1(2 / d * log_r)


# --------------------------------------------------------------------------------------
# Composite (multi-head) policies: one multiplier shared by every head
# --------------------------------------------------------------------------------------

# Newton steps of the joint solver by the delta it solves for, as _GAUSSIAN_STEPS: each
# row brings the log bound within 1e-9 (relative) of the converged one over mixed heads,
# |z| up to 100 and p down to 1e-12 (tests/test_composite.py::test_composite_steps_table);
# a tensor delta gets the last row. They run on an accelerator and compiled; on the CPU
# the solver stops once every root has settled (joint_roots), three or four steps.
_COMPOSITE_STEPS = ((1e-6, 20), (0.3, 16), (1.0, 20), (_MAX_GAUSSIAN_DELTA, 30))
# the joint epsilon rule solves once per batch: steps are cheap there
_COMPOSITE_RULE_STEPS = 40
LIN_START_FROM = 3.0


def _categorical_odds(log_prob: torch.Tensor):
    """``(p, 1 - p, a)`` of the taken actions, ``a = (1 - p) / p``, in ``log_prob``'s dtype.

    Along the joint family the new probability of the taken action is ``q = p (1 + tau a)``
    (see :func:`composite_family_kl`); ``a`` is capped at the dtype's largest finite value
    for ``p`` below ``1 / max``."""
    lp = log_prob.clamp(max=0.0)
    p = lp.exp()
    one_m_p = -torch.expm1(lp)
    # + 0: p = 1 gives expm1(-0) = -0, whose reciprocal would be -inf
    a = (torch.expm1(-lp) + 0.0).clamp(max=torch.finfo(lp.dtype).max)
    return p, one_m_p, a


def _excess(y: torch.Tensor) -> torch.Tensor:
    # y - log(1 + y) >= 0, the Bernoulli KL's two brackets
    return y - torch.log1p(y)


def _over_heads(x: torch.Tensor, keepdim: bool = False, reduce=torch.sum) -> torch.Tensor:
    """``reduce(x, -1)`` over the categorical heads; of one head, its entry as it is (a
    view, not a reduction: at 64-sample batches an op costs its dispatch, and one head
    is the common composite). ``reduce`` is ``torch.sum`` or ``torch.amax``."""
    if x.shape[-1] == 1:
        return x if keepdim else x.squeeze(-1)
    return reduce(x, -1, keepdim=keepdim)


class _JointFamily:
    """The joint family of :func:`composite_family_kl` at ``tau = s end sigmoid(eta)``,
    both sides (``s = -1, +1``) stacked first: ``2 KL`` and its slope in ``eta``, and the
    log ratio.

    A categorical head's ``1 + tau a`` and the upper side's ``1 - tau`` are formed from
    ``sigmoid(-eta)``, so that they keep their digits next to a pole, where the lower
    bound of a rare action lies (``log(q / p) ~ -delta / p``, ``eta ~ delta / p``)."""

    def __init__(self, z2, cat, ends, signed_ends, pole, c: _Constants):
        self.z2, self.c = z2, c
        self.p, self.one_m_p, a = cat
        self.ends, self.signed_ends = ends, signed_ends  # [2, *batch, 1]
        self.upper = c.upper(ends.ndim)
        self.has_gauss, self.has_cat = z2.shape[-1] > 0, a.shape[-1] > 0
        if self.has_cat:
            self.r = a * ends  # [2, *batch, M]: tau a = s r y
            # 1 - r, exactly 0 for the head whose pole is the end
            at_pole = ends == pole.unsqueeze(-1)
            if a.shape[-1] > 1:
                at_pole = at_pole & (a == a.amax(-1, keepdim=True))
            # clamped too: compiled, 4 of 64 lower bounds of a composite were NaN without
            # the clamp and are the eager ones with it; the likely cause is inductor
            # rounding 1 / a_max apart from the end it chose, so that the exact test above
            # misses the pole's head and 1 - r is one rounding below 0. Eager the clamp
            # changes nothing
            one_m_r = (c.one - self.r).clamp_min(0.0)
            self.log_one_m_r = torch.log(one_m_r.masked_fill(at_pole, 0.0))
            # the per-iteration products, formed once (signs are exact)
            self.signed_r = a * signed_ends
            self.r_end2 = self.r * ends * c.two
            self.one_m_p_sum = _over_heads(self.one_m_p, keepdim=True)

    def _log_one_plus_x(self, eta, y, log_ym):
        # log(1 + tau a): log1p(r y) above; below log((1 - y) + y (1 - r)), in logs: at
        # the pole's head it is log sigmoid(-eta) ~ -eta, beyond exp's range for eta > 709
        below = torch.logaddexp(log_ym, nn.functional.logsigmoid(eta) + self.log_one_m_r)
        return torch.where(self.upper, torch.log1p(self.r * y), below)

    def kl2_and_slope(self, eta):
        """``(2 KL, d 2KL / d eta)``, each ``[2, *batch, 1]``."""
        c = self.c
        y = torch.sigmoid(eta)
        log_ym = nn.functional.logsigmoid(-eta)
        t = self.signed_ends * y
        kl2 = slope = 0.0
        log_omt = None
        if self.has_cat:
            # log(1 - tau): log sigmoid(-eta) above (tau = y), log1p(end y) below; the
            # Gaussian coordinates' bracket shares it
            log_omt = torch.where(self.upper, log_ym, torch.log1p(self.ends * y))
        if self.has_gauss:
            kl2, g_slope = _gaussian_kl2_and_slope(t, self.z2, c, log_omt)
            slope = g_slope * torch.exp(log_ym)  # 2 tau KL' (1 - y)
        if self.has_cat:
            log_opx = self._log_one_plus_x(eta, y, log_ym)
            term1 = _over_heads(self.p * (self.signed_r * y - log_opx), keepdim=True)
            # 2 (term1 + sum(1 - p) (-tau - log(1 - tau)))
            kl2 = kl2 + (term1 - self.one_m_p_sum * (t + log_omt)) * c.two
            # d KL_h / d eta = a tau s end y (1 - y) / ((1 + x)(1 - tau))
            #                = r end y^2 (1 - y) / ((1 + x)(1 - tau)), in logs
            ratio = torch.exp(log_ym - log_opx - log_omt)
            slope = slope + _over_heads(self.r_end2 * ratio, keepdim=True) * (y * y)
        return kl2, slope

    def log_ratio(self, eta):
        """The joint log ratio, ``[2, *batch]``."""
        y = torch.sigmoid(eta)
        out = None
        if self.has_gauss:
            out = _gaussian_family_log_ratio((self.signed_ends * y).squeeze(-1), self.z2, self.c)
        if self.has_cat:
            cat = _over_heads(self._log_one_plus_x(eta, y, nn.functional.logsigmoid(-eta)))
            out = cat if out is None else out + cat
        return out


# A root has settled when its last Newton step moved it by at most this, relative:
# the iteration converges quadratically there, so its error falls to about the square,
# below float64's rounding.
SETTLED_STEP = 1e-9
# Set False to run every solver's fixed count on the CPU too (as on an accelerator): the
# tests of the fixed counts do.
STOP_WHEN_SETTLED = True


def reads_are_free(x: torch.Tensor) -> bool:
    """Whether reading ``x``'s values on the host waits for nothing: on the CPU torch's
    ops run in the calling thread. Not while ``torch.compile`` traces (a read would break
    the graph), nor with :data:`STOP_WHEN_SETTLED` off."""
    return STOP_WHEN_SETTLED and x.device.type == "cpu" and not torch.compiler.is_compiling()


def settled(old: torch.Tensor, new: torch.Tensor, tol: float = SETTLED_STEP) -> bool:
    """Whether every iterate's last step ``new - old`` is at most ``tol`` relative (one
    host read; NaN or infinite iterates never settle). Call it only where
    :func:`reads_are_free`: there the solvers stop once every root has settled, with the
    values of their fixed counts to rounding in a fraction of the ops; elsewhere they run
    the fixed counts (no host synchronisation, no data-dependent loop)."""
    # max(|step| - tol |old|) <= tol: four ops and one read, NaN propagating (and
    # failing the comparison)
    if not new.numel():
        return True
    return torch.sub((new - old).abs(), old.abs(), alpha=tol).max().item() <= tol


def converged(step0: torch.Tensor, step1: torch.Tensor, eta: torch.Tensor, tol: float) -> bool:
    """Whether the error left after a Newton step ``step1`` (the one before it
    ``step0``) is at most ``tol`` relative to ``1 + |eta|``, by the quadratic model of
    the iteration (one host read; NaN never passes).

    The error of the iterate before step ``k`` is ``e_k ~ s_k`` and ``e_{k+1} ~ K
    e_k^2``, so ``K ~ s_1 / s_0^2`` and the error after ``step1`` is ``~ K s_1^2 = s_1
    (s_1 / s_0)^2``. A step not yet in the quadratic regime (``s_1 / s_0`` not small)
    passes only where ``s_1`` itself is below ``tol``; after a capped step ``K`` is
    overestimated, so the test errs on the safe side. On the
    benchmark's composite batches this predicts 2e-14 (bounds) and 1.2e-11 (the epsilon
    rule), where the next step measures 3.4e-14 and 1.2e-11."""
    if not step1.numel():
        return True
    # |s1 (s1 / s0)^2| - tol |eta| <= tol: seven ops and one read
    ratio = step1 / step0
    error = (ratio * ratio * step1).abs()
    return torch.sub(error, eta.abs(), alpha=tol).max().item() <= tol


def settle_tolerance(dtype: torch.dtype) -> float:
    """The relative error of ``eta`` at which :func:`_newton_roots` may stop after two
    steps: 1e-12 for a float64 result, 1e-9 (a sixtieth of float32's rounding) for a
    narrower one, whose rounding then hides it."""
    return 1e-12 if dtype == torch.float64 else 1e-9


def _newton_roots(
    f_and_step, eta: torch.Tensor, steps: int, tol: float = 1e-12
) -> torch.Tensor | None:
    """Plain Newton steps capped at ``_MAX_ETA_STEP``, until every root has
    :func:`converged` to ``tol`` or settled; ``None`` if some has not within
    ``steps`` (the caller then runs the safeguarded :func:`_bracketed_roots` from its own
    start). Only where :func:`reads_are_free`: a settled iterate is a root of the
    increasing ``f``, its only one, so the safeguards are needed only for the iterates
    that do not settle."""
    previous = None
    for i in range(steps):
        _, step = f_and_step(eta)
        step = step.clamp(-_MAX_ETA_STEP, _MAX_ETA_STEP)
        new = eta - step
        # from a start within 0.01 the second step already leaves an error of about
        # 1e-12; a step of at most SETTLED_STEP (the third from such a start) has
        # settled whatever the last one was
        if i >= 1 and (converged(previous, step, new, tol) or (i >= 2 and settled(eta, new))):
            return new
        previous, eta = step, new
    return None


def _bracketed_roots(f_and_step, eta: torch.Tensor, steps: int) -> torch.Tensor:
    """Roots of an increasing ``f(eta)`` by safeguarded Newton steps: a fixed number,
    or fewer where :func:`reads_are_free` and every root has settled.

    ``f_and_step(eta) -> (f, step)``, ``step`` a Newton step (``eta - step`` the next
    iterate). Each iteration keeps a bracket (the last ``eta`` with ``f < 0``, the last
    with ``f > 0``: every iterate lies inside the bracket, so these are its ends); a
    step that leaves it becomes a bisection, one that is not finite moves by
    ``_MAX_ETA_STEP`` towards the root while the bracket is open, and a step down is
    capped at ``max(2 _MAX_ETA_STEP, |eta| / 2)``: from a flat stretch beyond the root a
    full one would land where KL underflows. Steps up are not capped: next to a
    categorical pole the root may lie at ``eta ~ 1e7``. Batch-wise."""
    early = reads_are_free(eta)
    low = torch.full_like(eta, -math.inf)
    high = torch.full_like(eta, math.inf)
    for _ in range(steps):
        f, step = f_and_step(eta)
        # past a pole rounding may give NaN: as beyond the root
        f = torch.nan_to_num(f, nan=math.inf, posinf=math.inf, neginf=-math.inf)
        below = f < 0
        low = torch.where(below, eta, low)
        high = torch.where(f > 0, eta, high)
        new = eta - torch.minimum(step, eta.abs().mul(0.5).clamp_min(2 * _MAX_ETA_STEP))
        inside = (new >= low) & (new <= high) & torch.isfinite(new)
        mid = (low + high) * 0.5  # not finite while the bracket is open
        toward = torch.where(below, eta + _MAX_ETA_STEP, eta - _MAX_ETA_STEP)
        new = torch.where(inside, new, torch.where(torch.isfinite(mid), mid, toward))
        new = torch.where(f == 0, eta, new)
        if early and settled(eta, new):
            return new
        eta = new
    return eta


def joint_roots(
    f_and_step, eta: torch.Tensor, steps: int, quick_steps: int = 8, tol: float = 1e-12
) -> torch.Tensor:
    """The roots of :func:`_bracketed_roots`; where :func:`reads_are_free`, plain Newton
    first (:func:`_newton_roots` to ``tol``, a third of the ops a step), the safeguarded
    iteration only if some root has not settled in ``quick_steps``."""
    if reads_are_free(eta):
        roots = _newton_roots(f_and_step, eta, quick_steps, tol)
        if roots is not None:
            return roots
    return _bracketed_roots(f_and_step, eta, steps)


def _composite_inputs_ok(z: torch.Tensor, log_prob: torch.Tensor) -> bool:
    """Whether every entry of ``z`` and ``log_prob`` is finite and ``log_prob <=
    _LOG_PROB_TOL``, in one read: ``x * 0`` sums to 0 unless ``x`` holds a NaN or an
    infinity, and ``amax`` propagates NaN (the caller names the fault when it fails)."""
    if z.device.type == "meta":
        return True
    total = (z * 0.0).sum()
    if log_prob.numel():
        total = torch.add(log_prob.amax(), (log_prob * 0.0).sum()).add_(total)
    return total.item() <= _LOG_PROB_TOL


def _composite_ends(z2, a_max, pole, delta, c: _Constants, host: float | None = None):
    """``(ends, signed_ends)`` as :func:`_family_ends`: above, 1 (every head's pole);
    below, the nearest pole, ``-1 / max z_i^2`` (Gaussian) or ``-1 / a`` (categorical:
    ``q -> 0``; ``a_max`` the largest ``a`` of a sample and ``pole`` its reciprocal, both
    ``None`` without categorical heads), capped as :func:`_gaussian_roots` caps it where
    there are Gaussian coordinates (``host``: delta's value, where the host has it)."""
    d = z2.shape[-1]
    if not d:  # no pole only where every head is deterministic (p = 1): bounds 0 there
        return _family_ends(torch.where(a_max > 0, pole, 1.0).to(a_max.dtype), c)
    inv = z2.amax(-1) if a_max is None else torch.maximum(z2.amax(-1), a_max)
    # the Gaussian part alone exceeds delta there, so the joint KL does too
    if host is not None:  # a number: no tensor op
        return _family_ends(inv.reciprocal().clamp(max=math.exp(host * (2.0 / d) + 1.0) * 8.0), c)
    no_pole = torch.exp(delta * (2.0 / d) + c.one) * 8.0
    return _family_ends(torch.minimum(inv.reciprocal(), no_pole), c)


def _joint_start(z2, cat, two_delta, ends, c: _Constants) -> torch.Tensor:
    """Starting ``eta = logit(|tau| / end)`` of the joint solver: the root of the joint
    ``2 KL`` to third order, ``c2 tau^2 + c3 tau^3 = 2 delta`` with
    ``c2 = (d + S4)/2 + sum(a)`` and ``c3 = 2/3 (d - S6 + sum(1 - p) - sum(p a^3))``
    (``S_k = sum_i z_i^k``; the series of both brackets of :func:`_joint_kl2`), as
    ``|tau| = q (1 - s c3 q / (2 c2))``, ``q = sqrt(two_delta / c2)``, the correction
    bounded to ``[1/2, 2]`` and the start to 0.9 of the way to the end where the series
    does not hold. Within 0.006 of the root over the benchmark's batches, where the
    second order in ``log(|tau| / end)`` was 3.6 off below: two Newton steps fewer."""
    d = z2.shape[-1]
    p, one_m_p, a = cat
    z4 = z2 * z2
    c2 = (z4.sum(-1) + d) * 0.5 + _over_heads(a)
    c3_bracket = _over_heads(one_m_p) - _over_heads(p * a * a * a) + d - (z4 * z2).sum(-1)
    c2 = c2.clamp_min(c.tiny)
    q = (two_delta.squeeze(-1) / c2).sqrt() if two_delta.ndim else (two_delta / c2).sqrt()
    # c3 q / (2 c2), c3 = 2/3 of the bracket; a rare action's a^3 overflows: no
    # correction there
    corr = (c3_bracket * q / (c2 * 3.0)).nan_to_num(nan=0.0).unsqueeze(-1)
    tq = q.unsqueeze(-1) * (c.one - c.sides.view(2, *([1] * (q.ndim + 1))) * corr).clamp(0.5, 2.0)
    # a start past an end (the series far outside its range) starts at 0.9 of the way
    return torch.logit((tq / ends).clamp(max=0.9))


def _joint_kl2(t, z2, cat, c: _Constants) -> torch.Tensor:
    """``2 KL`` of the joint family at ``t = tau[..., None]`` (directly in ``tau``; away
    from the poles, as the epsilon rule and checks need it), keeping the trailing 1."""
    kl2 = torch.zeros_like(t)
    if z2.shape[-1]:
        kl2 = kl2 + _gaussian_kl2_and_slope(t, z2, c)[0]
    p, one_m_p, a = cat
    if a.shape[-1]:
        cat_kl = (p * _excess(t * a)).sum(-1, keepdim=True) + one_m_p.sum(
            -1, keepdim=True) * _excess(-t)  # fmt: skip
        kl2 = kl2 + cat_kl * c.two
    return kl2


def composite_family_kl(tau: torch.Tensor, z: torch.Tensor, log_prob: torch.Tensor):
    """``KL(old || new)`` of a composite policy along the joint optimal family.

    The heads are independent given the state, so the joint KL is the sum of the heads'
    and the joint ratio the product of theirs. The Lagrangian of
    ``max/min sum_h log r_h  s.t.  sum_h KL_h <= delta`` with one multiplier ``lambda``
    gives every head the same family parameter, ``tau = 1 / (1 + lambda)`` above and
    ``1 / (1 - lambda)`` below: each Gaussian coordinate ``mu = tau z``,
    ``sigma^2 = (1-tau)(1+tau z^2)`` (:func:`gaussian_family_kl`), each categorical head
    the taken action's probability ``q = p + tau (1 - p)`` with the other actions
    rescaled (the optimum of Eq. 4's problem at that multiplier).

    Args:
        tau: family parameter, shape ``z.shape[:-1]`` (or broadcastable).
        z: the whitened actions of all Gaussian coordinates, ``[..., D]`` (``D >= 0``).
        log_prob: ``log pi_old(a_h|s)`` of each categorical head's taken action,
            ``[..., M]`` (``M >= 0``).
    """
    dtype = _compute_dtype(z.device)
    c = _constants(dtype, z.device)
    zc = z.to(dtype)
    cat = _categorical_odds(log_prob.to(dtype))
    kl2 = _joint_kl2(tau.to(dtype).unsqueeze(-1), zc * zc, cat, c)
    return (0.5 * kl2.squeeze(-1)).to(z.dtype)


def composite_log_bounds(
    z: torch.Tensor,
    log_prob: torch.Tensor,
    delta: float | torch.Tensor,
    *,
    validate: bool = True,
    dtype: torch.dtype | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Log clipping range of TRGPPO for a composite policy, before truncation (Eq. 3).

    The joint problem ``max / min sum_h log r_h  s.t.  sum_h KL_h <= delta`` over
    independent heads given the state: one Lagrange multiplier shared by all heads
    (:func:`composite_family_kl`), each head's own problem solved at it, the multiplier
    found by a fixed number of safeguarded Newton steps on ``log KL`` in the odds of
    ``tau`` (as the Gaussian solver), batch-wise. A diagonal Gaussian split into heads
    is the diagonal Gaussian (its coordinates share ``tau``); one categorical head is
    :func:`discrete_log_bounds`.

    Args:
        z: whitened pre-squash actions of every Gaussian coordinate of every Gaussian
            head, concatenated, ``[..., D]`` (``D >= 0``).
        log_prob: the old log-probability of the taken action of every categorical head
            (one entry per independent categorical), ``[..., M]`` (``M >= 0``,
            ``D + M >= 1``), ``<= 0``.
        delta: trust-region radius of the joint policy, a positive float or a tensor
            broadcasting against the batch shape ``z.shape[:-1]``.
        validate: check the inputs (one host synchronisation).
        dtype: the result's dtype, where it is not the inputs' (the solver stops once
            its error is below this dtype's rounding, :func:`settle_tolerance`).

    Returns:
        ``(log_low, log_high)`` of the batch shape, in ``dtype`` (default ``z``'s, or
        ``log_prob``'s where ``D = 0``) and on ``z``'s device.

    Example:
        >>> import torch
        >>> z = torch.tensor([[0.0], [2.0]])  # one Gaussian coordinate
        >>> log_prob = torch.tensor([[0.5], [0.5]]).log()  # one categorical head
        >>> log_low, log_high = composite_log_bounds(z, log_prob, 0.05)
        >>> log_high.exp()
        tensor([1.4208, 2.2815])
    """
    _check_finite("z", z, False)  # the types; the values below, in one read
    _check_finite("log_prob", log_prob, False)
    if z.ndim < 1 or log_prob.ndim < 1 or z.shape[:-1] != log_prob.shape[:-1]:
        raise ValueError(
            f"z [..., D] and log_prob [..., M] must share their batch shape, got "
            f"{tuple(z.shape)} and {tuple(log_prob.shape)}."
        )
    if z.shape[-1] + log_prob.shape[-1] < 1:
        raise ValueError("a composite policy needs at least one head (D + M >= 1).")
    if validate and not _composite_inputs_ok(z, log_prob):
        _check_finite("z", z, True)
        _check_log_prob(log_prob, True)
    out_dtype = dtype or (z.dtype if z.shape[-1] else log_prob.dtype)
    dtype = _compute_dtype(z.device)
    zc = z.to(dtype).clamp(-_MAX_ABS_Z, _MAX_ABS_Z)
    z2 = zc * zc
    cat = _categorical_odds(log_prob.to(dtype))
    delta_t = _check_delta(delta, zc, False)
    batch_shape = z2.shape[:-1]
    if delta_t.ndim and delta_t.shape != batch_shape:  # a 0-d delta broadcasts as it is
        batch_shape = torch.broadcast_shapes(batch_shape, delta_t.shape)
        z2 = z2.expand(*batch_shape, z2.shape[-1])
        cat = tuple(t.expand(*batch_shape, t.shape[-1]) for t in cat)
        delta_t = delta_t.expand(batch_shape)
    # delta's value on the host: a number's, or a one-element tensor's where reading it
    # is free (the epsilon rule's output on the CPU); None for others
    host = None
    if not isinstance(delta, torch.Tensor):
        host = float(delta)
    elif delta_t.numel() == 1 and reads_are_free(delta_t):
        host = delta_t.item()
        if validate and not 0.0 <= host <= _MAX_GAUSSIAN_DELTA:  # NaN fails both
            _check_delta(delta, zc, True)
    elif (
        validate
        and delta_t.numel()
        and delta_t.device.type != "meta"
        and not bool((delta_t.amin() >= 0) & (delta_t.amax() <= _MAX_GAUSSIAN_DELTA))
    ):  # NaN fails both
        _check_delta(delta, zc, True)
        raise ValueError(_too_big_delta(delta, 1))
    if host is not None and host > _MAX_GAUSSIAN_DELTA:
        raise ValueError(_too_big_delta(delta, 1))
    if host is not None and host >= 0.0:  # not NaN
        steps = next(n for top, n in _COMPOSITE_STEPS if host <= top)
    else:
        steps = _COMPOSITE_STEPS[-1][1]
    if host is not None and host >= (_MIN_DELTA if dtype == torch.float64 else _MIN_DELTA_FLOAT32):
        factor = None  # solved as it is: no op
    else:
        delta_t, factor = _small_delta(delta_t)
        host = None
    c = _constants(dtype, zc.device)
    # the largest a = (1 - p) / p of every sample and its reciprocal (its head's pole):
    # shared by the ends, the start and the family
    a_max = _over_heads(cat[2], reduce=torch.amax) if cat[2].shape[-1] else None
    pole = None if a_max is None else a_max.reciprocal()
    ends, signed_ends = _composite_ends(z2, a_max, pole, delta_t, c, host)
    delta_k = delta_t.unsqueeze(-1) if delta_t.ndim else delta_t
    two_delta = delta_k * c.two
    eta = _joint_start(z2, cat, two_delta, ends, c)
    if a_max is not None:
        # below, next to a categorical pole, KL ~ p (eta - 1) for the pole's head: its root
        # alone, delta / p + 1, lies right of the joint one; start no left of it. On the
        # CPU one read tells whether any sample starts there (rarely so): with delta on
        # the host, whether the largest a's root passes LIN_START_FROM
        free = reads_are_free(eta)
        if not free or host is None or host * (a_max.max().item() + 1.0) + 1.0 > LIN_START_FROM:
            at_pole = ends[0, ..., 0] == pole
            lin = delta_t * (a_max + c.one) + c.one
            start_there = at_pole & (lin > LIN_START_FROM)
            if not free or host is not None or start_there.any().item():
                lin = torch.where(start_there, lin, -math.inf)
                eta = torch.stack([torch.maximum(eta[0], lin.unsqueeze(-1)), eta[1]])
    log_2delta = torch.log(two_delta)
    family = _JointFamily(z2, cat, ends, signed_ends, pole, c)

    def f_and_step(eta):
        # Newton on log KL - log delta: nearly linear in eta both where KL ~ tau^2 and
        # next to a Gaussian pole (KL ~ e^eta)
        kl2, slope = family.kl2_and_slope(eta)
        kl2_safe = kl2.clamp_min(c.tiny)
        # where KL underflows d log KL / d eta = 2
        log_slope = torch.where(kl2 < c.tiny * 1e20, c.two, slope / kl2_safe)
        f = torch.log(kl2_safe) - log_2delta
        return f, f / log_slope

    eta = joint_roots(f_and_step, eta, steps, tol=settle_tolerance(out_dtype))
    log_ratio = family.log_ratio(eta)
    if factor is not None:
        log_ratio = factor * log_ratio
    finfo = torch.finfo(out_dtype)
    log_low, log_high = log_ratio.to(out_dtype).unbind(0)
    return log_low.clamp(finfo.min, 0.0), log_high.clamp(0.0, finfo.max)


def composite_delta_from_epsilon(
    log_prob: torch.Tensor,
    advantage: torch.Tensor,
    clip_epsilon,
    gaussian_dims: int,
    dim: int | None = None,
    *,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """``delta="auto"`` for a composite policy with categorical heads, per batch.

    The paper's discrete rule (Section 5.2) reads, sample by sample: delta is the
    largest KL any sample of the batch needs for its ratio to reach PPO's on the side its
    advantage points to, ``1 + eps`` for ``A > 0`` (samples that cannot reach it left
    out) and ``1 - eps`` for ``A < 0``. Here the ratio is the joint one and the KL the
    joint one at the cheapest policy that reaches it (the joint family of
    :func:`composite_family_kl`), with every Gaussian coordinate at its mode ``z = 0``,
    where a Gaussian's range is narrowest (the Gaussian rule's choice). Then no sample's
    range is narrower than PPO's on its advantage's side (before truncation), as with the
    paper's rule. One categorical head gives :func:`discrete_delta_from_epsilon` (to
    rounding); a composite of Gaussian heads alone takes the Gaussian rule of all their
    coordinates instead (:func:`gaussian_delta_from_epsilon`).

    A sample's KL is a function of its side and its heads' ``p``; with one head it is
    increasing in ``p`` on both sides, so on the CPU (without ``dim``) only the
    likeliest usable sample of each side is solved, on the host (``_one_head_rule``).
    Without Gaussian coordinates a sample whose heads all have ``p = 1`` cannot move
    along the family and is left out, as are, above, those whose joint ratio cannot
    pass ``1 + eps``; with them the family reaches down to the nearest head's pole.

    Args:
        log_prob: ``[..., M]``, the old log-probability of each categorical head's taken
            action (``M >= 1``).
        advantage: the advantage, one per sample: ``log_prob.shape[:-1]`` elements.
        clip_epsilon: PPO's epsilon, a number, 0-d tensor or pair ``(low, high)``.
        gaussian_dims: the number ``D >= 0`` of Gaussian coordinates.
        dim: reduce over this batch dimension only (per run), keeping it with size 1.
        dtype: the dtype of the bounds this delta is for, where it is not
            ``log_prob``'s: the solver stops once its error is below its rounding
            (:func:`settle_tolerance`). The result stays in ``log_prob``'s dtype.

    Returns:
        A 0-d tensor (with ``dim``: the batch shape with ``dim`` of size 1), in
        ``log_prob``'s dtype.
    """
    check_clip_epsilon(clip_epsilon)
    if log_prob.ndim < 1 or log_prob.shape[-1] < 1:
        raise ValueError(f"log_prob must be [..., M] with M >= 1, got {tuple(log_prob.shape)}.")
    batch = log_prob.shape[:-1]
    if advantage.numel() != batch.numel():
        raise ValueError(
            f"advantage must have one entry per sample; got {advantage.numel()} and "
            f"{batch.numel()}."
        )
    tol = settle_tolerance(dtype or log_prob.dtype)
    dtype = _compute_dtype(log_prob.device)
    lp = log_prob.to(dtype)
    adv = advantage.reshape(batch)
    if adv.device != lp.device:
        adv = adv.to(lp.device)
    d = gaussian_dims
    tensor_eps = is_tensor_epsilon(clip_epsilon)
    log_down, log_up = log_epsilon_sides(clip_epsilon, dtype if tensor_eps else None)
    if dim is None and lp.shape[-1] == 1 and lp.numel() and not tensor_eps and reads_are_free(lp):
        delta = _one_head_rule(lp.reshape(-1), adv.reshape(-1), d, log_down, log_up, tol)
        if delta is not None:
            return torch.tensor(delta, dtype=log_prob.dtype, device=log_prob.device)
    c = _constants(dtype, log_prob.device)
    p, one_m_p, a = _categorical_odds(lp)
    up = adv > 0
    # each sample's |log ratio| to reach, |log(1 + eps)| above and |log(1 - eps)| below,
    # and its side s
    # (c.one * log_up: a tensor of the solver's dtype, where two numbers give float32)
    target = torch.where(up, c.one * log_up, -log_down)
    sign = torch.where(up, c.one, c.minus_one)
    usable = adv != 0
    if not d:
        # without Gaussian coordinates the family moves only heads with p < 1 (a > 0),
        # and above the joint ratio cannot pass 1 / prod p: such a sample's target has no
        # root, so it solves a stand-in (every a = 1, target 0.1) whose KL is dropped below
        usable = usable & (a.amax(-1) > 0) & (~up | ((-lp).sum(-1) > target))
        a = torch.where(usable.unsqueeze(-1), a, c.one)
        target = torch.where(usable, target, 0.1)
    # the ends of tau: 1 above; below the nearest categorical pole -1 / a, capped (with
    # Gaussian coordinates, at z = 0 poleless) where their log ratio alone passes 1 - eps
    below = _over_heads(a, reduce=torch.amax).reciprocal()
    if d and isinstance(log_down, torch.Tensor):
        below = torch.minimum(below, torch.exp(log_down * (-2.0 / d) + c.one) * 8.0)
    elif d:  # a number: the cap costs no tensor op
        below = below.clamp(max=math.exp(-2.0 * log_down / d + 1.0) * 8.0)
    end = torch.where(up, c.one, below)
    signed_end = sign * end
    neg_target = -target
    half_d = 0.5 * d

    def f_and_step(eta):
        # log r(tau) = sum log(1 + tau a) - d/2 log(1 - tau), in tau = s end y; its terms
        # are of the order of the target, so log(1 - tau) needs no log1p here
        y = torch.sigmoid(eta)
        end_y = end * y
        tau = sign * end_y
        x = tau.unsqueeze(-1) * a
        log_r, slope = _over_heads(torch.log1p(x)), _over_heads(a / (x + c.one))
        if d:
            omt = c.one - tau
            log_r = torch.add(log_r, torch.log(omt), alpha=-half_d)
            slope = torch.add(slope, omt.reciprocal(), alpha=half_d)
        # s log r - |target| is increasing in eta on both sides
        f = torch.addcmul(neg_target, sign, log_r)
        return f, f / (slope * end_y * (c.one - y))

    # start: the root of the second-order log r ~ s1 tau + k tau^2, s1 = sum(a) + d/2,
    # k = (d/2 - sum(a^2)) / 2, written without cancellation (first order where the
    # quadratic has no root near it)
    s1 = (_over_heads(a) + half_d).clamp_min(c.tiny)
    k = (half_d - _over_heads(a * a)) * 0.5
    s1_sq = s1 * s1
    disc = torch.addcmul(s1_sq, k, sign * target, value=4.0).clamp_min(s1_sq * 0.25)
    tau0 = (2.0 * target) / (s1 + disc.sqrt())
    y0 = (tau0 / end).clamp(1e-12, 0.5)
    eta = joint_roots(f_and_step, torch.logit(y0), _COMPOSITE_RULE_STEPS, tol=tol)
    tau = signed_end * torch.sigmoid(eta)
    # KL there: at z = 0 each Gaussian coordinate's bracket of _joint_kl2 is
    # (log(1 - tau) + tau / (1 - tau)) / 2; each head's as there
    log_omt = torch.log1p(-tau)
    x = tau.unsqueeze(-1) * a
    kl = _over_heads(p * _excess(x)) - _over_heads(one_m_p) * (tau + log_omt)
    if d:
        kl = kl + (log_omt + tau / (c.one - tau)) * half_d
    kl = torch.where(usable, kl, 0.0)
    # NaN in, NaN out (a NaN or infinite log_prob or advantage): x * 0 is 0 for every
    # finite x
    if dim is None:
        delta = kl.amax() if kl.numel() else kl.new_zeros(())
        poison = (lp * 0.0).sum() + (adv * 0.0).sum()
    else:
        delta = kl.amax(dim, keepdim=True)
        poison = (lp * 0.0).sum(-1).sum(dim, keepdim=True) + (adv * 0.0).sum(dim, keepdim=True)
    return (delta + poison).to(log_prob.dtype)


def _one_head_rule(lp, adv, d: int, log_down: float, log_up: float, tol: float):
    """:func:`composite_delta_from_epsilon` of one categorical head (``lp``, ``[B]``) and
    ``d`` Gaussian coordinates, solved on the host for the two samples that set it;
    ``None`` where that solve does not settle (the batched one then runs).

    Why: a sample's KL along the rule's family is a function of its side and of ``p``
    alone, increasing in ``p`` on both sides (the least likely action's ratio is the
    cheapest to move: for each split of delta between the head and the Gaussian
    coordinates the head's reachable ratio falls as ``p`` grows). So delta is the KL of
    the likeliest usable sample of each side, and two scalar Newton solves in Python
    floats (the batched solve's steps, start and stopping test, in the same float64)
    replace some ninety tensor ops, each of which costs its dispatch at 64-sample
    minibatches. One read of the batch; CPU only (:func:`reads_are_free`)."""
    up, down = adv > 0, adv < 0
    if not d:  # the batched rule's exclusions (see there)
        up = up & (lp < -log_up)
        down = down & (lp < 0)
    top = torch.stack([torch.where(up, lp, -math.inf), torch.where(down, lp, -math.inf)])
    # NaN in, NaN out: x * 0 is 0 for every finite x
    poison = (lp * 0.0).sum() + (adv * 0.0).sum()
    delta = 0.0
    for side, (best, target) in enumerate(
        zip((top.amax(-1) + poison).tolist(), (log_up, -log_down))
    ):
        if math.isnan(best):
            return math.nan
        if best == -math.inf:  # no usable sample on this side
            continue
        try:
            kl = _one_head_side_kl(
                min(best, 0.0), 1.0 if side == 0 else -1.0, target, d, log_down, tol
            )
        except (ArithmeticError, ValueError):  # overflow, or log of 0 next to a pole
            return None
        if kl is None or not math.isfinite(kl):
            return None
        delta = max(delta, kl)
    return delta


def _host_div(x: float, y: float) -> float:
    # x / y as a tensor divides (IEEE): y = 0 gives an infinity, or NaN for 0 / 0
    if y:
        return x / y
    return (
        math.nan if x == 0 or math.isnan(x) else math.copysign(math.inf, x) * math.copysign(1.0, y)
    )


def _host_sigmoid(eta: float) -> float:
    if eta >= 0.0:
        return 1.0 / (1.0 + math.exp(-eta))
    e = math.exp(eta)
    return e / (1.0 + e)


def _one_head_side_kl(lp: float, s: float, target: float, d: int, log_down: float, tol: float):
    # the batched rule's steps for one sample (composite_delta_from_epsilon's f_and_step,
    # start and KL, _newton_roots' stopping), in Python floats
    p, one_m_p = math.exp(lp), -math.expm1(lp)
    try:
        a = math.expm1(-lp)
    except OverflowError:  # the batched rule clamps a to the largest float
        a = sys.float_info.max
    half_d = 0.5 * d
    if s > 0:
        end = 1.0
    else:
        end = 1.0 / a if a > 0 else math.inf
        if d:
            end = min(end, math.exp(-2.0 * log_down / d + 1.0) * 8.0)
    s1 = max(a + half_d, sys.float_info.min)
    k = (half_d - a * a) * 0.5
    s1_sq = s1 * s1
    disc = max(s1_sq + 4.0 * k * (s * target), s1_sq * 0.25)
    tau0 = (2.0 * target) / (s1 + math.sqrt(disc))
    y0 = min(max(tau0 / end, 1e-12), 0.5)
    eta = math.log(y0 / (1.0 - y0))
    previous = None
    for i in range(8):
        y = _host_sigmoid(eta)
        end_y = end * y
        tau = s * end_y
        x = tau * a
        log_r, slope = math.log1p(x), a / (x + 1.0)
        if d:
            omt = 1.0 - tau
            log_r -= half_d * math.log(omt)
            slope += half_d / omt
        f = s * log_r - target
        step = min(max(_host_div(f, slope * end_y * (1.0 - y)), -_MAX_ETA_STEP), _MAX_ETA_STEP)
        new = eta - step
        if i >= 1 and (
            abs(step * _host_div(step, previous) ** 2) - tol * abs(new) <= tol
            or (i >= 2 and abs(new - eta) - SETTLED_STEP * abs(eta) <= SETTLED_STEP)
        ):
            eta = new
            break
        previous, eta = step, new
    else:
        return None
    tau = s * end * _host_sigmoid(eta)
    log_omt = math.log1p(-tau)
    x = tau * a
    kl = p * (x - math.log1p(x)) - one_m_p * (tau + log_omt)
    if d:
        kl += (log_omt + tau / (1.0 - tau)) * half_d
    return kl


# --------------------------------------------------------------------------------------
# Truncation
# --------------------------------------------------------------------------------------


def check_clip_epsilon(clip_epsilon, read: bool = False) -> None:
    """PPO's epsilon: a number in [0, 1) (a schedule may anneal it to 0), or a one-element
    floating-point tensor, whose value is checked only with ``read=True`` (at a module's
    construction: reading an accelerator's tensor per batch would synchronise); or an
    asymmetric pair ``(low, high)`` as ``ClipPPOLoss`` takes it (DAPO's clip-higher):
    the range ``[1 - low, 1 + high]``, ``low`` in [0, 1) and ``high`` non-negative, each
    a number or such a tensor. The messages are ``ClipPPOLoss``'s.

    The one check of ``clip_epsilon`` in the package: the math, ``KLToClip`` and the
    loss all call it.
    """
    if isinstance(clip_epsilon, (tuple, list)):
        if len(clip_epsilon) != 2:
            raise ValueError(
                f"clip_epsilon tuple must have length 2, got {clip_epsilon!r}: "
                f"(low, high) for the range [1 - low, 1 + high]."
            )
        low, high = clip_epsilon
        _check_one_epsilon(low, read, "clip_epsilon low", upper=1.0)
        _check_one_epsilon(high, read, "clip_epsilon high", upper=math.inf)
        return
    _check_one_epsilon(clip_epsilon, read, "clip_epsilon", upper=1.0)


def _check_one_epsilon(clip_epsilon, read: bool, name: str, upper: float) -> None:
    if isinstance(clip_epsilon, torch.Tensor):
        if clip_epsilon.numel() != 1 or not clip_epsilon.is_floating_point():
            raise ValueError(
                f"{name} must be a number or a one-element floating-point tensor, got "
                f"shape {tuple(clip_epsilon.shape)} and dtype {clip_epsilon.dtype}."
            )
        if not read or clip_epsilon.device.type == "meta":
            return
        value = float(clip_epsilon)
    else:
        value = clip_epsilon
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
        raise ValueError(f"{name} must be a number in [0, {upper}), got {clip_epsilon!r}.")
    if value < 0:
        raise ValueError(f"{name} must be non-negative, got {clip_epsilon!r}.")
    if not value < upper:
        if upper == 1.0:
            raise ValueError(
                f"{name} must be < 1 (to keep 1 - eps > 0), got {clip_epsilon!r}: it "
                f"must lie in [0, 1)."
            )
        raise ValueError(f"{name} must be finite, got {clip_epsilon!r}.")


def epsilon_sides(clip_epsilon) -> tuple:
    """``(low, high)`` of PPO's range ``[1 - low, 1 + high]``: the pair as given, or a
    single epsilon twice."""
    if isinstance(clip_epsilon, (tuple, list)):
        return clip_epsilon[0], clip_epsilon[1]
    return clip_epsilon, clip_epsilon


def is_tensor_epsilon(clip_epsilon) -> bool:
    """Whether ``clip_epsilon`` (or either side of a pair) is a tensor."""
    return any(isinstance(e, torch.Tensor) for e in epsilon_sides(clip_epsilon))


def log_epsilon_sides(clip_epsilon, dtype: torch.dtype | None = None) -> tuple:
    """PPO's log range ``(log(1-low), log(1+high))``, low side first as everywhere here
    (``low = high = eps`` for a single epsilon).

    A tensor epsilon gives 0-d tensors of ``dtype`` on its own device (a 0-d tensor mixes
    with tensors on any device); a number gives numbers: exact (float64) for
    ``dtype=None``, else rounded as ``dtype`` rounds them, so that a clamp to them and a
    comparison with them agree bit for bit.
    """
    low, high = epsilon_sides(clip_epsilon)
    if isinstance(low, torch.Tensor) or isinstance(high, torch.Tensor):
        low = torch.as_tensor(low).to(dtype=dtype).reshape(())
        high = torch.as_tensor(high).to(dtype=dtype).reshape(())
        return torch.log1p(-low), torch.log1p(high)
    if dtype is None:
        return math.log1p(-low), math.log1p(high)
    return _rounded_log_sides(host_sides(clip_epsilon), dtype)


def host_sides(clip_epsilon) -> float | tuple[float, float]:
    """A numeric epsilon as a float, a numeric pair as a tuple of floats (hashable, for
    the caches below)."""
    if isinstance(clip_epsilon, (tuple, list)):
        return float(clip_epsilon[0]), float(clip_epsilon[1])
    return float(clip_epsilon)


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
            tensor (a schedule's buffer: not value-checked, which would synchronise), or
            a pair ``(low, high)``: the range ``[1 - low, 1 + high]``.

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
    for name, bound in (("log_low", log_low), ("log_high", log_high)):
        if not isinstance(bound, torch.Tensor) or not bound.is_floating_point():
            raise ValueError(
                f"{name} must be a floating-point tensor, got "
                f"{getattr(bound, 'dtype', type(bound).__name__)}."
            )
    if log_low.shape != log_high.shape:
        raise ValueError(
            f"log_low and log_high must have one shape, got {tuple(log_low.shape)} and "
            f"{tuple(log_high.shape)}."
        )
    if not is_tensor_epsilon(clip_epsilon) and not torch.compiler.is_compiling():
        # a number: clamp to the sides as the tensor path computes them, two ops
        lower, upper = log_epsilon_sides(host_sides(clip_epsilon), log_low.dtype)
        return log_low.clamp(max=lower), log_high.clamp(min=upper)
    low, high = (
        torch.as_tensor(e, dtype=log_low.dtype, device=log_low.device)
        for e in epsilon_sides(clip_epsilon)
    )
    return (
        torch.minimum(log_low, torch.log1p(-low)),
        torch.maximum(log_high, torch.log1p(high)),
    )


@functools.lru_cache(maxsize=64)
def truncation_limits(clip_epsilon, dtype: torch.dtype, device: str):
    """``(min, max)`` of shape ``[2]`` that truncate stacked ``[log_low, log_high]`` (viewed
    as ``[2, 1, ...]``) in one clamp: the low side to at most ``log(1-low)``, the high one
    to at least ``log(1+high)``, as :func:`truncate_log_bounds` rounds them.
    ``clip_epsilon``: a float or a pair of floats (:func:`host_sides`)."""
    lower, upper = _rounded_log_sides(clip_epsilon, dtype)
    lo = torch.tensor([-math.inf, upper], dtype=dtype, device=device)
    hi = torch.tensor([lower, math.inf], dtype=dtype, device=device)
    return lo, hi


@functools.lru_cache(maxsize=64)
def _rounded_log_sides(clip_epsilon, dtype: torch.dtype) -> tuple[float, float]:
    """``(log(1-low), log(1+high))`` rounded as ``dtype`` rounds them: exact as numbers."""
    low, high = (torch.tensor(e, dtype=dtype) for e in epsilon_sides(clip_epsilon))
    return float(torch.log1p(-low)), float(torch.log1p(high))
