"""The one solver of TRGPPO's range for exponential-family policies: the segment.

For a policy of an exponential family ``pi(a) = h(a) exp(theta . T(a) - A(theta))`` (mean
parameters ``mu = grad A(theta)``), the stationarity conditions of Eq. 3,

.. math::

    \\max / \\min_\\theta\\; \\log \\frac{\\pi_\\theta(a)}{\\pi_{old}(a)} \\quad
    \\text{s.t.}\\quad KL(\\pi_{old} \\| \\pi_\\theta) \\le \\delta,

put the extremal policy's mean parameters on the segment
``mu(t) = mu_old + t (T(a) - mu_old)``: ``t = 1 / (1 + lambda)`` in ``(0, 1)`` for the
upper bound, ``t = 1 / (1 - lambda)`` below 0 for the lower one (down to the edge of the
mean-parameter domain), ``lambda`` the multiplier. Along it, with ``v = T(a) - mu_old``,

.. math::

    \\log r(t) = (\\theta(t) - \\theta_{old}) \\cdot v - KL(t), \\qquad
    \\frac{d\\,KL}{dt} = t\\, v^\\top I_t^{-1} v, \\qquad
    \\frac{d \\log r}{dt} = (1 - t)\\, v^\\top I_t^{-1} v,

(``I_t`` the Fisher information of the segment's policy in its natural parameters)

and KL grows with ``|t|`` on either side, so the bound is the one root of
``KL(t) = delta`` on each side. The heads of a composite policy are independent given
the state: their KLs and log-ratios add, and the one multiplier gives them one ``t``.
``docs/math.rst`` (the segment theorem) proves it.

A family is a *head* here: an object with the methods of :class:`SegmentHead`, built from
plain tensors of one batch (no TorchRL). :mod:`torchrl_trgppo.families` holds the heads:
Gaussian coordinates and categorical heads in closed form, Dirichlet (and Beta) and Gamma
with their mean-to-natural maps solved by safeguarded Newton steps.

The solver runs a fixed number of safeguarded Newton steps on ``log KL - log delta`` in
a variable ``eta`` that maps the real line onto each side's interval (no data-dependent
loop, no host synchronisation), both sides stacked first; on the CPU, where reading a
value waits for nothing (``kl2clip.reads_are_free``), it and the numerical maps stop
once every iterate has settled (``MAP_SETTLED_STEP``).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

import torch

from torchrl_trgppo.kl2clip import reads_are_free, settled

# Where reads are free (kl2clip.reads_are_free) the segment solver and the numerical
# families' maps stop once every iterate's last step is at most this, relative: tighter
# than the closed-form solvers' kl2clip.SETTLED_STEP, because a map warm-started from
# the last call's solution and a segment KL that cancels to delta out of terms of order
# 1 converge more slowly than quadratically at small delta (1e-9 left 2e-9 relative on a
# Beta's bounds at delta = 1e-4, against 4e-11 between 24 and 150 fixed steps)
MAP_SETTLED_STEP = 1e-12

__all__ = [
    "SegmentHead",
    "SegmentPoint",
    "segment_delta_from_epsilon",
    "segment_log_bounds",
    "segment_needed_kl",
    "segment_point",
]

# Newton steps of the outer solve in eta, safeguarded by bisection, each with 6 warm
# Newton steps of a numerical family's map: 20 bring 2048 six-coordinate Betas
# (concentrations e^N(0,1)) within 1e-12 of a 150-step solve at delta = 0.01 to 1
# (tests/test_families.py checks the bounds against scipy to 1e-8); 4 more are margin
_SEGMENT_STEPS = 24
# eta's range on either side: t = sigmoid(eta) above reaches 1 - 1e-26, below the edge
# to the same relative distance (or |t| up to e^60 where the segment has no edge)
_MAX_ETA = 60.0
_MAX_DELTA = 10.0


class SegmentPoint(NamedTuple):
    """One head's part of the joint policy at ``t``: each ``t``'s shape.

    ``kl``: its ``KL(old || new)``; ``log_ratio``: ``log pi_t(a) / pi_old(a)``;
    ``info``: ``v^T I_t^{-1} v``, whence the slopes ``d KL / dt = t info`` and
    ``d log r / dt = (1 - t) info``; ``inside``: whether ``mu(t)`` lies inside the
    mean-parameter domain (the rest is then meaningless)."""

    kl: torch.Tensor
    log_ratio: torch.Tensor
    info: torch.Tensor
    inside: torch.Tensor


class SegmentHead(Protocol):
    """What the solver needs of a family, summed over the head's coordinates.

    ``curvature()``: ``v^T I^{-1} v`` of the old policy (``I`` its Fisher information in
    the natural parameters), ``[*batch]``; the KL along the segment is
    ``curvature t^2 / 2 + O(t^3)``, the solver's start.

    ``along(t, one_minus_t)``: the :class:`SegmentPoint` at ``t`` (``[*side, *batch]``;
    ``one_minus_t`` passed apart to keep its digits next to ``t = 1``). A head whose map
    from mean to natural parameters is solved numerically starts from its previous
    call's solution (the solver's iterates move little once near the root) and may have
    a ``restart()``, which the solver calls as a solve begins.
    """

    def curvature(self) -> torch.Tensor: ...

    def along(self, t: torch.Tensor, one_minus_t: torch.Tensor) -> SegmentPoint: ...


def segment_point(heads, t: torch.Tensor, one_minus_t: torch.Tensor) -> SegmentPoint:
    """The joint policy's :class:`SegmentPoint` at ``t``: the heads' KLs, log-ratios and
    slopes summed, inside where every head is."""
    points = [head.along(t, one_minus_t) for head in heads]
    total = [sum(p[i] for p in points[1:]) + points[0][i] for i in range(3)]
    inside = points[0].inside
    for p in points[1:]:
        inside = inside & p.inside
    return SegmentPoint(*total, inside)


def lower_end(heads) -> torch.Tensor | None:
    """The segment's lower end nearest 0 among the heads that know theirs in closed form
    (``lower_end()``: the Gaussian's ``-1 / max z^2``, a categorical head's ``-1 / a``),
    or None."""
    ends = [head.lower_end() for head in heads if hasattr(head, "lower_end")]
    if not ends:
        return None
    out = ends[0]
    for end in ends[1:]:
        out = torch.maximum(out, end)
    return out


def _t_of_eta(eta: torch.Tensor, upper: torch.Tensor, end: torch.Tensor | None):
    # above: t = sigmoid(eta) in (0, 1); below: t = end sigmoid(eta) where a head knows
    # its end (the pole then lies at eta -> inf, where Newton on log KL is well behaved),
    # else t = -exp(eta), the whole negative axis (an edge then shows as `inside` False,
    # which the bracket treats as beyond the root: KL grows without bound towards it)
    y, ym = torch.sigmoid(eta), torch.sigmoid(-eta)
    t_low, dt_low = -torch.exp(eta), -torch.exp(eta)
    if end is not None:
        finite = torch.isfinite(end)
        end = torch.where(finite, end, -1.0)
        t_low = torch.where(finite, end * y, t_low)
        dt_low = torch.where(finite, end * y * ym, dt_low)
    t = torch.where(upper, y, t_low)
    return t, torch.where(upper, ym, 1.0 - t_low), torch.where(upper, y * ym, dt_low)


def _bisect(low, high, upper, end):
    # the bracket's midpoint in eta or in t, whichever is the larger eta: in eta alone a
    # root next to a head's edge (f = inf beyond it) is approached by halving from a far
    # low end, one bit per step; in t alone the digits of 1 - t near t = 1 are lost
    mid = (low + high) * 0.5
    t_low, _, _ = _t_of_eta(low, upper, end)
    t_high, _, _ = _t_of_eta(high, upper, end)
    t_mid = (t_low + t_high) * 0.5
    if end is None:
        scale = torch.ones_like(t_mid)
    else:
        scale = torch.where(torch.isfinite(end), -end, 1.0)
    y = torch.where(upper, t_mid, -t_mid / scale)
    logit = torch.log(y) - torch.log1p(-y)
    by_t = torch.where(upper, logit, torch.log(y))
    if end is not None:
        by_t = torch.where(upper | ~torch.isfinite(end), by_t, logit)
    return torch.where(torch.isfinite(by_t), torch.maximum(mid, by_t), mid)


def _solve(heads, f_of, eta, upper, steps: int, end):
    """Roots of the increasing ``f_of(point, t, 1 - t) -> (f, df/dt)`` in ``eta`` by safeguarded
    Newton steps: a bracket of the largest ``eta`` seen with ``f < 0`` and the smallest
    with ``f > 0`` (outside the domain or not finite counts as ``f > 0``), from
    ``[-_MAX_ETA, _MAX_ETA]``; a step that leaves it, or is not finite, bisects it
    (:func:`_bisect`)."""
    low = torch.full_like(eta, -_MAX_ETA)
    high = torch.full_like(eta, _MAX_ETA)
    for head in heads:  # a numerical family's map takes its far steps again
        if hasattr(head, "restart"):
            head.restart()
    early = reads_are_free(eta)
    for _ in range(steps):
        t, omt, dt = _t_of_eta(eta, upper, end)
        point = segment_point(heads, t, omt)
        f, slope = f_of(point, t, omt)
        ok = point.inside & torch.isfinite(f)
        f = torch.where(ok, f, math.inf)
        low = torch.where(f < 0, torch.maximum(low, eta), low)
        high = torch.where(f > 0, torch.minimum(high, eta), high)
        new = eta - f / (slope * dt)
        bad = ~torch.isfinite(new) | (new < low) | (new > high)
        new = torch.where(bad, _bisect(low, high, upper, end), new)
        new = torch.where(f == 0, eta, new)
        eta, old = new, eta
        if early and settled(old, new, MAP_SETTLED_STEP):
            break
    # the last iterate where it is inside, else the bracket's inner end (KL < delta)
    t, omt, _ = _t_of_eta(eta, upper, end)
    point = segment_point(heads, t, omt)
    f, _ = f_of(point, t, omt)
    ok = point.inside & torch.isfinite(f)
    return torch.where(ok, eta, low)


def _check_delta(delta, like: torch.Tensor, validate: bool) -> torch.Tensor:
    if isinstance(delta, bool) or not isinstance(delta, (int, float, torch.Tensor)):
        raise ValueError(f"delta must be a positive float or tensor, got {delta!r}.")
    delta_t = torch.as_tensor(delta, dtype=like.dtype, device=like.device)
    if isinstance(delta, torch.Tensor):
        if validate and not bool(
            (torch.isfinite(delta_t) & (delta_t >= 0) & (delta_t <= _MAX_DELTA)).all()
        ):
            raise ValueError(
                f"delta must be non-negative, finite and at most {_MAX_DELTA} everywhere."
            )
        return delta_t
    if not (math.isfinite(float(delta)) and 0 < float(delta) <= _MAX_DELTA):
        raise ValueError(f"delta must be positive and at most {_MAX_DELTA}, got {delta!r}.")
    return delta_t


def _start(t: torch.Tensor, upper: torch.Tensor, end: torch.Tensor | None) -> torch.Tensor:
    # eta of a first |t| (kept inside (0, 1/2], where every head's segment is), through
    # _t_of_eta's map on each side: below, t = end sigmoid(eta) where a head knows its
    # end (a far end, a Gaussian coordinate near its mode, would otherwise put the first
    # point far beyond a numerical head's edge), else t = -exp(eta)
    tq = t.clamp(1e-20, 0.5)
    low = torch.log(tq)
    if end is not None:
        finite = torch.isfinite(end)
        y = (tq / torch.where(finite, -end, 1.0)).clamp(1e-30, 0.5)
        low = torch.where(finite, torch.log(y) - torch.log1p(-y), low)
    return torch.where(upper, torch.log(tq) - torch.log1p(-tq), low)


def segment_log_bounds(
    heads, delta, *, steps: int = _SEGMENT_STEPS, validate: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """TRGPPO's log clipping range (Eq. 3) for the joint policy of ``heads``, before the
    truncation: the roots of ``KL(t) = delta`` on either side of the segment.

    Args:
        heads: the :class:`SegmentHead` s of one batch (one or more), float64, batch
            shape ``B``.
        delta: the trust-region radius, a positive float or a tensor broadcasting
            against ``B``.
        steps: the outer Newton steps (the default reaches float64 round-off).
        validate: check ``delta`` (one host synchronisation for a tensor).

    Returns:
        ``(log_low, log_high)`` of shape ``B`` (float64): ``log_low <= 0 <= log_high``.

    Example:
        >>> import torch
        >>> from torchrl_trgppo.families import BetaHead
        >>> def one(x):  # one sample of one coordinate: [B, n] = [1, 1]
        ...     return torch.tensor([[x]], dtype=torch.float64)
        >>> head = BetaHead(one(2.0), one(3.0), one(0.7))  # Beta(2, 3) at 0.7
        >>> log_low, log_high = segment_log_bounds([head], 0.05)
        >>> [round(float(x), 4) for x in (log_low.exp()[0], log_high.exp()[0])]
        [0.5608, 1.4736]
    """
    heads = list(heads)
    if not heads:
        raise ValueError("segment_log_bounds needs at least one head.")
    curvature = sum(head.curvature() for head in heads)
    delta_t = _check_delta(delta, curvature, validate)
    batch = torch.broadcast_shapes(curvature.shape, delta_t.shape)
    upper = torch.tensor([False, True], device=curvature.device).view(2, *([1] * len(batch)))
    target = delta_t.expand(batch)
    end = lower_end(heads)
    # the second-order estimate KL ~ curvature t^2 / 2
    eta = _start(torch.sqrt(2.0 * target / curvature.clamp_min(1e-300)), upper, end)
    eta = eta.expand(2, *batch).clone()
    log_delta = torch.log(target.clamp_min(1e-300))

    def f_of(point, t, omt):
        kl = point.kl.clamp_min(1e-300)
        return torch.log(kl) - log_delta, t * point.info / kl

    eta = _solve(heads, f_of, eta, upper, steps, end)
    t, omt, _ = _t_of_eta(eta, upper, end)
    log_ratio = segment_point(heads, t, omt).log_ratio
    # delta = 0 (an annealed eps = 0): the empty range
    log_ratio = torch.where(target > 0, log_ratio, torch.zeros_like(log_ratio))
    log_low, log_high = log_ratio.unbind(0)
    return log_low.clamp(max=0.0), log_high.clamp(min=0.0)


def segment_needed_kl(
    heads,
    advantage: torch.Tensor,
    log_low: float | torch.Tensor,
    log_high: float | torch.Tensor,
    *,
    steps: int = _SEGMENT_STEPS,
) -> torch.Tensor:
    """Per sample, the KL :func:`segment_delta_from_epsilon` takes the largest of (0 for
    the samples it leaves out), ``B``, float64."""
    return _needed_kl(heads, advantage, log_low, log_high, steps)


def segment_delta_from_epsilon(
    heads,
    advantage: torch.Tensor,
    log_low: float | torch.Tensor,
    log_high: float | torch.Tensor,
    *,
    dim: int | None = None,
    steps: int = _SEGMENT_STEPS,
) -> torch.Tensor:
    """``delta="auto"`` along the segment, per batch: the paper's discrete rule (Section
    5.2) read sample by sample.

    Each sample needs the KL at which its joint ratio reaches PPO's on the side its
    advantage points to (``log_high = log(1 + eps)`` for ``A > 0``, ``log_low =
    log(1 - eps)`` for ``A < 0``), at the cheapest policy that reaches it: the segment's
    point where ``log r(t)`` equals that side. ``delta`` is the largest of those over the
    batch (samples with ``A = 0`` left out), so no sample's range is narrower than PPO's
    on its advantage's side before the truncation. A sample whose ratio cannot reach the
    side (categorical heads alone, whose ratio stops at ``1 / prod p``) is left out.

    Args:
        heads: the :class:`SegmentHead` s of the batch, batch shape ``B``.
        advantage: one per sample, ``B.numel()`` elements.
        log_low, log_high: PPO's log-range.
        dim: reduce over this dimension of ``B`` only (per run), keeping it with size 1.

    Returns:
        A 0-d float64 tensor (with ``dim``: ``B`` with that dimension of size 1).
    """
    kl = _needed_kl(heads, advantage, log_low, log_high, steps)
    if dim is None:
        return kl.amax() if kl.numel() else kl.new_zeros(())
    return kl.amax(dim, keepdim=True)


def _needed_kl(heads, advantage, log_low, log_high, steps):
    heads = list(heads)
    curvature = sum(head.curvature() for head in heads)
    batch = curvature.shape
    adv = advantage.reshape(batch).to(device=curvature.device)
    up = adv > 0
    dtype = curvature.dtype
    target = torch.where(
        up, torch.as_tensor(log_high, dtype=dtype), -torch.as_tensor(log_low, dtype=dtype)
    )
    upper = torch.stack([torch.zeros_like(up), torch.ones_like(up)])

    sign = torch.where(upper, 1.0, -1.0).to(dtype)

    def f_of(point, t, omt):
        # sign * log r - |target|: increasing in eta on either side
        return sign * point.log_ratio - target, sign * omt * point.info

    end = lower_end(heads)
    # the first-order estimate log r ~ curvature t
    eta = _start(target / curvature.clamp_min(1e-300), upper, end).expand(2, *batch).clone()
    eta = _solve(heads, f_of, eta, upper, steps, end)
    t, omt, _ = _t_of_eta(eta, upper, end)
    point = segment_point(heads, t, omt)
    kl = torch.where(up, point.kl[1], point.kl[0])
    reached = torch.where(up, point.log_ratio[1], -point.log_ratio[0])
    usable = (adv != 0) & (reached >= target * (1 - 1e-6)) & torch.isfinite(kl)
    return torch.where(usable, kl, torch.zeros_like(kl))
