"""Diagonal Gaussian coordinates along the segment, in closed form.

A coordinate whitened by the old policy (``z = (x - loc) / scale``, old ``N(0, 1)``) has
``T = (x, x^2)`` and ``mu_old = (0, 1)``; the segment's point is ``N(m, s^2)`` with
``m = t z`` and ``s^2 = (1 - t)(1 + t z^2)``: the family of ``docs/math.rst``
(``gaussian_family_kl``) at ``tau = t``. Here for composites that mix Gaussian heads with
the numerically solved families; :func:`~torchrl_trgppo.gaussian_log_bounds` keeps its own
faster solver for Gaussian policies alone.
"""

from __future__ import annotations

import torch

from torchrl_trgppo.families.segment import SegmentPoint

__all__ = ["GaussianHead"]


class GaussianHead:
    """Whitened Gaussian coordinates ``z`` (``[*B, D]``, float64) as one segment head."""

    def __init__(self, z: torch.Tensor):
        self.z = z
        self.z2 = z * z

    def curvature(self) -> torch.Tensor:
        # v = (z, z^2 - 1), Fisher information diag(1, 2) in the mean parameters' dual
        return (self.z2 + 0.5 * (self.z2 - 1.0) ** 2).sum(-1)

    def lower_end(self) -> torch.Tensor:
        # s^2 = 0 at t = -1 / max z^2 (no end without coordinates away from the mode)
        return -1.0 / self.z2.amax(-1)

    def along(self, t: torch.Tensor, one_minus_t: torch.Tensor) -> SegmentPoint:
        t, omt = t.unsqueeze(-1), one_minus_t.unsqueeze(-1)
        z, z2 = self.z, self.z2
        opz = 1.0 + t * z2
        inside = ((omt > 0) & (opz > 0)).all(-1)
        s2 = (omt * opz).clamp_min(1e-300)
        m = t * z
        log_s2 = torch.log(omt.clamp_min(1e-300)) + torch.log(opz.clamp_min(1e-300))
        kl = 0.5 * ((1.0 + m * m) / s2 - 1.0 + log_s2)
        v2 = z2 - 1.0
        log_ratio = -0.5 * log_s2 - (z - m) ** 2 / (2.0 * s2) + 0.5 * z2
        # v^T Cov_t(T)^{-1} v for N(m, s^2): (v1^2 s^2 + (v2 - 2 m v1)^2 / 2) / s^4
        info = (z2 * s2 + 0.5 * (v2 - 2.0 * m * z) ** 2) / (s2 * s2)
        return SegmentPoint(kl.sum(-1), log_ratio.sum(-1), info.sum(-1), inside)
