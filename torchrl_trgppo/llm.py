"""TRGPPO for language-model RL: TorchRL's ``GRPOLoss``, ``DAPO`` and ``CISPOLoss`` with
a per-token trust-region-guided clipping range."""

from __future__ import annotations

import torch
from torchrl.objectives.llm.grpo import (
    DAPO,
    CISPOLoss,
    CISPOLossOutput,
    DAPOLossOutput,
    GRPOLoss,
    GRPOLossOutput,
)

from torchrl_trgppo.token_bounds import (
    TOKEN_STATISTICS,
    check_token_delta,
    token_log_bounds,
    token_statistics,
)

__all__ = [
    "TRGDAPO",
    "TRGCISPOLoss",
    "TRGCISPOLossOutput",
    "TRGDAPOLossOutput",
    "TRGGRPOLoss",
    "TRGGRPOLossOutput",
]


def with_statistics(base: type, name: str) -> type:
    """``base`` (a TorchRL LLM loss output) with one optional field per statistic of
    :func:`~torchrl_trgppo.token_bounds.token_statistics` (``TOKEN_STATISTICS``; ``None``
    unless ``log_statistics=True``): the fields listed once, for the three losses."""
    namespace = {
        "__annotations__": dict.fromkeys(TOKEN_STATISTICS, "torch.Tensor | None"),
        "__doc__": f"``{base.__name__}`` and, with ``log_statistics=True``, the clipping "
        f"statistics of :func:`~torchrl_trgppo.token_bounds.token_statistics`.",
        "__module__": __name__,
        "__qualname__": name,
        **dict.fromkeys(TOKEN_STATISTICS),
    }
    return type(name, (base,), namespace)


TRGGRPOLossOutput = with_statistics(GRPOLossOutput, "TRGGRPOLossOutput")
TRGDAPOLossOutput = with_statistics(DAPOLossOutput, "TRGDAPOLossOutput")
TRGCISPOLossOutput = with_statistics(CISPOLossOutput, "TRGCISPOLossOutput")


class TokenTrustRegion:
    """The per-token TRGPPO range for a TorchRL LLM loss (``GRPOLoss`` and its
    subclasses), mixed in before it.

    ``GRPOLoss`` clamps every token's log-ratio to ``self._clip_bounds``,
    ``(log(1 - eps_low), log(1 + eps_high))``; here, inside ``forward``, that is each
    token's own range, computed in ``_log_weight`` from the stored (inference)
    log-probabilities and the loss's mask (attention, assistant or response tokens, as
    ``masking_strategy`` says, and ``kl_mask_threshold``'s filter). Everything else is
    the parent's.
    """

    def __init__(
        self,
        *args,
        delta: float | torch.Tensor | str = "auto",
        truncate: bool = True,
        validate: bool = True,
        log_statistics: bool = False,
        **kwargs,
    ):
        check_token_delta(delta)
        for name, value in (("truncate", truncate), ("validate", validate),
                            ("log_statistics", log_statistics)):  # fmt: skip
            if not isinstance(value, bool):
                raise ValueError(f"{name} must be True or False, got {value!r}.")
        super().__init__(*args, **kwargs)
        self.delta = delta
        self.truncate = truncate
        self.validate = validate
        self.log_statistics = log_statistics
        # per-forward scratch space, mutated in place (an nn.Module attribute assignment
        # costs on every call)
        self._trg = {"bounds": None, "statistics": None}

    @property
    def truncation_epsilon(self):
        """PPO's epsilon as the bounds read it: the loss's ``(clip_epsilon_low,
        clip_epsilon_high)`` buffers (schedulable in place)."""
        return self.clip_epsilon_low, self.clip_epsilon_high

    @property
    def _clip_bounds(self):
        # GRPOLoss clamps the log-weight to these; inside forward they are the per-token
        # TRGPPO bounds, shaped like the log-weight
        bounds = self._trg["bounds"]
        if bounds is not None:
            return bounds
        return super()._clip_bounds

    def _log_weight(self, tensordict, adv_shape):
        log_weight, dist, kl_approx, mask = super()._log_weight(tensordict, adv_shape)
        log_prob = tensordict.get(
            self.tensor_keys.sample_log_prob,
            as_padded_tensor=True,
            padding_side="left",
            padding_value=0.0,
        )
        valid = mask
        if self.kl_mask_threshold is not None and self.kl_mask_threshold > 0:
            # GRPOLoss.forward filters the same tokens after this call: its KL-mask is
            # 0.5 (log pi - log pi_inference)^2 <= threshold over the masked log-probs,
            # which is this log-weight
            lw = log_weight.detach().squeeze(-1)
            valid = valid & (0.5 * lw * lw <= self.kl_mask_threshold)
        advantage = tensordict.get(self.tensor_keys.advantage, as_padded_tensor=True)
        if advantage.ndim == log_weight.ndim:  # one per sequence ([B, 1, 1]) broadcasts
            advantage = torch.broadcast_to(advantage, log_weight.shape)
        eps = self.truncation_epsilon
        with torch.no_grad():
            log_low, log_high, delta = token_log_bounds(
                log_prob.detach(), valid, advantage.detach(), self.delta, eps,
                truncate=self.truncate, validate=self.validate,
            )  # fmt: skip
        log_low = log_low.to(log_weight.dtype).unsqueeze(-1)
        log_high = log_high.to(log_weight.dtype).unsqueeze(-1)
        self._trg["bounds"] = (log_low, log_high)
        if self.log_statistics:
            self._trg["statistics"] = token_statistics(
                log_low.squeeze(-1), log_high.squeeze(-1), log_weight, log_prob, valid, delta,
                eps,
            )  # fmt: skip
        return log_weight, dist, kl_approx, mask

    def forward(self, tensordict):
        try:
            out = super().forward(tensordict)
            statistics = self._trg["statistics"]
        finally:
            self._trg["bounds"] = None
            self._trg["statistics"] = None
        if statistics is not None:
            for name, value in statistics.items():
                setattr(out, name, value)
        return out


class TRGGRPOLoss(TokenTrustRegion, GRPOLoss):
    """GRPO with TRGPPO's per-token clipping range (Wang et al., NeurIPS 2019), a drop-in
    for TorchRL's ``GRPOLoss``.

    GRPO clips every token's ratio :math:`r_t = \\pi(y_t|x, y_{<t}) /
    \\pi_{old}(y_t|x, y_{<t})` to ``[1 - eps_low, 1 + eps_high]``. TRGPPO gives each
    token the extreme ratios any next-token distribution within
    :math:`D_{KL}(\\pi_{old} \\| \\pi) \\le \\delta` of the old one can reach (Eq. 3),
    truncated to PPO's range:

    .. math::

        L = -\\mathrm{agg}_t \\Big[\\min\\big(r_t \\hat A_t,\\;
            \\mathrm{clip}(r_t, l^{\\delta,\\epsilon}_t, u^{\\delta,\\epsilon}_t)
            \\hat A_t\\big)\\Big]

    The range of a categorical depends only on the old probability :math:`p` of the
    token (Eq. 4: the extremal distribution rescales the rest of the vocabulary), so it
    costs O(1) per token whatever the vocabulary: wide for rare tokens (their ratio may
    reach about :math:`\\delta / p`), PPO's for likely ones. This is DAPO's
    "clip-higher" (a wider upper range so that unlikely tokens can grow), derived per
    token from a trust region rather than set by hand. The old probabilities are the
    stored inference log-probabilities (``tensor_keys.sample_log_prob``); the bounds
    honour the loss's masks (``masking_strategy``, padding, ``kl_mask_threshold``).

    Keyword Args:
        delta (float, 0-d Tensor or "auto"): the per-token trust-region radius;
            ``"auto"`` is the paper's per-batch rule (Section 5.2) over the batch's
            valid tokens, each on its advantage's side: the largest KL any token needs
            for its ratio to reach PPO's. Defaults to ``"auto"``.
        truncate (bool): PPO's truncation of the range (never narrower than
            ``[1 - eps_low, 1 + eps_high]``). Defaults to True.
        validate (bool): check ``delta`` and the epsilons at every forward (one host
            read). ``False``: no host synchronisation in the forward. Defaults to True.
        log_statistics (bool): add the clipping statistics of
            :func:`~torchrl_trgppo.token_bounds.token_statistics` (the batch's delta,
            mean ranges, clip fractions and ranges by old-probability bucket) to the
            output. Defaults to False.
        **kwargs: every ``GRPOLoss`` argument (``clip_epsilon``, ``aggregation``,
            ``masking_strategy``, ``kl_mask_threshold``, ``kl_to_ref_coeff``, ...).

    Example:
        >>> loss = TRGGRPOLoss(actor_network, clip_epsilon=0.2, delta=0.02)  # doctest: +SKIP
        >>> out = loss(data)  # doctest: +SKIP
        >>> out.loss_objective.backward()  # doctest: +SKIP
    """

    output_type = TRGGRPOLossOutput


class TRGDAPO(TokenTrustRegion, DAPO):
    """:class:`TRGGRPOLoss` over TorchRL's ``DAPO`` (asymmetric ``clip_epsilon``, e.g.
    ``(0.2, 0.28)``, to which each token's range is truncated)."""

    output_type = TRGDAPOLossOutput


class TRGCISPOLoss(TokenTrustRegion, CISPOLoss):
    """:class:`TRGGRPOLoss` over TorchRL's ``CISPOLoss``: its clipped importance weight
    ``clip(r_t, l_t, u_t) A_t`` with each token's own range."""

    output_type = TRGCISPOLossOutput
