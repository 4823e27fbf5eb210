"""Gamma policies along the segment: the mean-to-natural map by Newton.

A Gamma of shape ``k`` and rate ``b`` has ``T(x) = (log x, x)``, natural parameters
``(k - 1, -b)``, log-partition ``lgamma(k) - k log b`` and mean parameters
``(psi(k) - log b, k / b)``; its mean-parameter domain is ``E x > 0``,
``E log x < log E x`` (Jensen). The map back: ``log k - psi(k) = log E x - E log x``,
solved by Newton steps on ``log k`` from Minka's closed-form estimate (*Estimating a
Gamma distribution*, 2002), then ``b = k / E x``. The action is taken in units of the old
rate (``x b_old``, old rate 1): the KL and the ratio do not change, the numbers stay
near 1. torch has no Gamma moment matching, hence this file.
"""

from __future__ import annotations

import torch

from torchrl_trgppo.families.segment import MAP_SETTLED_STEP, SegmentPoint
from torchrl_trgppo.kl2clip import reads_are_free, settled

__all__ = ["GammaHead", "gamma_shape_from_log_gap"]

# from Minka's estimate (within 1.5%) Newton's quadratic steps reach float64 round-off in 3
_NEWTON_STEPS = 4


def gamma_shape_from_log_gap(c: torch.Tensor, steps: int = _NEWTON_STEPS) -> torch.Tensor:
    """The shape ``k`` with ``log k - psi(k) = c`` (``c > 0``): Minka's estimate
    ``(3 - c + sqrt((c - 3)^2 + 24 c)) / (12 c)`` (within 1.5%), then ``steps`` Newton
    steps on ``log k``."""
    k = (3.0 - c + torch.sqrt((c - 3.0) ** 2 + 24.0 * c)) / (12.0 * c)
    log_k = torch.log(k)
    early = reads_are_free(log_k)
    for _ in range(steps):
        k = torch.exp(log_k)
        g = log_k - torch.digamma(k) - c
        slope = 1.0 - k * torch.polygamma(1, k)  # d g / d log k < 0
        step = (g / slope).clamp(-2.0, 2.0)
        new = log_k - torch.where(torch.isfinite(step), step, 0.0)
        log_k, old = new, log_k
        if early and settled(old, new, MAP_SETTLED_STEP):
            break
    return torch.exp(log_k)


def _info(k, b, v1, v2):
    # v^T I^{-1} v, I = [[psi'(k), 1/b], [1/b, k/b^2]] in the natural parameters
    h11 = torch.polygamma(1, k)
    det = (k * h11 - 1.0) / (b * b)
    return ((k / (b * b)) * v1 * v1 - 2.0 / b * v1 * v2 + h11 * v2 * v2) / det


class GammaHead:
    """Gamma coordinates as one segment head.

    Args:
        concentration, rate: the old ``Gamma``'s, ``[*B, n]`` (float64).
        action: the taken ``x > 0``, same shape (clamped to the dtype's ``tiny``).
        action_dtype: the stored action's dtype, for the clamp.
    """

    def __init__(self, concentration, rate, action, action_dtype=torch.float64):
        x = (action * rate).clamp_min(torch.finfo(action_dtype).tiny)
        self.k_old = concentration
        self.mu_old = (torch.digamma(concentration), concentration)
        self.v = (torch.log(x) - self.mu_old[0], x - concentration)
        self.log_partition_old = torch.lgamma(concentration)

    def curvature(self) -> torch.Tensor:
        return _info(self.k_old, torch.ones_like(self.k_old), *self.v).sum(-1)

    def along(self, t: torch.Tensor, one_minus_t: torch.Tensor) -> SegmentPoint:
        t, omt = t.unsqueeze(-1), one_minus_t.unsqueeze(-1)
        (u0, m0), (v1, v2) = self.mu_old, self.v
        near = t <= 0.5
        u = torch.where(near, u0 + t * v1, (u0 + v1) - omt * v1)
        m = torch.where(near, m0 + t * v2, (m0 + v2) - omt * v2)
        log_m = torch.log(m.clamp_min(1e-300))
        gap = log_m - u
        ok = (m > 0) & (gap > 0)
        inside = ok.all(-1)
        gap = torch.where(ok, gap, 1.0)
        k = gamma_shape_from_log_gap(gap)
        b = k / torch.where(ok, m, 1.0)
        d1, d2 = k - self.k_old, -(b - 1.0)
        log_partition = torch.lgamma(k) - k * torch.log(b)
        kl = log_partition - self.log_partition_old - d1 * u0 - d2 * m0
        lin = d1 * v1 + d2 * v2
        info = _info(k, b, v1, v2)
        # log r = (theta - theta_old) . v - KL
        return SegmentPoint(kl.sum(-1), (lin - kl).sum(-1), info.sum(-1), inside)
