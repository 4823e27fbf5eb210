"""Bad inputs to the library stop by name (or work): each case named in the issue on
silently wrong results, at the layer that receives it."""

from __future__ import annotations

import math

import pytest
import torch
from test_loss import batch, categorical_actor, critic, gaussian_actor

from torchrl_trgppo import (
    KLToClip,
    TRGClipPPOLoss,
    bernoulli_kl,
    discrete_delta_from_epsilon,
    discrete_log_bounds,
    gaussian_log_bounds,
    truncate_log_bounds,
)


def test_a_flag_is_not_a_radius():
    """delta=True is refused by the math as by the loss, not taken as 1.0."""
    with pytest.raises(ValueError, match="delta must be a positive float or tensor, got True"):
        gaussian_log_bounds(torch.zeros(3, 2), True)
    with pytest.raises(ValueError, match="delta must be a positive float or tensor, got True"):
        discrete_log_bounds(torch.full((3,), -0.5), True)


def test_integer_bounds_are_refused():
    """Integer tensors in truncate_log_bounds stop by name instead of giving (0, 0)."""
    with pytest.raises(ValueError, match="log_low must be a floating-point tensor"):
        truncate_log_bounds(torch.zeros(3, dtype=torch.long), torch.zeros(3), 0.2)
    with pytest.raises(ValueError, match="log_high must be a floating-point tensor"):
        truncate_log_bounds(torch.zeros(3), torch.ones(3, dtype=torch.int32), 0.2)


def test_bernoulli_kl_takes_numbers_and_half_precision():
    """Python floats work; float16 inputs keep a KL of 2e-6 (computed in float64)."""
    log_p, log_q = math.log(0.5), math.log(0.502)
    want = 0.5 * math.log(0.5 / 0.502) + 0.5 * math.log(0.5 / 0.498)
    assert bernoulli_kl(log_p, log_q).item() == pytest.approx(want, rel=1e-12)
    lp16, lq16 = torch.tensor([log_p, log_q], dtype=torch.float16)
    half = bernoulli_kl(lp16, lq16)
    assert half.dtype == torch.float16
    # the KL of the inputs as float16 holds them, not 0
    want16 = bernoulli_kl(lp16.double(), lq16.double()).item()
    assert want16 > 1e-6 and half.item() == pytest.approx(want16, rel=1e-2)  # fp16 subnormal


def test_empty_batches_give_empty_bounds():
    """An empty categorical batch with delta="auto" gives delta 0 and empty bounds."""
    empty = torch.zeros(0)
    assert discrete_delta_from_epsilon(empty, empty, 0.2).item() == 0.0
    low, high = discrete_log_bounds(empty, 0.05)
    assert low.shape == high.shape == (0,)
    actor = categorical_actor()
    td = batch(actor)[:0]
    out = KLToClip(actor)(td)
    assert out["clip_log_low"].shape == (0,)


def test_a_nan_advantage_is_named_as_the_advantage():
    """delta="auto" on a categorical policy reads the advantage: a NaN there is named,
    not blamed on delta."""
    actor = categorical_actor()
    td = batch(actor)
    td["advantage"][3] = math.nan
    with pytest.raises(ValueError, match="the advantage holds NaN"):
        KLToClip(actor)(td)
    td["advantage"] = td["advantage"].long()
    with pytest.raises(ValueError, match="advantage must be a floating-point tensor"):
        KLToClip(actor)(td)


@pytest.mark.parametrize("kind", ["gaussian", "categorical"])
def test_stored_bounds_are_checked_with_their_log_prob(kind):
    """With validate=True the loss refuses stored bounds out of order (low > 0 or
    high < 0) and a NaN stored log-prob beside them; validate=False reads them."""
    actor = gaussian_actor() if kind == "gaussian" else categorical_actor()
    td = KLToClip(actor, delta=0.05)(batch(actor))
    loss = TRGClipPPOLoss(actor, critic(), delta=0.05)
    swapped = td.clone()
    swapped["clip_log_low"], swapped["clip_log_high"] = td["clip_log_high"], td["clip_log_low"]
    with pytest.raises(ValueError, match="out of order"):
        loss(swapped)
    broken = td.clone()
    broken["action_log_prob"][5] = math.nan
    with pytest.raises(ValueError, match=r"log_prob \(the stored sample log-probability"):
        loss(broken)
    TRGClipPPOLoss(actor, critic(), delta=0.05, validate=False)(swapped)


def test_validate_works_on_the_meta_device():
    """validate=True skips the value checks on the meta device (shapes only) instead of
    failing on a tensor with no values."""
    z = torch.zeros(4, 3, device="meta")
    low, high = gaussian_log_bounds(z, 0.05)
    assert low.device.type == "meta" and low.shape == (4,)
    low, high = discrete_log_bounds(torch.zeros(4, device="meta"), 0.05)
    assert high.shape == (4,)


def test_anneal_factor_is_checked_where_it_is_applied():
    """NaN, negative and above-1 factors stop by name (settings and the public function)."""
    from torchrl_trgppo.bounds import anneal_log_bounds

    low, high = torch.full((3,), -0.3), torch.full((3,), 0.3)
    for bad in (math.nan, -1.0, 5.0, 0.0, True):
        with pytest.raises(ValueError, match="anneal_factor must"):
            anneal_log_bounds(low, high, bad)
        with pytest.raises(ValueError, match="anneal_factor must"):
            KLToClip(gaussian_actor(), anneal_factor=bad)
    a_low, a_high = anneal_log_bounds(low, high, 0.5)
    torch.testing.assert_close(a_high, torch.log1p(torch.expm1(high) * 0.5))
    torch.testing.assert_close(a_low, torch.log1p(torch.expm1(low) * 0.5))


@pytest.mark.parametrize("case", ["negative scale", "action outside the support"])
def test_a_gaussian_the_bounds_cannot_read_is_refused(case):
    """A scale <= 0 (the bounds of |scale|) and a TanhNormal action outside (-1, 1) (taken
    as saturated, u = e^27.8) stop under validate=True, in the loss and in KLToClip."""
    actor = gaussian_actor()
    td = batch(actor)
    if case == "negative scale":
        td["scale"] = -td["scale"]
    else:
        td["action"][0, 0] = 3.0
    for module in (KLToClip(actor), TRGClipPPOLoss(actor, critic())):
        with pytest.raises(ValueError, match=r"a scale <= 0, or an action outside a TanhNormal"):
            module(td.clone())
    # validate=False takes the action at the bound, as the docstring says
    out = KLToClip(actor, validate=False)(td.clone())
    assert torch.isfinite(out["clip_log_high"]).all()


def test_an_action_on_the_support_bound_is_taken():
    """Actions exactly at +-1 (a saturated TanhNormal sample) pass validate."""
    actor = gaussian_actor()
    td = batch(actor)
    td["action"][0] = 1.0
    td["action"][1] = -1.0
    out = KLToClip(actor)(td)
    assert torch.isfinite(out["clip_log_high"]).all() and torch.isfinite(out["clip_log_low"]).all()


def test_a_missing_advantage_is_a_key_error_naming_it():
    """Without an advantage or the value estimator's inputs the loss names both (ClipPPOLoss
    raises AttributeError on None there); KLToClip's categorical rule names the advantage."""
    actor = gaussian_actor()
    td = batch(actor).exclude("advantage")
    with pytest.raises(KeyError, match=r"needs the advantage at 'advantage'.*\('next', 'reward'\)"):
        TRGClipPPOLoss(actor, critic())(td)
    cat = categorical_actor()
    with pytest.raises(KeyError, match="advantage"):
        KLToClip(cat)(batch(cat).exclude("advantage"))


def test_a_log_prob_above_zero_is_named():
    """A positive log-probability (a probability above 1) was clamped to 0 by the
    per-batch delta rule, its sample dropped unseen; it now stops with its name, in the
    rule and through the bounds."""
    from torch import distributions as D

    from torchrl_trgppo import discrete_delta_from_epsilon
    from torchrl_trgppo.bounds import trgppo_log_bounds

    lp = torch.tensor([-0.5, 0.3, -1.0])
    adv = torch.tensor([1.0, 1.0, -1.0])
    with pytest.raises(ValueError, match=r"log_prob must be a log-probability \(<= 0\)"):
        discrete_delta_from_epsilon(lp, adv, 0.2)
    assert torch.isfinite(discrete_delta_from_epsilon(lp.clamp(max=0), adv, 0.2))
    dist = D.Categorical(logits=torch.zeros(3, 4))
    action = torch.tensor([0, 1, 2])
    with pytest.raises(ValueError, match=r"log_prob must be a log-probability \(<= 0\)"):
        trgppo_log_bounds(dist, action, lp, "auto", 0.2, advantage=adv)


def test_seed_dims_must_leave_a_dimension_of_samples():
    """seed_dims as large as the batch's dimensions is refused by name (each run would be
    one sample, or none), by the loss and KLToClip alike."""
    actor = gaussian_actor()
    td = batch(actor)
    for make in (lambda: TRGClipPPOLoss(actor, critic(), seed_dims=1),
                 lambda: KLToClip(actor, seed_dims=1)):  # fmt: skip
        with pytest.raises(ValueError, match=r"seed_dims=1.*batch has shape \(\d+,\)"):
            make()(td.clone())


def test_a_delta_tensor_may_broadcast_but_not_change_the_bounds_shape():
    """A delta per sample or one delta works; one that would broadcast the bounds into
    another shape ([B, 1] against [B]) or not broadcast at all is refused by name."""
    actor = gaussian_actor()
    td = batch(actor)
    n = td.batch_size[0]
    one = KLToClip(actor, delta=0.05)(td.clone())["clip_log_high"]
    per_sample = KLToClip(actor, delta=torch.full((n,), 0.05))(td.clone())["clip_log_high"]
    torch.testing.assert_close(per_sample, one)
    for shape in ((n, 1), (2,)):
        with pytest.raises(ValueError, match=r"delta tensor of shape .* does not broadcast"):
            KLToClip(actor, delta=torch.full(shape, 0.05))(td.clone())


def test_an_empty_batch_through_the_loss_is_refused_by_name():
    """ClipPPOLoss's own log-probability of an empty batch fails inside torch; the loss
    says what it got instead (KLToClip gives empty bounds: test_empty_batches_give_empty_bounds)."""
    actor = gaussian_actor()
    with pytest.raises(ValueError, match=r"empty batch \(batch size \(0,\)\)"):
        TRGClipPPOLoss(actor, critic())(batch(actor)[:0])


def test_a_one_hot_policy_refuses_index_actions():
    """A OneHotCategorical policy handed index actions is refused by name, not given the
    bounds of a log-probability the loss would then read against the wrong shape."""
    actor = categorical_actor()
    td = batch(actor)
    td["action"] = td["action"].argmax(-1)
    with pytest.raises(ValueError, match=r"OneHotCategorical policy's action must be one-hot"):
        KLToClip(actor)(td)


def test_an_annealed_tensor_epsilon_is_checked_where_it_is_used():
    """A tensor clip_epsilon set out of [0, 1) in place (a schedule gone wrong) is refused
    at the next batch with validate, by ClipPPOLoss's message."""
    actor = gaussian_actor()
    loss = TRGClipPPOLoss(actor, critic(), clip_epsilon=torch.tensor(0.2))
    td = batch(actor)
    loss(td.clone())
    loss.clip_epsilon.fill_(1.5)
    with pytest.raises(ValueError, match="clip_epsilon must be < 1"):
        loss(td.clone())


def test_composite_errors_name_the_head_and_the_cause():
    """A composite policy's bad head is named with what is wrong with it: an index action
    out of a categorical head's range, a NaN parameter of a Gaussian head."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_loss_overhead as b

    actor = b.make_composite_actor()
    td = b.make_batch(actor)[:16]
    kl_to_clip = KLToClip(actor)
    kl_to_clip.set_keys(action=b.HEADS, sample_log_prob=b.HEAD_LOG_PROBS)
    bad = td.clone()
    bad["tool", "action"][1] = 7
    with pytest.raises(ValueError, match=r"head \('tool', 'action'\) has actions outside \[0, 4\)"):
        kl_to_clip(bad)
    bad = td.clone()
    bad["params", "move", "loc"][3, 0] = math.nan
    with pytest.raises(ValueError, match=r"head \('move', 'action'\): its whitened action"):
        kl_to_clip(bad)
    kl_to_clip(td.clone())  # the clean batch passes
