"""TRGPPO for token policies (issue 39): the per-token bounds and the TRG-GRPO losses.

The bounds' tests need only torch; the losses' run a real ``transformers`` model (a tiny
Qwen2 from its config, random weights, a tokenizer trained here) through TorchRL's
``TransformersWrapper``, and are skipped without the ``llm`` extra."""

from __future__ import annotations

import copy
import importlib.util
import math

import pytest
import torch

from torchrl_trgppo import discrete_delta_from_epsilon, discrete_log_bounds, truncate_log_bounds
from torchrl_trgppo.token_bounds import PROB_BUCKETS, token_log_bounds, token_statistics

HAS_TRANSFORMERS = importlib.util.find_spec("transformers") is not None
needs_transformers = pytest.mark.skipif(
    not HAS_TRANSFORMERS, reason="the llm extra (transformers) is not installed"
)


def _tokens(seed=0, shape=(4, 12)):
    g = torch.Generator().manual_seed(seed)
    # old probabilities from rare to almost sure, as a language model's are
    log_prob = -torch.rand(shape, generator=g).pow(3).mul(9.0)
    valid = torch.rand(shape, generator=g) > 0.3
    advantage = torch.randn(shape[0], 1, 1, generator=g).expand(*shape, 1).clone()
    return log_prob, valid, advantage


# --------------------------------------------------------------------------------------
# The bounds
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("eps", [0.2, (0.2, 0.28)])
def test_token_bounds_are_each_tokens_categorical_bounds(eps):
    """A valid token's range is discrete_log_bounds at its own p, truncated to PPO's;
    a token the loss does not count gets PPO's range exactly. Fails if the masks, the
    truncation or the per-token solve are wrong."""
    log_prob, valid, advantage = _tokens()
    low, high, delta = token_log_bounds(log_prob, valid, advantage, 0.05, eps)
    want_low, want_high = truncate_log_bounds(*discrete_log_bounds(log_prob, 0.05), eps)
    assert torch.equal(low[valid], want_low[valid]) and torch.equal(high[valid], want_high[valid])
    lo, hi = (eps, eps) if isinstance(eps, float) else eps
    torch.testing.assert_close(low[~valid], torch.full_like(low[~valid], math.log1p(-lo)))
    torch.testing.assert_close(high[~valid], torch.full_like(high[~valid], math.log1p(hi)))
    assert float(delta) == pytest.approx(0.05)
    assert low.dtype == log_prob.dtype and low.shape == log_prob.shape
    # rare tokens get the widest upper ranges
    rare = valid & (log_prob < math.log(0.01))
    assert bool((high[rare] > math.log1p(hi) + 0.5).all())


def test_auto_delta_is_the_papers_rule_over_the_valid_tokens():
    """delta='auto' is discrete_delta_from_epsilon over the valid tokens only, each on
    its advantage's side; no valid token's range is then narrower than PPO's before
    truncation. Fails if masked tokens take part in the rule."""
    log_prob, valid, advantage = _tokens(seed=1)
    low, high, delta = token_log_bounds(log_prob, valid, advantage, "auto", 0.2, truncate=False)
    want = discrete_delta_from_epsilon(log_prob[valid], advantage.squeeze(-1)[valid], 0.2)
    torch.testing.assert_close(delta, want)
    up = valid & (advantage.squeeze(-1) > 0) & (log_prob + math.log(1.2) < 0)
    down = valid & (advantage.squeeze(-1) < 0)
    assert bool((high[up] >= math.log(1.2) - 1e-6).all())
    assert bool((low[down] <= math.log(0.8) + 1e-6).all())
    # a masked token that would dominate the rule (p just below 1/1.2, A > 0) is left out
    log_prob2, valid2 = log_prob.clone(), valid.clone()
    log_prob2[0, 0], valid2[0, 0] = math.log(0.83), False
    advantage2 = advantage.clone()
    advantage2[0, 0] = 1.0
    _, _, masked = token_log_bounds(log_prob2, valid2, advantage2, "auto", 0.2)
    valid2[0, 0] = True
    _, _, counted = token_log_bounds(log_prob2, valid2, advantage2, "auto", 0.2)
    assert float(counted) > float(masked)


def test_token_bounds_read_padding_and_log_probs_above_zero_as_certain():
    """NaN in masked padding never reaches the bounds; a stored log-prob above 0 (an
    inference engine's rounding) is read as p = 1, whose range is PPO's."""
    log_prob = torch.tensor([[math.nan, 0.3, math.log(0.5)]])
    valid = torch.tensor([[False, True, True]])
    low, high, _ = token_log_bounds(log_prob, valid, torch.ones(1, 3, 1), 0.05, 0.2)
    assert bool(torch.isfinite(low).all() & torch.isfinite(high).all())
    assert high[0, 1].item() == pytest.approx(math.log(1.2)) and high[0, 2] > math.log(1.2)


def test_token_bounds_name_their_bad_inputs():
    log_prob, valid, advantage = _tokens()
    with pytest.raises(ValueError, match="valid must be a boolean mask"):
        token_log_bounds(log_prob, valid[:, :3], advantage, 0.05, 0.2)
    with pytest.raises(ValueError, match="advantage must have one entry per token"):
        token_log_bounds(log_prob, valid, advantage[:2], 0.05, 0.2)
    with pytest.raises(ValueError, match="clip_epsilon"):
        token_log_bounds(log_prob, valid, advantage, 0.05, 1.5)


def test_token_statistics_by_probability_bucket():
    """The buckets hold every valid token once; a bucket's clip fraction is the share
    of its tokens outside their range; an empty bucket reports NaN."""
    log_prob, valid, advantage = _tokens(seed=2, shape=(8, 40))
    low, high, delta = token_log_bounds(log_prob, valid, advantage, 0.05, 0.2)
    log_weight = torch.randn(log_prob.shape, generator=torch.Generator().manual_seed(3)) * 0.3
    stats = token_statistics(low, high, log_weight, log_prob, valid, delta, 0.2)
    assert stats["token_fraction_by_prob"].shape == (len(PROB_BUCKETS) + 1,)
    assert float(stats["token_fraction_by_prob"].sum()) == pytest.approx(1.0)
    p = log_prob.exp()
    top = valid & (p > PROB_BUCKETS[-1])
    outside = (log_weight < low) | (log_weight > high)
    want = outside[top].float().mean()
    torch.testing.assert_close(stats["clip_fraction_by_prob"][-1], want)
    assert float(stats["clip_upper_by_prob"][0]) > float(stats["clip_upper_by_prob"][-1])
    only_likely = token_statistics(low, high, log_weight, log_prob, top, delta, 0.2)
    assert math.isnan(float(only_likely["clip_upper_by_prob"][0]))


# --------------------------------------------------------------------------------------
# The losses, on a real transformers model
# --------------------------------------------------------------------------------------

PROMPTS = ["What is 2+2?", "Name a colour.", "Count to three.", "Say hello."]
RESPONSES = ["2 + 2 = 4.", "Blue, like the sea at noon.", "One, two, three.", "Hello!"]


@pytest.fixture(scope="module")
def scored():
    """The inference policy's scores of four conversations, and a policy a few
    gradient steps away from it (ratios away from 1)."""
    from torchrl.modules.llm import TransformersWrapper

    from torchrl_trgppo.experiments.tiny_lm import build_tokenizer, chat_batch, tiny_causal_lm

    tokenizer = build_tokenizer(PROMPTS + RESPONSES + ["system user assistant"])
    model = tiny_causal_lm(len(tokenizer), hidden=32, heads=2, seed=0)
    old = TransformersWrapper(
        model, tokenizer=tokenizer, generate=False, pad_output=True, input_mode="history"
    )
    with torch.no_grad():
        data = old(chat_batch(PROMPTS, RESPONSES))
    tokens = data.get(("tokens", "full"), as_padded_tensor=True)
    reward = torch.tensor([1.0, -1.0, 0.5, -0.5])
    data["advantage"] = reward.view(-1, 1, 1).expand(*tokens.shape, 1).clone()
    new_model = copy.deepcopy(model)
    with torch.no_grad():
        for param in new_model.parameters():
            param.add_(torch.randn_like(param) * 0.3)
    new = TransformersWrapper(
        new_model, tokenizer=tokenizer, generate=False, pad_output=True, input_mode="history"
    )
    return new, data


@needs_transformers
@pytest.mark.parametrize("aggregation", ["token_mean", "prompt_mean", "none"])
@pytest.mark.parametrize("masking_strategy", ["sft", "rlhf"])
def test_trg_grpo_at_a_vanishing_trust_region_is_grpo(scored, aggregation, masking_strategy):
    """With delta -> 0 every token's range truncates to PPO's: the loss and every
    output equal GRPOLoss's on the same batch, for each aggregation and mask. Fails if
    the drop-in changes anything but the range."""
    from torchrl.objectives.llm.grpo import GRPOLoss, GRPOLossOutput

    from torchrl_trgppo.llm import TRGGRPOLoss

    policy, data = scored
    kwargs = dict(aggregation=aggregation, masking_strategy=masking_strategy)
    out = TRGGRPOLoss(policy, delta=1e-12, **kwargs)(data.clone())
    want = GRPOLoss(policy, **kwargs)(data.clone())
    assert isinstance(out, GRPOLossOutput)
    for name in ("loss_objective", "clip_fraction", "ESS", "kl_approx", "entropy"):
        torch.testing.assert_close(getattr(out, name), getattr(want, name), rtol=1e-6, atol=1e-7)
    assert out.delta is None  # statistics only when asked
    assert float(want.clip_fraction) > 0  # the perturbed policy's ratios do leave the range


@needs_transformers
@pytest.mark.parametrize("kind", ["grpo", "dapo", "cispo"])
def test_each_token_is_clipped_to_its_own_range(scored, kind):
    """aggregation='none' gives the per-token objective: it equals the parent's formula
    with each token's log-ratio clamped to its own token_log_bounds range; the loss
    backpropagates into the policy and clips less than GRPO where rare tokens move."""
    from torchrl.objectives.llm.grpo import DAPO, CISPOLoss, GRPOLoss

    from torchrl_trgppo.llm import TRGDAPO, TRGCISPOLoss, TRGGRPOLoss

    classes = {"grpo": (TRGGRPOLoss, GRPOLoss), "dapo": (TRGDAPO, DAPO),
               "cispo": (TRGCISPOLoss, CISPOLoss)}  # fmt: skip
    eps = (0.2, 0.28) if kind == "dapo" else 0.2
    policy, data = scored
    trg_class, base_class = classes[kind]
    loss = trg_class(policy, clip_epsilon=eps, delta=0.05, aggregation="none",
                     masking_strategy="rlhf", log_statistics=True)  # fmt: skip
    out = loss(data.clone())
    base = base_class(policy, clip_epsilon=eps, aggregation="none", masking_strategy="rlhf")
    # the parent's objective, recomputed with the per-token bounds
    scratch = data.clone()
    log_weight, _, _, mask = base._log_weight(scratch, adv_shape=data["advantage"].shape[:-1])
    log_prob = data.get(("log_probs", "full"), as_padded_tensor=True)
    low, high, _ = token_log_bounds(log_prob, mask, data["advantage"], 0.05, eps)
    clamped = torch.minimum(torch.maximum(log_weight, low.unsqueeze(-1)), high.unsqueeze(-1))
    adv = data["advantage"]
    if kind == "cispo":
        want = -(clamped.exp() * adv)
    else:
        want = -torch.minimum(log_weight.exp() * adv, clamped.exp() * adv)
    want = torch.where(mask.unsqueeze(-1), want, torch.zeros_like(want))
    torch.testing.assert_close(out.loss_objective, want, rtol=1e-5, atol=1e-6)
    out.loss_objective.sum().backward()
    grads = [p.grad for p in policy.model.parameters() if p.grad is not None]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)
    policy.model.zero_grad()
    assert float(out.clip_upper_mean) > 1.2 and float(out.delta) == pytest.approx(0.05)
    assert out.clip_fraction_by_prob.shape == (len(PROB_BUCKETS) + 1,)


@needs_transformers
def test_the_rule_honours_the_kl_mask(scored):
    """With kl_mask_threshold, the tokens GRPOLoss filters out take no part in
    delta='auto': the statistics' delta is the rule over the tokens that pass."""
    from torchrl_trgppo.llm import TRGGRPOLoss

    policy, data = scored
    plain = TRGGRPOLoss(policy, masking_strategy="rlhf", log_statistics=True)(data.clone())
    base = TRGGRPOLoss(policy, masking_strategy="rlhf")
    scratch = data.clone()
    log_weight, _, _, mask = base._log_weight(scratch, adv_shape=data["advantage"].shape[:-1])
    lw = log_weight.squeeze(-1).detach()
    log_prob = data.get(("log_probs", "full"), as_padded_tensor=True)
    # the token that sets delta (the likeliest counted one) fails the KL-mask
    star = torch.where(mask, log_prob, -math.inf).argmax()
    threshold = 0.25 * float(lw.reshape(-1)[star]) ** 2
    filtered = TRGGRPOLoss(
        policy, masking_strategy="rlhf", log_statistics=True, kl_mask_threshold=threshold
    )(data.clone())
    passing = mask & (0.5 * lw * lw <= threshold)
    _, _, want = token_log_bounds(log_prob, passing, data["advantage"], "auto", 0.2)
    torch.testing.assert_close(filtered.delta, want.to(filtered.delta.dtype))
    assert float(plain.delta) != float(filtered.delta)


@needs_transformers
def test_trg_losses_refuse_bad_settings_by_name(scored):
    from torchrl_trgppo.llm import TRGGRPOLoss

    policy, _ = scored
    with pytest.raises(ValueError, match="delta must be"):
        TRGGRPOLoss(policy, delta="wide")
    with pytest.raises(ValueError, match="delta must be"):
        TRGGRPOLoss(policy, delta=-0.1)
    with pytest.raises(ValueError, match="validate must be True or False"):
        TRGGRPOLoss(policy, validate="yes")
