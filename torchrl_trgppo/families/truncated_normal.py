"""Truncated normal policies along the segment: moments by quadrature, the map by Newton.

On a fixed support ``[low, high]`` the truncated normals are an exponential family with
``T(x) = (x, x^2)`` and natural parameters ``theta = (loc / scale^2, -1 / (2 scale^2))``:
the class TorchRL's ``TruncatedNormal`` spans is ``theta_2 < 0``, its closure
``theta_2 <= 0`` adds the exponentially tilted uniforms (``scale -> inf``). The head works
in the old policy's standardised coordinates ``u = (x - c) / w``, ``c`` and ``w`` the old
truncated normal's own mean and standard deviation (:func:`old_coordinates`): the
statistics ``(u, u^2)`` then stay of order 1 and far from collinear whatever the support,
a tail 30 scales away included.

**Two regimes along the segment.** The segment's mean parameters
``m(t) = m_old + t (T(a) - m_old)`` are a truncated normal's while ``m_2`` stays below
the second moment of the tilted uniform of mean ``m_1``, ``m_2^{tu}(m_1)`` (at a fixed
mean, ``m_2`` grows with ``theta_2``). Beyond it (an old policy wide against its
support, the segment asking for more spread than any truncated normal of that mean has)
the constraint ``theta_2 <= 0`` is active, and the Karush-Kuhn-Tucker point of Eq. 3 over
the class is the tilted uniform of mean ``m_1(t)``: its multiplier for ``theta_2 <= 0``
is ``(m_2(t) - m_2^{tu}) / t``, positive on both sides of ``t = 0`` exactly there. The
solver's conditions hold in both regimes (``d KL / dt = t v^T I^{-1} v`` with the
regime's free coordinates), and they meet continuously where ``theta_2 = 0``. The range
is then the supremum over the class (reached as ``scale -> inf``); ``docs/math.rst`` (the
truncated normal) derives it.

**Moments by Gauss-Legendre quadrature** on the part of the support where
``theta . T(u)`` lies within ``_SPAN`` of its maximum (the rest holds less than
``e^-40`` of the mass: the density is log-concave): 48 nodes integrate the exponential of
a quadratic that falls by at most ``_SPAN`` on either side of its peak to float64
round-off (32 leave 1e-10), the five power sums in one matrix product. The class's edge
has closed-form moments (:func:`tilted_uniform_moments`). The ``erf`` closed forms of
truncated-normal moments lose every digit where the support lies in a far tail of
the untruncated normal or ``scale`` is large against the support (both happen along the
segment), the quadrature loses none. torch has neither, hence this file.
"""

from __future__ import annotations

import numpy as np
import torch

from torchrl_trgppo.families.segment import MAP_SETTLED_STEP, SegmentPoint
from torchrl_trgppo.kl2clip import reads_are_free, settled

__all__ = [
    "TruncatedNormalHead",
    "natural_parameters",
    "old_coordinates",
    "tilted_uniform_moments",
    "truncated_normal_kl",
    "truncated_normal_moments",
]

_NODES = 48
_SPAN = 40.0
# Newton steps per call: from the moment-matched normal (the first call) or from the
# previous call's solution, as the Dirichlet's map
_COLD_STEPS = 30
_WARM_STEPS = 8
_WARM_CALLS = 6
_NEAR_STEPS = 3
# a map's residual, in standard deviations of the statistic, below which it has converged
_CONVERGED = 1e-6
_nodes_cache: dict = {}


def _gauss_legendre(dtype, device):
    # the nodes xi and the weighted powers w_i xi_i^k, k = 0..4, as one [nodes, 5] matrix:
    # the moments are then one matrix product
    key = (dtype, device)
    if key not in _nodes_cache:
        x, w = np.polynomial.legendre.leggauss(_NODES)
        powers = w[:, None] * x[:, None] ** np.arange(5)
        _nodes_cache[key] = (
            torch.as_tensor(x, dtype=dtype, device=device),
            torch.as_tensor(powers, dtype=dtype, device=device),
        )
    return _nodes_cache[key]


class Moments:
    """What the family needs of ``theta``: the log-partition ``A`` and the mean and
    covariance of ``T(y) = (y, y^2)`` (the Fisher information), each ``theta``'s shape."""

    def __init__(self, log_partition, m1, m2, c11, c12, c22):
        self.log_partition = log_partition
        self.m1, self.m2 = m1, m2
        self.c11, self.c12, self.c22 = c11, c12, c22


def truncated_normal_moments(theta1, theta2, low, high) -> Moments:
    """:class:`Moments` of the density ``exp(theta1 y + theta2 y^2 - A)`` on ``[low,
    high]`` (``theta2 <= 0``; float64 tensors that broadcast), by Gauss-Legendre
    quadrature over the part where the exponent lies within ``_SPAN`` of its maximum."""
    nodes, powers = _gauss_legendre(theta1.dtype, theta1.device)
    # the maximum of the concave exponent g over the support, and the half-width around
    # it beyond which g has fallen by more than _SPAN (a bound from g's slope there and
    # from its curvature, whichever is the tighter)
    edge = torch.where(theta1 >= 0, torch.inf, -torch.inf)
    vertex = torch.where(theta2 < 0, theta1 / (-2.0 * theta2), edge)
    peak = torch.maximum(torch.minimum(vertex, high), low)
    slope = (theta1 + 2.0 * theta2 * peak).abs()
    width = torch.minimum(_SPAN / slope, torch.sqrt(_SPAN / (-theta2).clamp_min(1e-300)))
    a = torch.maximum(peak - width, low)
    b = torch.minimum(peak + width, high)
    half = (b - a) * 0.5
    mid = (a + b) * 0.5
    # g - g(peak) at y = mid + half xi, a quadratic in xi: c0 + c1 xi + c2 xi^2
    g_peak = theta1 * peak + theta2 * peak * peak
    c0 = theta1 * mid + theta2 * mid * mid - g_peak
    c1 = half * (theta1 + 2.0 * theta2 * mid)
    c2 = theta2 * half * half
    # at most 0 on the window (0 at the peak): exp needs no shift
    e = torch.exp(c0.unsqueeze(-1) + nodes * (c1.unsqueeze(-1) + nodes * c2.unsqueeze(-1)))
    raw = e @ powers  # sum_i w_i e_i xi_i^k, k = 0..4
    mass = raw[..., 0]
    k1, k2, k3, k4 = (raw[..., k] / mass for k in range(1, 5))
    # central moments of xi, then of (y, y^2) with y = mid + half xi
    var = (k2 - k1 * k1).clamp_min(0.0)
    cov = k3 - k1 * k2  # Cov(xi, xi^2)
    var2 = (k4 - k2 * k2).clamp_min(0.0)  # Var(xi^2)
    m1 = mid + half * k1
    m2 = mid * mid + 2.0 * mid * half * k1 + half * half * k2
    c11 = half * half * var
    c12 = half * half * (2.0 * mid * var + half * cov)
    c22 = half * half * (4.0 * mid * mid * var + 4.0 * mid * half * cov + half * half * var2)
    log_partition = g_peak + torch.log(mass) + torch.log(half)
    return Moments(log_partition, m1, m2, c11, c12, c22)


# the series of g(s) = 1 / (1 - e^-s) - 1 / s (Bernoulli numbers) and of its derivative,
# taken below |s| = 0.3, where the closed forms cancel (their error there is 1e-17)
_G_SERIES = (1 / 12, -1 / 720, 1 / 30240, -1 / 1209600, 1 / 47900160, -691 / 1307674368000)
_SERIES_BELOW = 0.3


def tilted_uniform_moments(tilt, low, high) -> Moments:
    """:class:`Moments` (``log_partition``, ``m1``, ``m2``, ``c11``; the rest None) of the
    density ``exp(tilt y - A)`` on ``[low, high]``, the class's edge ``theta_2 = 0``, in
    closed form: with ``L = high - low`` and ``s = tilt L``, ``m_1 = low + L g(s)``,
    ``Var = L^2 g'(s)``, ``A = tilt * (high or low) + log L + log((1 - e^{-|s|}) / |s|)``."""
    width = high - low
    s = tilt * width
    small = s.abs() < _SERIES_BELOW
    s_big = torch.where(small, torch.ones_like(s), s)
    s_small = torch.where(small, s, torch.zeros_like(s))
    g_big = -1.0 / torch.expm1(-s_big) - 1.0 / s_big
    h_big = 1.0 / (s_big * s_big) - 0.25 / torch.sinh(0.5 * s_big).square()
    sq = s_small * s_small
    g_small, h_small = torch.full_like(s, 0.5), torch.zeros_like(s)
    power = torch.ones_like(s)  # s^(2k)
    for k, c in enumerate(_G_SERIES):
        g_small = g_small + c * power * s_small
        h_small = h_small + (2 * k + 1) * c * power
        power = power * sq
    g = torch.where(small, g_small, g_big)
    h = torch.where(small, h_small, h_big)
    m1 = low + width * g
    c11 = width * width * h
    a = s.abs()
    a_safe = torch.where(a > 0, a, torch.ones_like(a))
    log_shape = torch.where(a > 0, torch.log(-torch.expm1(-a_safe) / a_safe), -0.5 * a)
    log_partition = torch.where(tilt > 0, tilt * high, tilt * low) + torch.log(width) + log_shape
    return Moments(log_partition, m1, c11 + m1 * m1, c11, None, None)


def _tilted_uniform(m1, low, high, theta1, steps: int):
    """The tilt ``theta1`` of the uniform on ``[low, high]`` whose mean is ``m1``, by
    ``steps`` Newton steps from ``theta1`` (``d m_1 / d theta_1`` is the variance)."""
    # the mean saturates at the support's ends: a step capped in units of the support's
    # width keeps a far start from overshooting
    cap = 20.0 / (high - low)
    early = reads_are_free(theta1)
    for _ in range(steps):
        mom = tilted_uniform_moments(theta1, low, high)
        step = (m1 - mom.m1) / mom.c11
        new = theta1 + torch.where(torch.isfinite(step), step.clamp(-cap, cap), 0.0)
        theta1, old = new, theta1
        if early and settled(old, new, MAP_SETTLED_STEP):
            break
    return theta1, tilted_uniform_moments(theta1, low, high)


def _truncated_normal(m1, m2, low, high, theta1, theta2, steps: int):
    """The natural parameters (``theta2 < 0``) whose mean parameters are ``(m1, m2)``, by
    ``steps`` Newton steps from ``(theta1, theta2)`` (the Jacobian is the covariance), a
    step that would make ``theta2`` non-negative shortened to divide it by ``e^2``; fewer
    steps where every one has settled (:func:`~torchrl_trgppo.kl2clip.settled`)."""
    early = reads_are_free(theta1)
    for _ in range(steps):
        mom = truncated_normal_moments(theta1, theta2, low, high)
        r1, r2 = m1 - mom.m1, m2 - mom.m2
        det = mom.c11 * mom.c22 - mom.c12 * mom.c12
        s1 = (mom.c22 * r1 - mom.c12 * r2) / det
        s2 = (mom.c11 * r2 - mom.c12 * r1) / det
        # the step's length gamma keeps theta2 + gamma s2 within [theta2 e^2, theta2 e^-2]
        rise, fall = theta2 * (np.exp(-2.0) - 1.0), theta2 * (np.exp(2.0) - 1.0)
        gamma = torch.ones_like(s2)
        gamma = torch.where(s2 > rise, rise / s2, gamma)
        gamma = torch.where(s2 < fall, fall / s2, gamma)
        ok = torch.isfinite(s1) & torch.isfinite(s2)
        new1 = torch.where(ok, theta1 + gamma * s1, theta1)
        new2 = torch.where(ok, theta2 + gamma * s2, theta2)
        done = early and settled(theta1, new1, MAP_SETTLED_STEP)
        done = done and settled(theta2, new2, MAP_SETTLED_STEP)
        theta1, theta2 = new1, new2
        if done:
            break
    return theta1, theta2, truncated_normal_moments(theta1, theta2, low, high)


def old_coordinates(loc, scale, low, high):
    """The old policy's standardised coordinates ``u = (x - c) / w``: ``c`` and ``w`` the
    old truncated normal's own mean and standard deviation (by quadrature), whatever
    ``scale`` is against the support. Returns ``(c, w, low_u, high_u)``.

    In ``u`` the Newton maps are well conditioned: with the support far in a tail of the
    untruncated normal the old policy is nearly exponential with a width far below
    ``scale``, and in units of ``scale`` its ``(y, y^2)`` are nearly collinear."""
    # a first pass in y = (x - loc) / scale - y_0, y_0 the support's point nearest loc
    alpha, beta = (low - loc) / scale, (high - loc) / scale
    y0 = torch.minimum(torch.maximum(torch.zeros_like(alpha), alpha), beta)
    first = truncated_normal_moments(-y0, torch.full_like(y0, -0.5), alpha - y0, beta - y0)
    c = loc + scale * (y0 + first.m1)
    w = scale * torch.sqrt(first.c11)
    return c, w, (low - c) / w, (high - c) / w


def natural_parameters(loc, scale, c, w):
    """``(theta_1, theta_2)`` of the normal ``N(loc, scale^2)`` restricted to the support,
    in the coordinates ``u = (x - c) / w``: the exponent ``-(c + w u - loc)^2 / (2
    scale^2)`` up to a constant."""
    theta1 = -w * (c - loc) / (scale * scale)
    theta2 = -(w * w) / (2.0 * scale * scale)
    return theta1, theta2


def truncated_normal_kl(loc0, scale0, loc1, scale1, low, high) -> torch.Tensor:
    """``KL(old || new)`` of truncated normals on one support ``[low, high]``, per
    coordinate (float64 tensors that broadcast): ``A(theta) - A(theta_old) - (theta -
    theta_old) . mu_old`` in the old policy's coordinates (:func:`old_coordinates`,
    :func:`natural_parameters`). torch registers no KL for TorchRL's
    ``TruncatedNormal``."""
    c, w, lo, hi = old_coordinates(loc0, scale0, low, high)
    theta_old = natural_parameters(loc0, scale0, c, w)
    theta = natural_parameters(loc1, scale1, c, w)
    old = truncated_normal_moments(*theta_old, lo, hi)
    new = truncated_normal_moments(*theta, lo, hi)
    d1, d2 = theta[0] - theta_old[0], theta[1] - theta_old[1]
    return new.log_partition - old.log_partition - d1 * old.m1 - d2 * old.m2


class TruncatedNormalHead:
    """Truncated normal coordinates as one segment head.

    Args:
        loc, scale: the old policy's (TorchRL's ``TruncatedNormal`` after its clamps), the
            untruncated normal's, ``[*B, n]``, float64.
        low, high: the support, same shape.
        action: the taken ``x``, same shape (clamped into the support).
    """

    def __init__(self, loc, scale, low, high, action):
        c, w, self.low, self.high = old_coordinates(loc, scale, low, high)
        u = torch.minimum(torch.maximum((action - c) / w, self.low), self.high)
        self.theta_old = natural_parameters(loc, scale, c, w)
        old = truncated_normal_moments(*self.theta_old, self.low, self.high)
        self.old = old
        self.v = (u - old.m1, u * u - old.m2)
        self.last = None
        self.calls = 0

    def restart(self) -> None:
        """A new solve begins: the next calls take the far steps again."""
        self.calls = 0

    def curvature(self) -> torch.Tensor:
        old, (v1, v2) = self.old, self.v
        det = old.c11 * old.c22 - old.c12 * old.c12
        return ((old.c22 * v1 * v1 - 2.0 * old.c12 * v1 * v2 + old.c11 * v2 * v2) / det).sum(-1)

    def along(self, t: torch.Tensor, one_minus_t: torch.Tensor) -> SegmentPoint:
        t, omt = t.unsqueeze(-1), one_minus_t.unsqueeze(-1)
        old, (v1, v2) = self.old, self.v
        low, high = self.low, self.high
        near = t <= 0.5
        m1 = torch.where(near, old.m1 + t * v1, (old.m1 + v1) - omt * v1)
        m2 = torch.where(near, old.m2 + t * v2, (old.m2 + v2) - omt * v2)
        # the mean-parameter domain: a mean inside the support and a positive variance
        inside_each = (m1 > low) & (m1 < high) & (m2 > m1 * m1)
        m1 = torch.where(inside_each, m1, old.m1)
        m2 = torch.where(inside_each, m2, old.m2)
        if self.last is None or self.last[0].shape != m1.shape:
            # the old policy (the segment's t = 0), and the tilt of its linear part
            theta1, theta2 = (p.expand_as(m1) for p in self.theta_old)
            start = (theta1, theta2, theta1)
            steps = _COLD_STEPS
        else:
            start = self.last
            steps = _WARM_STEPS if self.calls < _WARM_CALLS else _NEAR_STEPS
        self.calls += 1
        tilt, edge = _tilted_uniform(m1, low, high, start[2], steps)
        # inside the class: below the tilted uniform's second moment (and above m_1^2)
        in_class = (m2 < edge.m2) & (m2 > m1 * m1)
        safe_m2 = torch.where(in_class, m2, 0.5 * (edge.m2 + m1 * m1))
        theta1, theta2, mom = _truncated_normal(m1, safe_m2, low, high, start[0], start[1], steps)
        # a map that has not converged (the outer solver jumped far from the last call's
        # t) gives a policy off the segment: the point counts as outside, which the
        # solver's bracket takes as beyond the root, and the next call starts again from
        # this call's start, the last converged solution
        ok_edge = (edge.m1 - m1).abs() <= _CONVERGED * torch.sqrt(edge.c11)
        ok_class = ((mom.m1 - m1).abs() <= _CONVERGED * torch.sqrt(mom.c11)) & (
            (mom.m2 - safe_m2).abs() <= _CONVERGED * torch.sqrt(mom.c22)
        )
        converged = ok_edge & (ok_class | ~in_class)
        self.last = (
            torch.where(ok_class, theta1, start[0]),
            torch.where(ok_class, theta2, start[1]),
            torch.where(ok_edge, tilt, start[2]),
        )
        zero = torch.zeros_like(tilt)
        d1 = torch.where(in_class, theta1, tilt) - self.theta_old[0]
        d2 = torch.where(in_class, theta2, zero) - self.theta_old[1]
        log_partition = torch.where(in_class, mom.log_partition, edge.log_partition)
        kl = log_partition - old.log_partition - d1 * old.m1 - d2 * old.m2
        lin = d1 * v1 + d2 * v2
        det = mom.c11 * mom.c22 - mom.c12 * mom.c12
        info_class = (mom.c22 * v1 * v1 - 2.0 * mom.c12 * v1 * v2 + mom.c11 * v2 * v2) / det
        info = torch.where(in_class, info_class, v1 * v1 / edge.c11)
        inside = (inside_each & converged).all(-1)
        # log r = (theta - theta_old) . v - KL
        return SegmentPoint(kl.sum(-1), (lin - kl).sum(-1), info.sum(-1), inside)
