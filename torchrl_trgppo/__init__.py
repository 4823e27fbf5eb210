"""torchrl-trgppo: Trust Region-Guided PPO (Wang et al., NeurIPS 2019) for TorchRL.

The layers, bottom up:

* :mod:`torchrl_trgppo.kl2clip` -- the KL-to-clip math, pure torch;
* :mod:`torchrl_trgppo.bounds` -- the old policy of stored samples and its bounds;
* :class:`KLToClip` -- a TensorDict module writing per-sample clipping bounds;
* :class:`TRGClipPPOLoss` -- a drop-in replacement for TorchRL's ``ClipPPOLoss``.

The paper's experiments (environments, collection, models, the training loop,
checkpoints, reports, bandits, the Hydra apps) are :mod:`torchrl_trgppo.experiments`,
built on these and not imported by them.
"""

from torchrl_trgppo.bounds import policy_kl
from torchrl_trgppo.kl2clip import (
    bernoulli_kl,
    discrete_delta_from_epsilon,
    discrete_log_bounds,
    gaussian_delta_from_epsilon,
    gaussian_family_kl,
    gaussian_log_bounds,
    truncate_log_bounds,
)
from torchrl_trgppo.loss import TRGClipPPOLoss
from torchrl_trgppo.modules import KLToClip

__version__ = "0.1.0"

__all__ = [
    "KLToClip",
    "TRGClipPPOLoss",
    "bernoulli_kl",
    "discrete_delta_from_epsilon",
    "discrete_log_bounds",
    "gaussian_delta_from_epsilon",
    "gaussian_family_kl",
    "gaussian_log_bounds",
    "policy_kl",
    "truncate_log_bounds",
]
