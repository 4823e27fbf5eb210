"""TRGPPO's range for exponential-family policies: one solver along the segment, a family
a file.

* :mod:`~torchrl_trgppo.families.segment` -- the segment theorem's solver
  (:func:`segment_log_bounds`) and its ``delta="auto"`` rule
  (:func:`segment_delta_from_epsilon`), shared by every head of a composite;
* :mod:`~torchrl_trgppo.families.gaussian`, :mod:`~torchrl_trgppo.families.categorical`
  -- the closed-form heads (whitened Gaussian coordinates; categorical, Bernoulli and
  multi-binary heads);
* :mod:`~torchrl_trgppo.families.dirichlet` (Dirichlet, Beta),
  :mod:`~torchrl_trgppo.families.gamma` and
  :mod:`~torchrl_trgppo.families.truncated_normal` (TorchRL's ``TruncatedNormal``) --
  the heads whose mean-to-natural map is solved by Newton steps.

Pure torch on plain tensors, as :mod:`torchrl_trgppo.kl2clip`; the TorchRL side
(which distribution is which head) is :mod:`torchrl_trgppo.bounds`.
"""

from torchrl_trgppo.families.categorical import CategoricalHead
from torchrl_trgppo.families.dirichlet import BetaHead, DirichletHead
from torchrl_trgppo.families.gamma import GammaHead
from torchrl_trgppo.families.gaussian import GaussianHead
from torchrl_trgppo.families.segment import (
    SegmentHead,
    SegmentPoint,
    segment_delta_from_epsilon,
    segment_log_bounds,
    segment_needed_kl,
    segment_point,
)
from torchrl_trgppo.families.truncated_normal import TruncatedNormalHead, truncated_normal_kl

__all__ = [
    "BetaHead",
    "CategoricalHead",
    "DirichletHead",
    "GammaHead",
    "GaussianHead",
    "SegmentHead",
    "SegmentPoint",
    "TruncatedNormalHead",
    "segment_delta_from_epsilon",
    "segment_log_bounds",
    "segment_needed_kl",
    "segment_point",
    "truncated_normal_kl",
]
