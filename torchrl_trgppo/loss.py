"""``TRGClipPPOLoss``: TorchRL's ``ClipPPOLoss`` with TRGPPO's per-sample clipping range."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import ClipPPOLoss

from torchrl_trgppo.bounds import BoundsAttributes, BoundsSettings, BoundsSource

__all__ = ["TRGClipPPOLoss"]


class TRGClipPPOLoss(BoundsAttributes, ClipPPOLoss):
    """Trust Region-Guided PPO loss (Wang et al., NeurIPS 2019), a drop-in ``ClipPPOLoss``.

    PPO clips the ratio :math:`r_t = \\pi(a_t|s_t)/\\pi_{old}(a_t|s_t)` to the constant
    range :math:`[1-\\epsilon, 1+\\epsilon]`. TRGPPO gives every sample its own range, the
    extreme ratios any policy within the per-state trust region
    :math:`D_{KL}(\\pi_{old} \\| \\pi) \\le \\delta` can reach (Eq. 3), truncated so it is never
    narrower than PPO's:

    .. math::

        L(\\theta) = -\\mathbb{E}_t\\Big[\\min\\big(r_t \\hat A_t,\\;
            \\mathrm{clip}(r_t, l^{\\delta,\\epsilon}_{s_t,a_t}, u^{\\delta,\\epsilon}_{s_t,a_t})
            \\hat A_t\\big)\\Big]

    Actions the old policy disfavours get wider ranges (the paper's Lemma 2), so the policy
    keeps exploring, while the maximal KL stays PPO's (Theorem 4).

    The bounds are read from the tensordict at ``tensor_keys.log_low``/``log_high``, as
    :class:`~torchrl_trgppo.KLToClip` writes them once per collected batch; where they are
    missing the loss computes them itself from the stored old distribution parameters
    (for ``delta="auto"`` on categorical policies it then applies the per-batch rule to
    the minibatch). Everything else is ``ClipPPOLoss``: critic and value clipping, entropy
    bonus, reductions, ``set_keys``, value estimators, functional parameters, advantage
    normalisation.

    Besides ``ClipPPOLoss``'s outputs (``clip_fraction`` now counts samples outside their
    own range) it reports, detached: ``clip_upper_mean``/``clip_upper_max`` (of
    :math:`u^{\\delta,\\epsilon}`), ``clip_lower_mean``/``clip_lower_min`` (of
    :math:`l^{\\delta,\\epsilon}`), ``clip_wider_fraction`` (share of samples whose range is
    wider than PPO's), and ``kl_mean``/``kl_max``, the mean and maximum over states of
    :math:`D_{KL}(\\pi_{old}(\\cdot|s) \\| \\pi(\\cdot|s))` (exact when the old distribution
    parameters are in the data, else the per-sample estimate :math:`r - 1 - \\log r`).

    Args:
        actor_network: the policy (``ProbabilisticActor``): a Gaussian (``Normal``,
            ``IndependentNormal``, ``TanhNormal``) or categorical (``Categorical``,
            ``OneHotCategorical``, ``MaskedCategorical``) distribution, or a
            ``CompositeDistribution`` of such heads, mixed freely: its range is the
            joint one (one trust region for the product of the heads' ratios, see
            :func:`~torchrl_trgppo.kl2clip.composite_log_bounds`). Heads of other
            classes raise ``NotImplementedError``.
        critic_network: the value network, as for ``ClipPPOLoss``.

    Keyword Args:
        delta (float, Tensor or "auto"): trust-region radius :math:`\\delta`; ``"auto"``
            uses the paper's epsilon-matched rules (see :class:`~torchrl_trgppo.KLToClip`).
            Defaults to ``"auto"``.
        clip_epsilon (float or (float, float)): PPO's :math:`\\epsilon`, the truncation
            range and ``delta="auto"``'s match. A pair ``(low, high)`` is
            ``ClipPPOLoss``'s asymmetric range ``[1 - low, 1 + high]`` (DAPO's
            clip-higher): the bounds are truncated to it, ``delta="auto"`` matches
            ``1 + high`` on the upper side and ``1 - low`` on the lower, and the loss
            keeps ``clip_epsilon_low``/``clip_epsilon_high`` buffers (schedulable in
            place) instead of ``clip_epsilon``. Defaults to 0.2.
        method (str): Gaussian bounds: ``"exact"`` (default), ``"isotropic"`` (the
            reduction as the paper's text states it) or ``"reference"`` (the released
            code's: reverse KL, untruncated); see :func:`~torchrl_trgppo.gaussian_log_bounds`.
        delta_side (str): ``"upper"`` (default) or ``"lower"``: the side that
            ``delta="auto"`` matches to PPO's at the mode (Gaussian policies).
        truncate (bool or None): PPO's truncation of the range. Defaults to ``None``: on,
            except for ``method="reference"`` (the released code has none).
        anneal_factor (float): shrink bounds the loss computes itself towards 1 by this
            factor (ratio space); see :class:`~torchrl_trgppo.KLToClip`. Defaults to 1.
        validate (bool): check the bound inputs for NaN/infinite values. Defaults to True.
        log_statistics (bool): add the clipping-range and KL statistics to the output,
            each over the whole batch (per run with ``seed_dims``).
            Defaults to False: at 64-sample minibatches they cost about a tenth of the
            loss (benchmarks/bench_loss_overhead.py); a trainer that wants them per
            batch computes them once after the update.
        seed_dims (int): leading batch dimensions that index independent runs (an actor
            with a leading seed dimension): bounds the loss computes itself apply the
            per-batch discrete rule per run, as :class:`~torchrl_trgppo.KLToClip` does.
            Pair it with ``normalize_advantage_exclude_dims=(0,)`` so the advantage is
            normalised per run too. Defaults to 0.
        stored_bounds (str): bounds already in the data (``KLToClip``'s): ``"check"``
            (default) takes them only where the record ``KLToClip`` writes beside them
            says this loss's settings made them (policy class, ``method``, ``delta`` or
            its rule, ``delta_side``, ``clip_epsilon``, ``anneal_factor``,
            ``truncate``), and otherwise refuses them, naming what differs; ``"use"``
            takes them as they are, whatever made them, and the loss's own settings
            then act only where it computes the bounds itself. Build ``KLToClip`` with
            ``clip_epsilon=loss.clip_epsilon`` to share an annealed schedule. With
            ``validate=False`` the record's presence and shape are checked, not its
            values (that is a host read).
        **kwargs: every other ``ClipPPOLoss`` argument.

    Raises:
        ValueError: an empty batch (``ClipPPOLoss``'s log-probability of it fails inside
            torch; ``KLToClip`` gives empty bounds for one); with ``validate``, a setting
            or input the bounds cannot take, by name: ``seed_dims`` that leaves no
            dimension of samples, a ``delta`` tensor that would change the bounds'
            shape, a tensor ``clip_epsilon`` annealed out of ``[0, 1)``, an index action
            of a one-hot policy, a composite head's action or parameter (the head named).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
        >>> net = TensorDictModule(
        ...     torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor()),
        ...     ["observation"], ["loc", "scale"])
        >>> actor = ProbabilisticActor(net, ["loc", "scale"], distribution_class=TanhNormal,
        ...                            return_log_prob=True)
        >>> critic = ValueOperator(torch.nn.Linear(3, 1), in_keys=["observation"])
        >>> loss = TRGClipPPOLoss(actor, critic, delta=0.05, log_statistics=True)
        >>> with torch.no_grad():
        ...     td = actor(TensorDict(observation=torch.randn(8, 3), batch_size=[8]))
        >>> td["advantage"] = torch.randn(8, 1)
        >>> td["value_target"] = torch.randn(8, 1)
        >>> out = loss(td)
        >>> (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
        >>> bool(out["clip_upper_mean"] >= 1.2 - 1e-6)
        True
    """

    @dataclass
    class _AcceptedKeys(ClipPPOLoss._AcceptedKeys):
        """ClipPPOLoss's keys plus TRGPPO's bounds.

        Attributes:
            log_low: :math:`\\log l^{\\delta,\\epsilon}` per sample. Defaults to
                ``"clip_log_low"``.
            log_high: :math:`\\log u^{\\delta,\\epsilon}` per sample. Defaults to
                ``"clip_log_high"``.
            bounds_record: the settings that made the bounds, per sample
                (:meth:`~torchrl_trgppo.bounds.BoundsSource.record`). Defaults to
                ``"clip_bounds_record"``.
        """

        log_low: NestedKey = "clip_log_low"
        log_high: NestedKey = "clip_log_high"
        bounds_record: NestedKey = "clip_bounds_record"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor_network=None,
        critic_network=None,
        *,
        delta: float | torch.Tensor | str = "auto",
        clip_epsilon: float | tuple[float, float] = 0.2,
        method: str = "exact",
        delta_side: str = "upper",
        truncate: bool | None = None,
        anneal_factor: float = 1.0,
        validate: bool = True,
        log_statistics: bool = False,
        seed_dims: int = 0,
        stored_bounds: str = "check",
        **kwargs,
    ):
        settings = BoundsSettings(
            delta, method, delta_side, truncate, anneal_factor, validate, seed_dims,
            stored_bounds, clip_epsilon=clip_epsilon,
        )  # fmt: skip
        # TorchRL's legacy alias, mapped before we look at the actor (ClipPPOLoss maps
        # critic= itself)
        if actor_network is None:
            actor_network = kwargs.pop("actor", None)
        if actor_network is None:
            raise TypeError("TRGClipPPOLoss needs actor_network (or its alias actor).")
        self.bounds_source = BoundsSource(actor_network, settings)
        # per-forward scratch space, mutated in place: attribute assignment on a
        # LossModule goes through nn.Module.__setattr__, which costs on every minibatch
        self._trg = {"bounds": None, "dist": None}
        self.log_statistics = log_statistics
        super().__init__(actor_network, critic_network, clip_epsilon=clip_epsilon, **kwargs)

    @property
    def truncation_epsilon(self):
        """PPO's epsilon as the bounds read it: the ``clip_epsilon`` buffer, or the pair
        ``(clip_epsilon_low, clip_epsilon_high)`` of an asymmetric loss (ClipPPOLoss
        keeps the pair in two buffers)."""
        if self._asymmetric_clip:
            return self.clip_epsilon_low, self.clip_epsilon_high
        return self.clip_epsilon

    @property
    def _clip_bounds(self):
        # ClipPPOLoss.forward clamps the log-ratio to these; inside forward they are the
        # per-sample TRGPPO bounds, shaped like the log-ratio.
        bounds = self._trg["bounds"]
        if bounds is not None:
            return bounds
        return super()._clip_bounds

    def _set_in_keys(self):
        super()._set_in_keys()
        # the old distribution's parameters (loc/scale, logits, ...) the bounds are
        # computed from; the bounds KLToClip writes are read when present but, like the
        # advantage for ClipPPOLoss, not required (see KLToClip.out_keys)
        keys = list(self._in_keys)
        for key in self.bounds_source.prob_module.in_keys:
            if key not in keys:
                keys.append(key)
        self._in_keys = keys

    @property
    def out_keys(self):
        if self._out_keys is None:
            keys = list(super().out_keys)
            if self.log_statistics:
                keys.extend(self.bounds_source.statistic_names)
            self._out_keys = keys
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    def _log_weight(self, tensordict, adv_shape):
        out = super()._log_weight(tensordict, adv_shape)
        if self.log_statistics:
            self._trg["dist"] = (out[1], out[0].detach().clone())
        return out

    def _check_estimator_inputs(self, tensordict) -> None:
        # without an advantage ClipPPOLoss runs its value estimator, which reads the next
        # step's reward and done (terminated defaults to done there); name what is missing
        # rather than fail on None
        est = self.value_estimator.tensor_keys
        present = tensordict.keys(True)
        missing = []
        for name in ("reward", "done"):
            key = getattr(est, name)
            key = ("next", *key) if isinstance(key, tuple) else ("next", key)
            if key not in present:
                missing.append(key)
        if missing:
            raise KeyError(
                f"TRGClipPPOLoss needs the advantage at {self.tensor_keys.advantage!r} (set "
                f"the key with set_keys(advantage=...)), or the value estimator's inputs to "
                f"compute it as ClipPPOLoss does: {missing} missing from the tensordict."
            )

    def _advantage(self, tensordict):
        # as ClipPPOLoss.forward computes it, on a shallow copy: the parent computes it
        # again where it is missing, so its advantage_norm statistics update as usual
        scratch = tensordict.clone(False)
        self.value_estimator(
            scratch,
            params=self._cached_critic_network_params_detached,
            target_params=self.target_critic_network_params,
        )
        return scratch.get(self.tensor_keys.advantage)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not tensordict.batch_size.numel():
            # ClipPPOLoss's own log-probability of an empty batch fails inside torch
            # (TransformedDistribution.log_prob cannot reshape 0 elements)
            raise ValueError(
                f"TRGClipPPOLoss got an empty batch (batch size "
                f"{tuple(tensordict.batch_size)}): there is no loss to compute; skip empty "
                f"minibatches (KLToClip returns empty bounds for one)."
            )
        advantage = tensordict.get(self.tensor_keys.advantage, None)
        if advantage is None:
            self._check_estimator_inputs(tensordict)
            advantage = functools.partial(self._advantage, tensordict)
        bounds = self.bounds_source(
            tensordict, self.tensor_keys, self.truncation_epsilon, advantage=advantage
        )
        low, high = bounds.log_low.unsqueeze(-1), bounds.log_high.unsqueeze(-1)
        if torch.compiler.is_compiling():
            # fresh tensors, not views: torch.compile rejects outputs aliasing inputs here
            low, high = low.clone(), high.clone()
        self._trg["bounds"] = (low, high)  # what ClipPPOLoss clamps by (_clip_bounds)
        try:
            td_out = super().forward(tensordict)
            new_dist, log_weight = self._trg["dist"] or (None, None)
        finally:
            self._trg["bounds"] = None
            self._trg["dist"] = None
        if self.log_statistics:
            td_out.update(bounds.statistics(new_dist, log_weight))
        return td_out
