"""Dirichlet (and Beta) policies along the segment: the mean-to-natural map by Newton.

A Dirichlet of concentrations ``alpha`` (``K`` of them) has ``T(x) = log x``, natural
parameters ``alpha - 1`` and mean parameters ``mu = psi(alpha) - psi(alpha_0)``
(``alpha_0 = sum alpha``); its mean-parameter domain is ``sum exp(mu) < 1`` (Jensen's
inequality, with the simplex's image ``log x`` as its edge). A Beta of
``(concentration1, concentration0)`` is the Dirichlet of ``K = 2`` at ``(x, 1 - x)``.

The map from ``mu`` back to ``alpha`` has no closed form: it is the root of
``psi(alpha) - psi(alpha_0) = mu``, solved by Newton steps on ``log alpha`` whose
Jacobian, ``diag(psi'(alpha)) - psi'(alpha_0) 1 1^T`` (the Fisher information), is
inverted by the Sherman-Morrison formula (Minka, *Estimating a Dirichlet distribution*,
2000, for the structure); each relative step is capped at ``e^2`` so that a far start
cannot leave the positive orthant. torch has no inverse digamma or Dirichlet moment
matching, hence this file.
"""

from __future__ import annotations

import torch

from torchrl_trgppo.families.segment import MAP_SETTLED_STEP, SegmentPoint
from torchrl_trgppo.kl2clip import reads_are_free, settled

__all__ = ["BetaHead", "DirichletHead", "dirichlet_mean_to_natural"]

# Newton steps per call from the previous call's solution: 6 in a solve's first calls,
# where the solver's iterates still move far, then 2 (its iterates move little near the
# root, and the map converges quadratically from there); 30 from the old policy's
# concentrations in the first call of all
_WARM_STEPS = 6
_WARM_CALLS = 6
_NEAR_STEPS = 2
_COLD_STEPS = 30
_MAX_LOG_STEP = 2.0


# The K concentrations of a Dirichlet lie along the FIRST dimension here: torch sums a
# short last dimension about 15 times slower than it adds the slabs of a first one
# (1.2 ms against 0.08 ms for 49k float64 values with K = 2, one thread), and the Newton
# steps sum over K several times each.


def _fisher_solve(alpha: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``I(alpha)^{-1} w`` over the first dimension (``K``), ``I = diag(q) - c 1 1^T``,
    ``q = psi'(alpha)``, ``c = psi'(alpha_0)``: ``w / q + c (sum w / q) / (1 - c sum 1 /
    q) / q``."""
    q = torch.polygamma(1, alpha)
    c = torch.polygamma(1, alpha.sum(0))
    wq = w / q
    denom = 1.0 - c * (1.0 / q).sum(0)
    return wq + (c * wq.sum(0) / denom) / q


def dirichlet_mean_to_natural(mu: torch.Tensor, alpha: torch.Tensor, steps: int) -> torch.Tensor:
    """The concentrations whose ``psi(alpha) - psi(alpha_0)`` is ``mu`` (``[K, ...]``, the
    ``K`` concentrations first), by ``steps`` capped Newton steps on ``log alpha`` from
    ``alpha`` (fewer where every one has settled: :func:`~torchrl_trgppo.kl2clip.settled`)."""
    log_alpha = torch.log(alpha)
    early = reads_are_free(log_alpha)
    for _ in range(steps):
        alpha = torch.exp(log_alpha)
        g = torch.digamma(alpha) - torch.digamma(alpha.sum(0)) - mu
        step = (_fisher_solve(alpha, g) / alpha).clamp(-_MAX_LOG_STEP, _MAX_LOG_STEP)
        new = log_alpha - torch.where(torch.isfinite(step), step, 0.0)
        log_alpha, old = new, log_alpha
        if early and settled(old, new, MAP_SETTLED_STEP):
            break
    return torch.exp(log_alpha)


def _log_partition(alpha: torch.Tensor) -> torch.Tensor:
    return torch.lgamma(alpha).sum(0) - torch.lgamma(alpha.sum(0))


class DirichletHead:
    """Dirichlet coordinates as one segment head.

    Args:
        concentration: the old policy's ``alpha``, ``[*B, n, K]`` (``n`` independent
            Dirichlets per sample), float64.
        log_action: ``log x`` of the taken actions, same shape (each ``x`` clamped away
            from 0 by the caller: an action on the simplex's edge has no density).
    """

    def __init__(self, concentration: torch.Tensor, log_action: torch.Tensor):
        # [K, 1, *B, n]: the concentrations first, then a place for the solver's sides
        alpha = concentration.movedim(-1, 0).unsqueeze(1).contiguous()
        self.alpha_old = alpha
        self.mu_old = torch.digamma(alpha) - torch.digamma(alpha.sum(0))
        self.v = log_action.movedim(-1, 0).unsqueeze(1) - self.mu_old
        self.log_partition_old = _log_partition(alpha)
        self.last = None  # the last solution, the next start ([K, *side, *B, n])
        self.calls = 0

    def restart(self) -> None:
        """A new solve begins: the next calls take the far steps again."""
        self.calls = 0

    @property
    def alpha(self) -> torch.Tensor | None:
        """The last call's concentrations, ``[*side, *B, n, K]``."""
        return None if self.last is None else self.last.movedim(0, -1)

    def curvature(self) -> torch.Tensor:
        return (self.v * _fisher_solve(self.alpha_old, self.v)).sum(0).sum(-1).squeeze(0)

    def along(self, t: torch.Tensor, one_minus_t: torch.Tensor) -> SegmentPoint:
        t, omt = t[None, ..., None], one_minus_t[None, ..., None]
        v = self.v
        # mu(t), from whichever end is nearer (its digits next to t = 1)
        mu = torch.where(t <= 0.5, self.mu_old + t * v, (self.mu_old + v) - omt * v)
        inside_each = torch.logsumexp(mu, 0) < 0
        mu = torch.where(inside_each, mu, self.mu_old)
        if self.last is None or self.last.shape != mu.shape:
            start, steps = self.alpha_old.expand(mu.shape), _COLD_STEPS
        else:
            start = self.last
            steps = _WARM_STEPS if self.calls < _WARM_CALLS else _NEAR_STEPS
        self.calls += 1
        alpha = dirichlet_mean_to_natural(mu, start, steps)
        self.last = alpha
        d_theta = alpha - self.alpha_old
        kl = _log_partition(alpha) - self.log_partition_old - (d_theta * self.mu_old).sum(0)
        lin = (d_theta * v).sum(0)
        info = (v * _fisher_solve(alpha, v)).sum(0)
        # log r = (theta - theta_old) . v - KL
        inside = inside_each.all(-1)
        return SegmentPoint(kl.sum(-1), (lin - kl).sum(-1), info.sum(-1), inside)


class BetaHead(DirichletHead):
    """Beta coordinates as one segment head: the Dirichlet of ``(x, 1 - x)``.

    Args:
        concentration1, concentration0: the old ``Beta``'s, ``[*B, n]`` (float64).
        action: the taken ``x``, same shape, clamped into ``(tiny, 1 - eps)`` of
            ``action_dtype`` (a float32 sample may round to 0 or 1, where the density
            has no finite log).
    """

    def __init__(self, concentration1, concentration0, action, action_dtype=torch.float64):
        finfo = torch.finfo(action_dtype)
        x = action.clamp(finfo.tiny, 1.0 - finfo.eps)
        log_x = torch.stack([torch.log(x), torch.log1p(-x)], -1)
        super().__init__(torch.stack([concentration1, concentration0], -1), log_x)
