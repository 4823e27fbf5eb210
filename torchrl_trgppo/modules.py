"""``KLToClip``: per-sample TRGPPO clipping bounds as a TensorDict module.

A pipeline calls it once per collected batch, like GAE, before the batch goes into the
replay buffer. It rebuilds the old policy from the distribution parameters the collector
stored (``loc``/``scale``, ``logits``...) and writes the truncated log clipping range of
every sample under two keys, which :class:`~torchrl_trgppo.TRGClipPPOLoss` then reads.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_trgppo.bounds import BoundsAttributes, BoundsSettings, BoundsSource

__all__ = ["KLToClip"]


class KLToClip(BoundsAttributes, TensorDictModuleBase):
    """Writes TRGPPO's per-sample clipping range into a collected batch.

    For every sample it reads the behaviour policy's stored distribution parameters, the
    action and its log-probability, and writes the log of the truncated clipping range
    :math:`(\\log l^{\\delta,\\epsilon}_{s,a}, \\log u^{\\delta,\\epsilon}_{s,a})`
    (paper, Eq. 3 and the truncation after it):

    .. math::

        l^\\delta_{s,a} = \\min_\\pi \\Big\\{\\frac{\\pi(a|s)}{\\pi_{old}(a|s)} :
            D_{KL}(\\pi_{old}(\\cdot|s) \\,\\|\\, \\pi(\\cdot|s)) \\le \\delta\\Big\\},\\quad
        l^{\\delta,\\epsilon} = \\min(l^\\delta, 1-\\epsilon),\\;
        u^{\\delta,\\epsilon} = \\max(u^\\delta, 1+\\epsilon)

    Gaussian policies (``Normal``, ``IndependentNormal``, ``TanhNormal`` with any
    ``low``/``high``) use :func:`~torchrl_trgppo.gaussian_log_bounds` on the whitened
    (un-squashed) action; categorical ones (``Categorical``, ``OneHotCategorical``,
    ``MaskedCategorical``) use :func:`~torchrl_trgppo.discrete_log_bounds` on the stored
    log-probability alone; composite (multi-head) ones, of such heads, the joint range
    of :func:`~torchrl_trgppo.kl2clip.composite_log_bounds`, one bound per sample of the
    advantage's shape.

    Call it once per collected batch, after the value estimator (``delta="auto"`` on a
    categorical policy uses the advantage) and before the batch is split into minibatches.

    Args:
        actor_network: the policy, a ``ProbabilisticActor`` or any tensordict.nn
            probabilistic module; only its distribution class and keys are used.

    Keyword Args:
        delta (float, Tensor or "auto"): the trust-region radius :math:`\\delta`. ``"auto"``
            uses the paper's epsilon-matched rules: the per-batch rule of Section 5.2 for
            categorical policies, and for Gaussian ones the rule that matches PPO's ratio
            at the mode on ``delta_side`` (the released code's formula for its reverse
            divergence with ``method="reference"``). Defaults to ``"auto"``.
        clip_epsilon (float, Tensor or a pair of them): PPO's :math:`\\epsilon`, for the
            truncation and ``"auto"``. Defaults to 0.2. Pass a loss's buffer
            (``KLToClip(actor, clip_epsilon=loss.clip_epsilon)``) to share its schedule:
            TorchRL's scripts anneal it in place. A pair ``(low, high)`` is
            ``ClipPPOLoss``'s asymmetric range ``[1 - low, 1 + high]``, kept as
            ``clip_epsilon_low``/``clip_epsilon_high`` (``(loss.clip_epsilon_low,
            loss.clip_epsilon_high)`` shares an asymmetric loss's schedule).
        method (str): Gaussian bounds: ``"exact"`` (default), ``"isotropic"`` (the
            reduction as the paper's text states it: ``KL(old || new)``, truncated) or
            ``"reference"`` (the released code: reverse ``KL(new || old)``, untruncated).
        delta_side (str): ``"upper"`` (default; ``u(0) = 1 + eps``, the authors' choice)
            or ``"lower"`` (``l(0) = 1 - eps``, a larger delta), for ``delta="auto"`` on
            Gaussian policies.
        truncate (bool or None): apply PPO's truncation ``min(l, 1-eps)``,
            ``max(u, 1+eps)``. Defaults to ``None``: on, except for ``method="reference"``.
        anneal_factor (float): shrink every range towards 1 by this factor in ratio space,
            ``u <- 1 + (u-1) f``; the released code's Atari runs set the remaining share of
            training before each batch. Defaults to 1 (no annealing). Every setting is an
            attribute too, checked again when set.
        validate (bool): check the inputs for NaN/infinite values. Defaults to ``True``.
        seed_dims (int): leading batch dimensions that index independent runs, as for an
            actor with a leading seed dimension
            (:func:`~torchrl_trgppo.experiments.models.build_seed_actor_critic`): each run's samples
            get the bounds they would get alone (the per-batch discrete rule of
            ``delta="auto"`` is applied per run). Defaults to 0.

    Keys (change with :meth:`set_keys`): ``action`` ("action"), ``sample_log_prob``
    (the actor's log-prob key), ``advantage`` ("advantage"), and the outputs
    ``log_low`` ("clip_log_low"), ``log_high`` ("clip_log_high") and ``bounds_record``
    ("clip_bounds_record": the settings that made them, which ``TRGClipPPOLoss`` checks).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> net = TensorDictModule(
        ...     torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor()),
        ...     ["observation"], ["loc", "scale"])
        >>> actor = ProbabilisticActor(net, ["loc", "scale"], distribution_class=TanhNormal,
        ...                            return_log_prob=True)
        >>> with torch.no_grad():
        ...     td = actor(TensorDict(observation=torch.randn(10, 3), batch_size=[10]))
        >>> td = KLToClip(actor, delta=0.05)(td)
        >>> td["clip_log_high"].shape
        torch.Size([10])
        >>> bool((td["clip_log_high"].exp() >= 1.2 - 1e-6).all())
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys KLToClip reads and writes.

        Attributes:
            action: the stored action. Defaults to ``"action"``.
            sample_log_prob: the stored log-probability of the action. Defaults to the
                actor's log-prob key.
            advantage: read only by ``delta="auto"`` on categorical policies.
                Defaults to ``"advantage"``.
            log_low: output, :math:`\\log l^{\\delta,\\epsilon}`. Defaults to
                ``"clip_log_low"``.
            log_high: output, :math:`\\log u^{\\delta,\\epsilon}`. Defaults to
                ``"clip_log_high"``.
            bounds_record: output, the settings that made the bounds, per sample
                (:meth:`~torchrl_trgppo.bounds.BoundsSource.record`), which
                ``TRGClipPPOLoss`` compares with its own. Defaults to
                ``"clip_bounds_record"``.
        """

        action: NestedKey = "action"
        sample_log_prob: NestedKey = "action_log_prob"
        advantage: NestedKey = "advantage"
        log_low: NestedKey = "clip_log_low"
        log_high: NestedKey = "clip_log_high"
        bounds_record: NestedKey = "clip_bounds_record"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor_network,
        *,
        delta: float | torch.Tensor | str = "auto",
        clip_epsilon: float | torch.Tensor | tuple = 0.2,
        method: str = "exact",
        delta_side: str = "upper",
        truncate: bool | None = None,
        anneal_factor: float = 1.0,
        validate: bool = True,
        seed_dims: int = 0,
    ):
        super().__init__()
        settings = BoundsSettings(
            delta, method, delta_side, truncate, anneal_factor, validate, seed_dims,
            clip_epsilon=clip_epsilon,
        )  # fmt: skip
        self.bounds_source = BoundsSource(actor_network, settings)
        # a pair (low, high) is kept as ClipPPOLoss keeps it, in clip_epsilon_low and
        # clip_epsilon_high; a tensor as the same tensor, not a copy: a loss's annealed
        # buffer passed here anneals these bounds too
        self.asymmetric_clip = isinstance(clip_epsilon, (tuple, list))
        names = ("clip_epsilon_low", "clip_epsilon_high") if self.asymmetric_clip else (
            "clip_epsilon",)  # fmt: skip
        values = tuple(clip_epsilon) if self.asymmetric_clip else (clip_epsilon,)
        for name, value in zip(names, values):
            if isinstance(value, torch.Tensor):
                self.register_buffer(name, value, persistent=False)
            else:
                setattr(self, name, float(value))
        self.tensor_keys = self._AcceptedKeys()
        keys = {}
        module = self.bounds_source.prob_module
        # the actor's own keys; a composite one's per-head lists (composite_lp_aggregate
        # False refuses to name one log-prob key)
        try:
            keys["sample_log_prob"] = module.log_prob_key
        except (AttributeError, RuntimeError):
            log_prob_keys = list(getattr(module, "log_prob_keys", None) or [])
            if log_prob_keys:
                keys["sample_log_prob"] = log_prob_keys
        sample_keys = list(getattr(module, "dist_sample_keys", None) or [])
        if sample_keys:
            keys["action"] = sample_keys[0] if len(sample_keys) == 1 else sample_keys
        self.set_keys(**keys)

    def set_keys(self, **kwargs) -> KLToClip:
        """Change the tensordict keys, TorchRL style (see the class docstring)."""
        for key, value in kwargs.items():
            if key not in self._AcceptedKeys.__dataclass_fields__:
                raise ValueError(
                    f"{key} is not an accepted key of KLToClip; accepted keys are "
                    f"{list(self._AcceptedKeys.__dataclass_fields__)}."
                )
            setattr(
                self.tensor_keys,
                key,
                value if value is not None else getattr(self.default_keys(), key),
            )
        return self

    @property
    def in_keys(self):
        keys = [
            *self.bounds_source.prob_module.in_keys,
            self.tensor_keys.action,
            self.tensor_keys.sample_log_prob,
        ]
        if self.delta == "auto":
            keys.append(self.tensor_keys.advantage)
        return keys

    @property
    def out_keys(self):
        return [self.tensor_keys.log_low, self.tensor_keys.log_high, self.tensor_keys.bounds_record]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        eps = (
            (self.clip_epsilon_low, self.clip_epsilon_high)
            if self.asymmetric_clip
            else self.clip_epsilon
        )
        bounds = self.bounds_source(
            tensordict, self.tensor_keys, eps, stored=False, caller="KLToClip",
            advantage=tensordict.get(self.tensor_keys.advantage, None),
        )  # fmt: skip
        tensordict.set(self.tensor_keys.log_low, bounds.log_low)
        tensordict.set(self.tensor_keys.log_high, bounds.log_high)
        record = self.bounds_source.record(eps, bounds.log_high)
        tensordict.set(
            self.tensor_keys.bounds_record, record.expand(*bounds.log_high.shape, record.numel())
        )
        return tensordict
