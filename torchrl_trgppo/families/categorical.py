"""Categorical heads along the segment, in closed form (Bernoulli and multi-binary too).

A head's sufficient statistic is the taken action's one-hot vector, so the segment moves
the taken action's probability from ``p`` to ``q = p + t (1 - p) = p (1 + t a)``,
``a = (1 - p) / p``, and rescales the others by ``1 - t``: the optimum of Eq. 4 at that
multiplier. Only the taken action's old log-probability is read. A multi-binary action
(``Independent(Bernoulli, 1)``) is one such head per coordinate.
"""

from __future__ import annotations

import torch

from torchrl_trgppo.families.segment import SegmentPoint

__all__ = ["CategoricalHead"]


class CategoricalHead:
    """The old log-probabilities of each head's taken action, ``[*B, M]`` (float64, ``<=
    0``), as one segment head."""

    def __init__(self, log_prob: torch.Tensor):
        lp = log_prob.clamp(max=0.0)
        self.p = lp.exp()
        self.one_m_p = -torch.expm1(lp)
        self.a = torch.expm1(-lp) + 0.0  # (1 - p) / p, exact as p -> 1

    def curvature(self) -> torch.Tensor:
        return self.a.sum(-1)

    def lower_end(self) -> torch.Tensor:
        # q = 0 at t = -1 / a of the head with the largest a (the rarest action)
        return -1.0 / self.a.amax(-1)

    def along(self, t: torch.Tensor, one_minus_t: torch.Tensor) -> SegmentPoint:
        t, omt = t.unsqueeze(-1), one_minus_t.unsqueeze(-1)
        opx = 1.0 + t * self.a
        inside = ((omt > 0) & (opx > 0)).all(-1)
        log_opx = torch.log(opx.clamp_min(1e-300))
        log_omt = torch.log(omt.clamp_min(1e-300))
        kl = -self.p * log_opx - self.one_m_p * log_omt
        info = self.a / (omt * opx)  # v^T I_t^{-1} v of the taken action's indicator
        return SegmentPoint(kl.sum(-1), log_opx.sum(-1), info.sum(-1), inside)
