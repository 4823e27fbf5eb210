"""``TRGClipPPOLoss``: TorchRL's ``ClipPPOLoss`` with TRGPPO's per-sample clipping range."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import ClipPPOLoss

from torchrl_trgppo.bounds import (
    check_seed_dims,
    check_trgppo_settings,
    default_truncate,
    diag_gaussian_kl,
    gaussian_auto_delta,
    gaussian_auto_delta_max,
    gaussian_sample_log_bounds,
    host_epsilon,
    is_discrete,
    old_distribution,
    policy_kl,
    prob_module,
    reject_composite,
    stored_gaussian,
    stored_gaussian_params,
    trgppo_log_bounds,
    whiten,
)
from torchrl_trgppo.kl2clip import _log_sides, truncate_log_bounds

__all__ = ["TRGClipPPOLoss"]

_STAT_KEYS = (
    "clip_upper_mean",
    "clip_upper_max",
    "clip_lower_mean",
    "clip_lower_min",
    "clip_wider_fraction",
    "kl_mean",
    "kl_max",
)


class TRGClipPPOLoss(ClipPPOLoss):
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
            ``OneHotCategorical``, ``MaskedCategorical``) distribution. Composite
            distributions raise ``NotImplementedError``.
        critic_network: the value network, as for ``ClipPPOLoss``.

    Keyword Args:
        delta (float, Tensor or "auto"): trust-region radius :math:`\\delta`; ``"auto"``
            uses the paper's epsilon-matched rules (see :class:`~torchrl_trgppo.KLToClip`).
            Defaults to ``"auto"``.
        clip_epsilon (float): PPO's :math:`\\epsilon`, the truncation range. Defaults to 0.2.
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
        **kwargs: every other ``ClipPPOLoss`` argument.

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
        """

        log_low: NestedKey = "clip_log_low"
        log_high: NestedKey = "clip_log_high"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor_network=None,
        critic_network=None,
        *,
        delta: float | torch.Tensor | str = "auto",
        clip_epsilon: float = 0.2,
        method: str = "exact",
        delta_side: str = "upper",
        truncate: bool | None = None,
        anneal_factor: float = 1.0,
        validate: bool = True,
        log_statistics: bool = False,
        seed_dims: int = 0,
        **kwargs,
    ):
        check_trgppo_settings(delta, clip_epsilon, method, delta_side)
        # TorchRL's legacy alias, mapped before we look at the actor (ClipPPOLoss maps
        # critic= itself)
        if actor_network is None:
            actor_network = kwargs.pop("actor", None)
        if actor_network is None:
            raise TypeError("TRGClipPPOLoss needs actor_network (or its alias actor).")
        reject_composite(actor_network)
        # per-forward scratch space, mutated in place: attribute assignment on a
        # LossModule goes through nn.Module.__setattr__, which costs on every minibatch
        self._trg = {"bounds": None, "dist": None}
        self.log_statistics = log_statistics
        super().__init__(actor_network, critic_network, clip_epsilon=clip_epsilon, **kwargs)
        self.delta = delta
        self.method = method
        self.delta_side = delta_side
        self.truncate = default_truncate(method, truncate)
        self.anneal_factor = float(anneal_factor)
        self.validate = validate
        self.seed_dims = check_seed_dims(seed_dims)
        # where the old Gaussian's loc/scale sit in the data (None: rebuild the
        # distribution), read once: per minibatch it is Python cost
        self._gaussian = stored_gaussian(actor_network)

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
        for key in prob_module(self.actor_network).in_keys:
            if key not in keys:
                keys.append(key)
        self._in_keys = keys

    @property
    def out_keys(self):
        if self._out_keys is None:
            keys = list(super().out_keys)
            if self.log_statistics:
                keys.extend(_STAT_KEYS)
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

    def _bounds(self, tensordict: TensorDictBase, old_dist, old_params, keys):
        low_key, high_key = self.tensor_keys.log_low, self.tensor_keys.log_high
        if low_key in keys and high_key in keys:
            log_low, log_high = tensordict.get(low_key), tensordict.get(high_key)
            return self._stored_bounds(tensordict, log_low, log_high)
        if low_key in keys or high_key in keys:
            raise KeyError(
                f"the tensordict holds only one of the TRGPPO bounds {low_key!r} and "
                f"{high_key!r}; KLToClip writes both (or remove both to have the loss "
                f"compute them)."
            )
        if old_dist is None and old_params is None:
            old_distribution(self.actor_network, tensordict)  # raises the KeyError
        for name in ("action", "sample_log_prob"):
            key = getattr(self.tensor_keys, name)
            if key not in keys:
                raise KeyError(
                    f"TRGClipPPOLoss needs {name} at {key!r} to compute the clipping "
                    f"bounds; set it with loss.set_keys({name}=...)."
                )
        action = tensordict.get(self.tensor_keys.action)
        log_prob = tensordict.get(self.tensor_keys.sample_log_prob)
        if old_params is not None:
            # the stored loc/scale, whitened directly: no distribution is built
            spec = self._gaussian
            limits = spec.limits
            if limits is not None and isinstance(limits[0], torch.Tensor):
                limits = tuple(t.to(action.device) for t in limits)
            z = whiten(action, *old_params, spec.squash, limits)
            eps = self._host_epsilon()
            delta, delta_max = self.delta, None
            if isinstance(delta, str):  # "auto"
                d = z.shape[-1]
                delta = gaussian_auto_delta(eps, d, self.method, self.delta_side)
                delta_max = gaussian_auto_delta_max(d, self.method, self.delta_side)
            return gaussian_sample_log_bounds(
                z, log_prob, delta, eps, self.method, self.validate,
                truncate=self.truncate, anneal_factor=self.anneal_factor,
                delta_max=delta_max,
            )  # fmt: skip
        advantage = None
        if self.delta == "auto" and is_discrete(old_dist):
            advantage = tensordict.get(self.tensor_keys.advantage, None)
            if advantage is None:
                self.value_estimator(
                    tensordict,
                    params=self._cached_critic_network_params_detached,
                    target_params=self.target_critic_network_params,
                )
                advantage = tensordict.get(self.tensor_keys.advantage)
        # truncated (or not) by trgppo_log_bounds itself
        return trgppo_log_bounds(
            old_dist, action, log_prob, self.delta, self.clip_epsilon, self.method,
            advantage=advantage, validate=self.validate, delta_side=self.delta_side,
            truncate=self.truncate, anneal_factor=self.anneal_factor,
            seed_dims=self.seed_dims,
        )  # fmt: skip

    def _stored_bounds(self, tensordict, log_low, log_high):
        low_key, high_key = self.tensor_keys.log_low, self.tensor_keys.log_high
        batch_shape = tensordict.get(self.tensor_keys.sample_log_prob).shape
        if log_low.shape != batch_shape or log_high.shape != batch_shape:
            raise ValueError(
                f"the TRGPPO bounds at {low_key!r}/{high_key!r} have shapes "
                f"{tuple(log_low.shape)}/{tuple(log_high.shape)}, but the log-prob has shape "
                f"{tuple(batch_shape)}; they must match (one bound per sample)."
            )
        if self.validate and not bool(torch.isfinite(log_low + log_high).all()):
            raise ValueError(
                f"the TRGPPO bounds at {low_key!r}/{high_key!r} hold NaN: whatever wrote "
                f"them (KLToClip with validate=False?) was given a broken batch."
            )
        if not self.truncate:
            return log_low.detach(), log_high.detach()
        # idempotent for bounds KLToClip truncated with the same epsilon
        return truncate_log_bounds(log_low.detach(), log_high.detach(), self._host_epsilon())

    def _host_epsilon(self):
        return host_epsilon(self.clip_epsilon)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = tensordict.keys(True)
        has_bounds = self.tensor_keys.log_low in keys and self.tensor_keys.log_high in keys
        old_dist, old_params = None, None
        # eager only: compiled, reading the distribution's parameters traces to a faster
        # graph (measured, benchmarks/bench_loss_overhead.py)
        fast = self._gaussian is not None and not torch.compiler.is_compiling()
        if fast and (self.log_statistics or not has_bounds):
            old_params = stored_gaussian_params(self.actor_network, tensordict, self._gaussian)
        if old_params is None and (self.log_statistics or not has_bounds):
            if not has_bounds:
                # computing the bounds may run the value estimator: keep the input untouched
                tensordict = tensordict.clone(False)
            try:
                old_dist = old_distribution(self.actor_network, tensordict)
            except KeyError:
                pass
        log_low, log_high = self._bounds(tensordict, old_dist, old_params, keys)
        low, high = log_low.unsqueeze(-1), log_high.unsqueeze(-1)
        if torch.compiler.is_compiling():
            # fresh tensors, not views: torch.compile rejects outputs aliasing inputs here
            low, high = low.clone(), high.clone()
        self._trg["bounds"] = (low, high)
        try:
            td_out = super().forward(tensordict)
            new_dist, log_weight = self._trg["dist"] or (None, None)
        finally:
            self._trg["bounds"] = None
            self._trg["dist"] = None
        if not self.log_statistics:
            return td_out
        with torch.no_grad():
            if new_dist is not None and old_params is not None:
                kl = diag_gaussian_kl(*old_params, new_dist)
            elif new_dist is not None and old_dist is not None:
                kl = policy_kl(old_dist, new_dist)
            else:
                # unbiased per-sample estimate from samples of pi_old: r - 1 - log r
                kl = torch.expm1(log_weight) - log_weight
            td_out.update(_statistics(log_low, log_high, kl, self._host_epsilon(), self.seed_dims))
        return td_out


def _statistics(log_low, log_high, kl, clip_epsilon, seed_dims: int) -> dict:
    # over the whole batch whatever its dimensions, per run for the seed dimensions: one
    # number per statistic (per run)
    lead = log_low.shape[:seed_dims]
    log_low, log_high, kl = (t.reshape(*lead, -1) for t in (log_low, log_high, kl))
    # stacked: at 64 samples each reduction is dispatch cost, not arithmetic
    dtype = log_high.dtype
    ratio_means = torch.stack([log_high, log_low]).exp().mean(-1)
    maxes = torch.stack([log_high, log_low.neg(), kl.to(dtype)]).amax(-1)
    extremes = maxes[:2].exp()
    if isinstance(clip_epsilon, torch.Tensor):
        eps = clip_epsilon.to(dtype)
        wider = (log_high > torch.log1p(eps)) | (log_low < torch.log1p(-eps))
    else:
        lower, upper = _log_sides(float(clip_epsilon), dtype)  # as the truncation rounds
        wider = (log_high > upper) | (log_low < lower)
    return {
        "clip_upper_mean": ratio_means[0],
        "clip_upper_max": extremes[0],
        "clip_lower_mean": ratio_means[1],
        "clip_lower_min": extremes[1].reciprocal(),
        "clip_wider_fraction": wider.to(dtype).mean(-1),
        "kl_mean": kl.mean(-1).to(dtype),
        "kl_max": maxes[2],
    }
