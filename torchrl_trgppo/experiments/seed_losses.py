"""The losses of seed-batched training: every tensor carries the seed dimension first.

TorchRL's losses pool their logged statistics over the whole minibatch and adapt one KL
penalty; with ``num_seeds`` independent runs stacked in one batch these keep each seed's
own: its clip fraction (:class:`PerSeedClipFraction`) and its beta
(:class:`SeedKLPENPPOLoss`); its gradient clipping is
:func:`~torchrl_trgppo.experiments.step.clip_grad_norm_per_seed_`.
With one seed each is the TorchRL loss it extends.
"""

from __future__ import annotations

import torch
from torchrl.objectives import ClipPPOLoss, KLPENPPOLoss

from torchrl_trgppo import TRGClipPPOLoss
from torchrl_trgppo.experiments.config import BETA_UPDATES

__all__ = [
    "BETA_UPDATES",
    "PerSeedClipFraction",
    "SeedClipPPOLoss",
    "SeedKLPENPPOLoss",
    "SeedTRGClipPPOLoss",
    "clip_value_as_number",
]


class PerSeedClipFraction:
    """Mixin for a clip loss: the share of clipped samples per seed.

    ``ClipPPOLoss`` reports one ``clip_fraction`` pooled over the whole minibatch; with a
    leading seed dimension that mixes the seeds. This keeps the log-ratio and the range the
    parent's forward clamps it to, so the trainer can count per seed.
    """

    def _log_weight(self, tensordict, adv_shape):
        out = super()._log_weight(tensordict, adv_shape)
        self._seed_scratch["log_weight"] = out[0].detach()
        return out

    #: the loss whose ``_clip_bounds`` this one records (its getter is called by name:
    #: torch.compile reads ``super()._clip_bounds`` in a mixin as the property object)
    base_loss: type = ClipPPOLoss

    @property
    def _clip_bounds(self):
        bounds = self.base_loss._clip_bounds.fget(self)
        self._seed_scratch["bounds"] = bounds
        return bounds

    def seed_clip_fraction(self) -> torch.Tensor:
        """``[N]``: the share of the last minibatch's samples of each seed outside their range."""
        lw = self._seed_scratch["log_weight"]
        low, high = self._seed_scratch["bounds"]
        clipped = lw.clamp(low.detach(), high.detach()) != lw
        return clipped.reshape(lw.shape[0], -1).to(lw.dtype).mean(-1)

    def forward(self, tensordict):
        # computed inside the forward, so that a compiled loss returns it as an output
        # instead of leaving views of its intermediates behind in the scratch space
        out = super().forward(tensordict)
        out.set("seed_clip_fraction", self.seed_clip_fraction())
        self._seed_scratch.clear()
        return out


def clip_value_as_number(loss) -> None:
    """Keep a loss's ``clip_value`` as a Python float instead of TorchRL's tensor buffer.

    TorchRL branches on it (``if self.clip_value:``), which under ``torch.compile`` is a
    data-dependent branch: a graph break in every minibatch's loss, and graphs split there
    fail to compile. A number branches on the host. It is a constant of the run (never
    scheduled here), so nothing is lost from the state dict."""
    value = getattr(loss, "clip_value", None)
    if isinstance(value, torch.Tensor):
        delattr(loss, "clip_value")  # the buffer
        loss.clip_value = float(value)


class SeedClipPPOLoss(PerSeedClipFraction, ClipPPOLoss):
    def __init__(self, *args, **kwargs):
        self._seed_scratch = {}
        super().__init__(*args, **kwargs)
        clip_value_as_number(self)


class SeedTRGClipPPOLoss(PerSeedClipFraction, TRGClipPPOLoss):
    base_loss = TRGClipPPOLoss

    def __init__(self, *args, **kwargs):
        self._seed_scratch = {}
        super().__init__(*args, **kwargs)
        clip_value_as_number(self)


class SeedKLPENPPOLoss(KLPENPPOLoss):
    """``KLPENPPOLoss`` with one adaptive beta per seed, adapted when Schulman et al. adapt it.

    beta is ``[N, 1, 1]`` (it scales each seed's ``[N, batch, 1]`` KL). PPO's adaptive KL
    penalty (Schulman et al. 2017, Sec. 4; the TRGPPO authors' ``ppo2.py:647-652``) halves
    or doubles beta once per iteration, from the mean KL of the whole update:
    ``beta_update="iteration"``, where the trainer calls :meth:`adapt_beta` after the
    update and every minibatch of the iteration is penalised with the same beta.
    TorchRL's ``KLPENPPOLoss`` instead steps beta after every minibatch, from that
    minibatch's KL (``beta_update="minibatch"``, kept to reproduce it): at 32 minibatches x
    10 epochs per iteration beta then swings by 30 orders of magnitude within one iteration
    (measured on Hopper-v5, protocol=paper) and, on Reacher-v5, underflows to exactly 0 in
    float32 within two iterations, where doubling can never raise it again: the run goes
    on as an unpenalised policy gradient and diverges.
    """

    def __init__(self, *args, num_seeds: int, beta_update: str = "iteration", **kwargs):
        super().__init__(*args, **kwargs)
        if beta_update not in BETA_UPDATES:
            raise ValueError(f"beta_update must be one of {BETA_UPDATES}, got {beta_update!r}.")
        self.beta_update = beta_update
        self.beta.data = torch.full((num_seeds, 1, 1), float(self.beta))

    def _step(self, beta: torch.Tensor, mean_kl: torch.Tensor) -> torch.Tensor:
        one = torch.ones_like(beta)
        mean_kl = mean_kl.reshape(beta.shape)
        return beta * torch.where(
            mean_kl > self.dtarg * 1.5,
            one * self.increment,
            torch.where(mean_kl < self.dtarg / 1.5, one * self.decrement, one),
        )

    def forward(self, tensordict):
        beta = self.beta.detach().clone()
        out = super().forward(tensordict)  # penalises with beta, then steps it (pooled)
        if self.beta_update == "iteration":
            self.beta.data.copy_(beta)  # the parent's minibatch step undone
        else:
            kl = out.get("kl")
            self.beta.data.copy_(self._step(beta, kl.reshape(kl.shape[0], -1).mean(-1)))
        return out

    @torch.no_grad()
    def adapt_beta(self, mean_kl: torch.Tensor) -> None:
        """Each seed's beta step from its mean KL(old || new) over the iteration's batch
        after the update, ``[N]``; a no-op under ``beta_update="minibatch"``."""
        if self.beta_update == "iteration":
            self.beta.data.copy_(self._step(self.beta, mean_kl.to(self.beta)))
