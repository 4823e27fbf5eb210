"""TRGPPO's range for token policies: stored token log-probabilities and masks to
per-token bounds and their statistics (the bounds layer of :mod:`torchrl_trgppo.llm`).

A language model's next-token distribution is one categorical over the vocabulary, so a
token's TRGPPO range depends only on its old probability ``p`` (the paper, Section 4: the
extremal policy rescales the rest of the vocabulary), whatever the vocabulary's size:
:func:`~torchrl_trgppo.kl2clip.discrete_log_bounds` per token, at O(1) cost.
"""

from __future__ import annotations

import torch

from torchrl_trgppo.bounds import check_trgppo_settings
from torchrl_trgppo.kl2clip import (
    check_clip_epsilon,
    discrete_delta_from_epsilon,
    discrete_log_bounds,
    log_epsilon_sides,
    truncate_log_bounds,
)

__all__ = ["PROB_BUCKETS", "TOKEN_STATISTICS", "token_log_bounds", "token_statistics"]

#: the upper edges of the old-probability buckets of :func:`token_statistics` (the last
#: bucket is ``(0.9, 1]``)
PROB_BUCKETS = (0.01, 0.1, 0.5, 0.9)

#: the names of :func:`token_statistics`' outputs
TOKEN_STATISTICS = (
    "delta",
    "clip_upper_mean",
    "clip_lower_mean",
    "clip_wider_fraction",
    "token_fraction_by_prob",
    "clip_fraction_by_prob",
    "clip_upper_by_prob",
    "clip_lower_by_prob",
)


def check_token_delta(delta) -> None:
    """``delta`` of a token loss: a positive number, a positive 0-d tensor or
    ``"auto"``, checked at construction by name (the bounds layer's check, and one
    value for every token)."""
    check_trgppo_settings(delta, None, "exact")
    if isinstance(delta, torch.Tensor) and delta.ndim:
        raise ValueError(f"delta must be a number or a 0-d tensor, got shape {tuple(delta.shape)}.")


def token_log_bounds(
    log_prob: torch.Tensor,
    valid: torch.Tensor,
    advantage: torch.Tensor,
    delta,
    clip_epsilon,
    *,
    truncate: bool = True,
    validate: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-token TRGPPO bounds (Eq. 3-4) of a batch of sequences.

    Each valid token's range is its categorical range at its old probability
    ``p = exp(log_prob)`` (:func:`~torchrl_trgppo.kl2clip.discrete_log_bounds`),
    truncated to PPO's ``[1 - eps_low, 1 + eps_high]``. ``delta="auto"`` is the paper's
    per-batch rule (Section 5.2, :func:`~torchrl_trgppo.kl2clip.discrete_delta_from_epsilon`)
    over the valid tokens, each on its advantage's side: the largest KL any valid token
    needs for its ratio to reach PPO's, so that no valid token's range is narrower than
    PPO's before truncation.

    Tokens outside ``valid`` (padding, prompt, masked) are read as ``p = 1``, whose
    range is PPO's after truncation, and take no part in the rule. A stored log-prob
    above 0 (an inference engine's rounding) is read as ``p = 1`` too.

    Args:
        log_prob: the inference policy's log-probability of each token, ``[..., T]``.
        valid: the tokens the loss counts, a boolean tensor of ``log_prob``'s shape
            (it should already leave out non-finite log-probs, as ``GRPOLoss``'s does).
        advantage: one per token, ``log_prob``'s number of elements (``[..., T, 1]``).
        delta: the trust-region radius, a positive number or 0-d tensor, or ``"auto"``.
        clip_epsilon: PPO's epsilon, a number, a 0-d tensor or a pair ``(low, high)``.
        truncate: PPO's truncation of the range. Defaults to True.
        validate: check ``delta`` and ``clip_epsilon`` (one host read). Defaults to True.

    Returns:
        ``(log_low, log_high, delta)``: the bounds, ``log_prob``'s shape and dtype, and
        the delta they were solved at, a 0-d tensor.

    Example:
        >>> import torch
        >>> lp = torch.tensor([[0.9, 0.5, 0.01]]).log()
        >>> valid = torch.ones(1, 3, dtype=torch.bool)
        >>> low, high, _ = token_log_bounds(lp, valid, torch.ones(1, 3, 1), 0.02, 0.2)
        >>> high.exp()  # the rare token may grow further than PPO's 1.2
        tensor([[1.2000, 1.2000, 4.4270]])
    """
    if valid.shape != log_prob.shape or valid.dtype != torch.bool:
        raise ValueError(
            f"valid must be a boolean mask of log_prob's shape {tuple(log_prob.shape)}, got "
            f"{valid.dtype} {tuple(valid.shape)}."
        )
    if advantage.numel() != log_prob.numel():
        raise ValueError(
            f"advantage must have one entry per token: {log_prob.numel()} tokens, "
            f"{advantage.numel()} advantages."
        )
    check_clip_epsilon(clip_epsilon, read=validate)
    # p = 1 where the loss does not look (padding may hold NaN) or rounding went past 1
    lp = torch.where(valid, log_prob, 0.0).clamp(max=0.0)
    if isinstance(delta, str):
        adv = torch.where(valid, advantage.reshape(log_prob.shape), 0.0)  # A = 0: left out
        delta = discrete_delta_from_epsilon(lp, adv, clip_epsilon, validate=False)
    log_low, log_high = discrete_log_bounds(lp, delta, validate=validate)
    if truncate:
        log_low, log_high = truncate_log_bounds(log_low, log_high, clip_epsilon)
    if not isinstance(delta, torch.Tensor):  # solved at the number itself, reported as one
        delta = torch.tensor(float(delta), dtype=log_prob.dtype, device=log_prob.device)
    return log_low, log_high, delta


def token_statistics(
    log_low: torch.Tensor,
    log_high: torch.Tensor,
    log_weight: torch.Tensor,
    log_prob: torch.Tensor,
    valid: torch.Tensor,
    delta: torch.Tensor,
    clip_epsilon,
) -> dict[str, torch.Tensor]:
    """The clipping statistics of a token batch, over its valid tokens, detached, with no
    host read.

    ``clip_upper_mean``/``clip_lower_mean`` are the mean ``u`` and ``l`` (ratio space),
    ``clip_wider_fraction`` the share of tokens whose range is wider than PPO's, and the
    ``*_by_prob`` entries the same by old-probability bucket (:data:`PROB_BUCKETS`:
    ``[0, 0.01], (0.01, 0.1], ...``): the share of tokens in each
    (``token_fraction_by_prob``), the share of a bucket's tokens whose ratio lies outside
    its range (``clip_fraction_by_prob``), and the bucket's mean ``u`` and ``l`` (NaN
    for an empty bucket).

    Args:
        log_low, log_high: the tokens' bounds, ``[..., T]``.
        log_weight: the log-ratio of each token, ``[..., T]`` or ``[..., T, 1]``.
        log_prob: the old log-probabilities, ``[..., T]``.
        valid: the tokens counted.
        delta: the delta the bounds were solved at (reported as it is).
        clip_epsilon: PPO's epsilon (for ``clip_wider_fraction``).
    """
    with torch.no_grad():
        dtype = log_low.dtype
        lw = log_weight.reshape(log_low.shape).detach()
        w = valid.to(dtype)
        count = w.sum().clamp_min(1.0)
        up, low = log_high.exp(), log_low.exp()
        log_down, log_up = log_epsilon_sides(clip_epsilon, dtype)
        wider = (log_high > log_up) | (log_low < log_down)
        clipped = ((lw < log_low) | (lw > log_high)).to(dtype)
        edges = torch.tensor(PROB_BUCKETS, dtype=dtype, device=log_low.device)
        p = torch.where(valid, log_prob, 0.0).clamp(max=0.0).exp()
        bucket = torch.nn.functional.one_hot(torch.bucketize(p, edges), len(PROB_BUCKETS) + 1).to(
            dtype
        ) * w.unsqueeze(-1)
        flat = bucket.reshape(-1, bucket.shape[-1])
        in_bucket = flat.sum(0)

        def by_bucket(x):
            return (flat * x.reshape(-1, 1)).sum(0) / in_bucket

        return {
            "delta": torch.as_tensor(delta).detach().to(dtype).reshape(()),
            "clip_upper_mean": (up * w).sum() / count,
            "clip_lower_mean": (low * w).sum() / count,
            "clip_wider_fraction": (wider.to(dtype) * w).sum() / count,
            "token_fraction_by_prob": in_bucket / count,
            "clip_fraction_by_prob": by_bucket(clipped),
            "clip_upper_by_prob": by_bucket(up),
            "clip_lower_by_prob": by_bucket(low),
        }
