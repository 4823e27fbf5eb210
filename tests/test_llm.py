"""TRGPPO for token policies (issue 39): the per-token bounds and the TRG-GRPO losses.

The bounds' tests need only torch; the losses' run a real ``transformers`` model (a tiny
Qwen2 from its config, random weights, a tokenizer trained here) through TorchRL's
``TransformersWrapper``, and are skipped without the ``llm`` extra."""

from __future__ import annotations

import copy
import importlib.util
import math
import re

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
    # one advantage per sequence ([B, 1, 1]) broadcasts over its tokens, as in GRPOLoss
    per_sequence = data.clone()
    per_sequence["advantage"] = data["advantage"][:, :1].clone()
    again = loss(per_sequence)
    torch.testing.assert_close(again.loss_objective, out.loss_objective)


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


# --------------------------------------------------------------------------------------
# The experiment: the digit-sum task and its app
# --------------------------------------------------------------------------------------


def test_the_digit_sum_reward():
    """1 for digits that sum to the target, falling by 1/5 per unit off, 0 from 5 off or
    for an answer that is not `digits` single digits."""
    from torchrl_trgppo.experiments.llm_digits import reward

    assert reward("3 4", 7, 2) == (1.0, True)
    assert reward(" 3 4 ", 9, 2) == (pytest.approx(0.6), True)
    assert reward("9 9", 0, 2) == (0.0, True)
    assert reward("34", 7, 2) == (0.0, False)
    assert reward("3 4 5", 12, 2) == (0.0, False)
    assert reward("3 x", 3, 2) == (0.0, False)


@pytest.mark.parametrize(
    "override,named",
    [
        ({"algos": ["grpo", "ppo"]}, "algos must be distinct entries"),
        ({"run": {"group": 1}}, "run.group must be at least 2"),
        ({"run": {"digits": 5}}, "run.digits must be at most 4"),
        ({"run": {"clip_epsilon": 1.5}}, "run.clip_epsilon must be a number in (0, 1)"),
        ({"run": {"delta": -1}}, "run.delta must be 'auto' or a positive number"),
        ({"stop_at_iteration": 0}, "stop_at_iteration must be null or a positive integer"),
    ],
)
def test_the_llm_settings_are_checked_by_name(override, named):
    from omegaconf import OmegaConf

    from torchrl_trgppo.experiments.config import ConfigError, validate_llm_config
    from torchrl_trgppo.experiments.schema import LLMConfig

    cfg = OmegaConf.merge(OmegaConf.structured(LLMConfig), override)
    with pytest.raises(ConfigError, match=re.escape(named)):
        validate_llm_config(cfg)
    validate_llm_config(OmegaConf.structured(LLMConfig))  # the defaults pass


def test_the_llm_app_refuses_a_setting_before_any_work(tmp_path):
    """A refused setting ends the app with one line naming it, exit status 2, nothing
    written in the run folder."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, str(root / "examples" / "llm.py"), "+bogus=1", "run.group=1",
         f"hydra.run.dir={tmp_path / 'run'}"],
        capture_output=True, text=True, timeout=120, cwd=root,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr[-2000:]
    assert "bogus is not a setting" in out.stderr and "Traceback" not in out.stderr
    assert not list((tmp_path / "run").glob("*/seed_*"))


@needs_transformers
@pytest.mark.slow
def test_the_llm_app_runs_resumes_and_reports(tmp_path):
    """The app end to end at a tiny size: a first command stops every run at iteration
    2 with a checkpoint, a second resumes them to 4, and the rows of a resumed run equal
    those of a run made in one go (the generator's and the optimiser's states restored);
    then the report: summary.json with intervals, README.md and the figures."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from torchrl_trgppo.experiments.llm_digits import COLUMNS, read_rows

    root = Path(__file__).resolve().parents[1]
    small = ["seeds=2", "workers=2", "run.iterations=4", "run.sft_steps=3", "run.prompts=2",
             "run.group=4", "run.checkpoint_every=1"]  # fmt: skip

    def app(run_dir, *extra):
        return subprocess.run(
            [sys.executable, str(root / "examples" / "llm.py"), *small, *extra,
             f"hydra.run.dir={run_dir}"],
            capture_output=True, text=True, timeout=600, cwd=root,
        )  # fmt: skip

    chunked, whole = tmp_path / "chunked", tmp_path / "whole"
    first = app(chunked, "stop_at_iteration=2")
    assert first.returncode == 0, first.stderr[-3000:]
    assert "stopped at iteration 2" in first.stdout
    assert len(read_rows(chunked / "trg_grpo" / "seed_1" / "metrics.csv")) == 2
    second = app(chunked)
    assert second.returncode == 0, second.stderr[-3000:]
    assert app(whole).returncode == 0
    for algo in ("grpo", "dapo", "trg_grpo"):
        a = read_rows(chunked / algo / "seed_1" / "metrics.csv")
        b = read_rows(whole / algo / "seed_1" / "metrics.csv")
        assert len(a) == len(b) == 4
        for row_a, row_b in zip(a, b):
            for column in COLUMNS:
                if column != "seconds":
                    x, y = row_a[column], row_b[column]
                    assert (math.isnan(x) and math.isnan(y)) or x == y, (algo, column)
    summary = json.loads((chunked / "summary.json").read_text())
    assert set(summary["algorithms"]) == {"grpo", "dapo", "trg_grpo"}
    assert len(summary["algorithms"]["trg_grpo"]["iqm"]) == 3
    assert (chunked / "README.md").is_file() and (chunked / "llm_curves.png").is_file()
    assert "final reward IQM" in second.stdout


@pytest.mark.compile
@pytest.mark.slow
@pytest.mark.parametrize("delta", [0.05, "auto"])
def test_token_bounds_and_objective_compile_with_fullgraph(delta):
    """The per-token bounds (validate=False) and GRPO's clamped objective with them, as
    TRGGRPOLoss computes them, under torch.compile(fullgraph=True): the eager values (no
    graph break, no host read), with the loss's buffers as PPO's epsilon."""
    log_prob, valid, advantage = _tokens(seed=4, shape=(6, 20))
    log_weight = torch.randn(6, 20, 1, generator=torch.Generator().manual_seed(5)) * 0.3
    eps = (torch.tensor(0.2), torch.tensor(0.28))

    def objective(log_weight, log_prob, valid, advantage):
        low, high, d = token_log_bounds(log_prob, valid, advantage, delta, eps, validate=False)
        clamped = log_weight.clamp(low.unsqueeze(-1), high.unsqueeze(-1))
        gain = torch.minimum(log_weight.exp() * advantage, clamped.exp() * advantage)
        return -gain, d

    eager = objective(log_weight, log_prob, valid, advantage)
    compiled = torch.compile(objective, fullgraph=True)(log_weight, log_prob, valid, advantage)
    for a, b in zip(eager, compiled):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
