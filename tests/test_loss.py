"""TRGClipPPOLoss and KLToClip: equivalence with ClipPPOLoss, clipping semantics, errors."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import (
    IndependentNormal,
    MaskedCategorical,
    OneHotCategorical,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)
from torchrl.objectives import ClipPPOLoss

from torchrl_trgppo import KLToClip, TRGClipPPOLoss
from torchrl_trgppo.kl2clip import gaussian_log_bounds

OBS, ACT, N_ACTIONS, B = 5, 3, 4, 64


def gaussian_actor(dist_class=TanhNormal, dist_kwargs=None, seed=0):
    torch.manual_seed(seed)
    net = TensorDictModule(
        nn.Sequential(
            nn.Linear(OBS, 32), nn.Tanh(), nn.Linear(32, 2 * ACT), NormalParamExtractor()
        ),
        ["observation"],
        ["loc", "scale"],
    )
    return ProbabilisticActor(
        net,
        ["loc", "scale"],
        distribution_class=dist_class,
        distribution_kwargs=dist_kwargs or {},
        return_log_prob=True,
    )


def categorical_actor(dist_class=OneHotCategorical, seed=0):
    torch.manual_seed(seed)
    net = TensorDictModule(
        nn.Sequential(nn.Linear(OBS, 32), nn.Tanh(), nn.Linear(32, N_ACTIONS)),
        ["observation"],
        ["logits"],
    )
    in_keys = ["logits"]
    if dist_class is MaskedCategorical:
        in_keys = {"logits": "logits", "mask": "action_mask"}
    return ProbabilisticActor(net, in_keys, distribution_class=dist_class, return_log_prob=True)


def critic(seed=1):
    torch.manual_seed(seed)
    return ValueOperator(
        nn.Sequential(nn.Linear(OBS, 32), nn.Tanh(), nn.Linear(32, 1)), ["observation"]
    )


def batch(actor, seed=2):
    torch.manual_seed(seed)
    td = TensorDict({"observation": torch.randn(B, OBS)}, [B])
    mask = torch.ones(B, N_ACTIONS, dtype=torch.bool)
    mask[::3, 0] = False  # some actions unavailable (read by MaskedCategorical only)
    td["action_mask"] = mask
    # sampled actions, as a collector takes them (the default would be the mode: z = 0)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        actor(td)
    td["advantage"] = torch.randn(B, 1)
    td["state_value"] = torch.randn(B, 1)
    td["value_target"] = torch.randn(B, 1)
    return td


def perturb(module, scale=0.3, seed=3):
    """Move the policy away from the one that collected the batch, so ratios != 1."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)


def grads(loss_module, td, keys=("loss_objective", "loss_critic", "loss_entropy")):
    loss_module.zero_grad()
    torch.manual_seed(0)  # TanhNormal's entropy is a Monte-Carlo estimate
    out = loss_module(td)
    sum(out[k] for k in keys if k in out.keys()).backward()
    return out, {n: p.grad.clone() for n, p in loss_module.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("kind", ["tanh_normal", "categorical"])
def test_vanishing_trust_region_equals_clip_ppo(kind):
    actor = gaussian_actor() if kind == "tanh_normal" else categorical_actor()
    td = batch(actor)
    perturb(actor)
    value = critic()
    ppo = ClipPPOLoss(actor, value, clip_epsilon=0.2)
    trg = TRGClipPPOLoss(actor, value, log_statistics=True, clip_epsilon=0.2, delta=1e-12)
    out_p, g_p = grads(ppo, td)
    out_t, g_t = grads(trg, td)
    assert 0 < out_p["clip_fraction"] < 1  # the test clips something
    for key in ("loss_objective", "loss_critic", "loss_entropy", "clip_fraction"):
        torch.testing.assert_close(out_t[key], out_p[key], rtol=1e-6, atol=1e-6)
    assert g_p.keys() == g_t.keys() and len(g_p) > 0
    for name in g_p:
        torch.testing.assert_close(g_t[name], g_p[name], rtol=1e-6, atol=1e-6)
    assert out_t["clip_wider_fraction"] == 0


@pytest.mark.parametrize(
    "kind,side", [("tanh_normal", "upper"), ("tanh_normal", "lower"), ("categorical", "upper")]
)
def test_never_clips_more_than_ppo(kind, side):
    actor = gaussian_actor() if kind == "tanh_normal" else categorical_actor()
    td = batch(actor)
    perturb(actor, scale=0.05)
    ppo = ClipPPOLoss(actor, critic(), clip_epsilon=0.2)
    trg = TRGClipPPOLoss(
        actor, critic(), log_statistics=True, clip_epsilon=0.2, delta="auto", delta_side=side
    )
    clip_ppo = ppo(td)["clip_fraction"]
    assert 0.1 < clip_ppo < 0.9
    out = trg(td)
    assert out["clip_fraction"] <= clip_ppo
    if side == "lower" or kind == "categorical":  # the larger delta: strictly fewer here
        assert out["clip_fraction"] < clip_ppo
    assert out["clip_upper_mean"] >= 1.2 - 1e-6 and out["clip_lower_mean"] <= 0.8 + 1e-6
    assert out["clip_upper_max"] >= out["clip_upper_mean"]
    assert out["clip_lower_min"] <= out["clip_lower_mean"]
    assert 0 < out["clip_wider_fraction"] <= 1
    assert out["kl_max"] >= out["kl_mean"] > 0


def test_outside_own_range_gets_zero_gradient():
    """Per-sample gradient: zero exactly where the ratio left its range on the favoured side."""
    actor = gaussian_actor()
    td = batch(actor)
    perturb(actor, scale=0.1)
    trg = TRGClipPPOLoss(actor, critic(), delta=0.05, reduction="none", entropy_bonus=False)
    KLToClip(actor, delta=0.05)(td)
    with torch.no_grad():
        log_ratio = actor.get_dist(td.clone()).log_prob(td["action"]) - td["action_log_prob"]
    adv = td["advantage"].squeeze(-1)
    low, high = td["clip_log_low"], td["clip_log_high"]
    clipped = ((log_ratio > high) & (adv > 0)) | ((log_ratio < low) & (adv < 0))
    free = (log_ratio < high) & (log_ratio > low)
    assert clipped.any() and free.any()
    params = [p for p in trg.actor_network_params.values(True, True)]
    for i in range(B):
        out = trg(td[i : i + 1])
        g = torch.autograd.grad(out["loss_objective"].sum(), params, allow_unused=True)
        norm = sum(x.abs().sum() for x in g if x is not None)
        if clipped[i]:
            assert norm == 0
        elif free[i]:
            assert norm > 0


def test_tanh_normal_bounds_equal_the_presquash_gaussian():
    low, high = torch.tensor([-2.0, 0.0, -1.0]), torch.tensor([1.0, 3.0, 1.0])
    actor = gaussian_actor(TanhNormal, {"low": low, "high": high})
    td = batch(actor)
    KLToClip(actor, delta=0.03)(td)
    dist = actor.build_dist_from_params(td)
    base = dist.base_dist.base_dist
    y = (td["action"].double() - (high + low) / 2) / ((high - low) / 2)
    x = torch.atanh(y.clamp(-1 + 1e-7, 1 - 1e-7))
    z = (x - base.loc.double()) / base.scale.double()
    from torchrl_trgppo.kl2clip import truncate_log_bounds

    ref = truncate_log_bounds(*gaussian_log_bounds(z, 0.03), 0.2)
    torch.testing.assert_close(td["clip_log_low"], ref[0].float(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(td["clip_log_high"], ref[1].float(), rtol=1e-4, atol=1e-5)
    # and equal to the bounds an untransformed IndependentNormal actor gets for x
    normal_actor = gaussian_actor(IndependentNormal)
    td_n = td.select("observation", "loc", "scale").clone()
    td_n["action"] = x.float()
    td_n["action_log_prob"] = normal_actor.build_dist_from_params(td_n).log_prob(td_n["action"])
    KLToClip(normal_actor, delta=0.03)(td_n)
    torch.testing.assert_close(td_n["clip_log_high"], td["clip_log_high"], rtol=1e-4, atol=1e-5)
    # the public helper un-squashes the same way, for TanhNormal and for a plain Gaussian
    from torchrl_trgppo.bounds import whiten_action

    z_helper = whiten_action(dist, td["action"])
    assert z_helper.dtype == td["action"].dtype
    torch.testing.assert_close(z_helper, z.float(), rtol=1e-4, atol=1e-4)
    z_normal = whiten_action(normal_actor.build_dist_from_params(td_n), td_n["action"])
    torch.testing.assert_close(
        z_normal, ((x.float() - td["loc"]) / td["scale"]), rtol=1e-5, atol=1e-5
    )


def test_tanh_normal_at_the_action_limit_is_finite():
    actor = gaussian_actor()
    td = batch(actor)
    td["action"][:4] = 1.0
    td["action"][4:8] = -1.0
    KLToClip(actor, delta=0.03)(td)
    assert torch.isfinite(td["clip_log_low"]).all() and torch.isfinite(td["clip_log_high"]).all()


@pytest.mark.parametrize("kind", ["tanh_normal", "categorical", "masked"])
@pytest.mark.parametrize("delta", [0.02, "auto"])
def test_klto_clip_equals_in_loss_bounds(kind, delta):
    if kind == "tanh_normal":
        actor = gaussian_actor()
    elif kind == "categorical":
        actor = categorical_actor()
    else:
        actor = categorical_actor(MaskedCategorical)
    td = batch(actor)
    trg = TRGClipPPOLoss(actor, critic(), log_statistics=True, delta=delta)
    computed = trg(td.clone())
    KLToClip(actor, delta=delta)(td)
    from_keys = trg(td)
    for key in ("loss_objective", "clip_upper_mean", "clip_lower_min", "clip_fraction"):
        torch.testing.assert_close(from_keys[key], computed[key])
    bare = td.exclude("clip_log_low", "clip_log_high")
    from torchrl_trgppo.bounds import stored_gaussian_params, trgppo_log_bounds

    # both of the bounds layer's paths: the stored loc/scale (the source's, eager) and
    # the rebuilt distribution
    params = stored_gaussian_params(trg.actor_network, bare)
    assert (params is not None) == (kind == "tanh_normal")
    rebuilt = trgppo_log_bounds(
        trg_old(trg, bare), bare["action"], bare["action_log_prob"], delta, 0.2,
        advantage=bare["advantage"],
    )  # fmt: skip
    for log_low, log_high in (own_bounds(trg, bare), rebuilt):
        torch.testing.assert_close(log_low, td["clip_log_low"])
        torch.testing.assert_close(log_high, td["clip_log_high"])


def trg_old(loss, td):
    from torchrl_trgppo.bounds import old_distribution

    return old_distribution(loss.actor_network, td)


def own_bounds(loss, td):
    """The bounds the loss computes itself for ``td`` (its bounds layer's one call)."""
    bounds = loss.bounds_source(
        td, loss.tensor_keys, loss.truncation_epsilon, advantage=td.get("advantage", None)
    )
    return bounds.log_low, bounds.log_high


def test_categorical_bounds_only_need_log_prob():
    actor = categorical_actor()
    td = batch(actor)
    KLToClip(actor, delta=0.02)(td)
    from torchrl_trgppo.kl2clip import discrete_log_bounds, truncate_log_bounds

    ref = truncate_log_bounds(*discrete_log_bounds(td["action_log_prob"], 0.02), 0.2)
    torch.testing.assert_close(td["clip_log_high"], ref[1])


def test_clip_ppo_features_keep_working():
    actor = gaussian_actor()
    td = batch(actor)
    perturb(actor, 0.2)
    for kwargs in (
        {"clip_value": True},
        {"reduction": "sum"},
        {"reduction": "none"},
        {"normalize_advantage": True},
        {"functional": False},
        {"entropy_bonus": False},
        {"critic_coeff": 0.5, "loss_critic_type": "l2"},
    ):
        ppo = ClipPPOLoss(actor, critic(), **kwargs)
        trg = TRGClipPPOLoss(actor, critic(), delta=1e-12, **kwargs)
        torch.manual_seed(0)
        out_p = ppo(td.clone())
        torch.manual_seed(0)
        out_t = trg(td.clone())
        for key in out_p.keys():
            torch.testing.assert_close(
                out_t[key], out_p[key], msg=lambda m, k=key, kw=kwargs: f"{kw} {k}: {m}"
            )
    # advantage computed by the loss's own value estimator when missing
    td_raw = td.exclude("advantage", "value_target", "state_value")
    td_raw["next"] = TensorDict(
        {
            "observation": torch.randn(B, OBS),
            "reward": torch.randn(B, 1),
            "done": torch.zeros(B, 1, dtype=torch.bool),
            "terminated": torch.zeros(B, 1, dtype=torch.bool),
        },
        [B],
    )
    for loss_cls, kw in ((ClipPPOLoss, {}), (TRGClipPPOLoss, {"delta": 1e-12})):
        loss = loss_cls(actor, critic(), **kw)
        loss.make_value_estimator(gamma=0.9, lmbda=0.95)
        out = loss(td_raw.clone())
        assert torch.isfinite(out["loss_objective"])
    # set_keys for renamed entries, bounds included
    trg = TRGClipPPOLoss(actor, critic(), log_statistics=True, delta=0.05)
    trg.set_keys(advantage="adv", log_low="lo", log_high="hi")
    td2 = td.rename_key_("advantage", "adv")
    KLToClip(actor, delta=0.05).set_keys(log_low="lo", log_high="hi")(td2)
    assert torch.isfinite(trg(td2)["loss_objective"])
    assert "clip_upper_mean" in trg.out_keys and "kl_max" in trg.out_keys


def test_statistics_are_opt_in_and_change_nothing_else():
    """By default the loss adds no statistics (they cost about a tenth of a minibatch);
    with log_statistics=True it adds them and every other output is the same."""
    actor = gaussian_actor()
    td = batch(actor)
    plain = TRGClipPPOLoss(actor, critic(), delta=0.05)
    stats = TRGClipPPOLoss(actor, critic(), delta=0.05, log_statistics=True)
    torch.manual_seed(0)  # TanhNormal's entropy is a sampled estimate
    out_plain = plain(td.clone())
    torch.manual_seed(0)
    out_stats = stats(td.clone())
    added = {"clip_upper_mean", "clip_upper_max", "clip_lower_mean", "clip_lower_min",
             "clip_wider_fraction", "kl_mean", "kl_max"}  # fmt: skip
    assert not added & set(plain.out_keys) and not added & set(out_plain.keys())
    assert added <= set(stats.out_keys) and added <= set(out_stats.keys())
    for key in out_plain.keys():
        torch.testing.assert_close(out_plain[key], out_stats[key], rtol=0, atol=0)


def test_kl_statistics_are_exact():
    actor = categorical_actor()
    td = batch(actor)
    perturb(actor, 0.2)
    out = TRGClipPPOLoss(actor, critic(), log_statistics=True, delta=0.02)(td)
    old = torch.distributions.Categorical(logits=td["logits"])
    with torch.no_grad():
        new = torch.distributions.Categorical(logits=actor(td.clone())["logits"])
    kl = torch.distributions.kl_divergence(old, new)
    torch.testing.assert_close(out["kl_max"], kl.max())
    torch.testing.assert_close(out["kl_mean"], kl.mean())


def test_errors_name_what_is_missing():
    actor = gaussian_actor()
    td = batch(actor)
    trg = TRGClipPPOLoss(actor, critic(), log_statistics=True, delta=0.05)
    with pytest.raises(KeyError, match="scale"):
        trg(td.exclude("scale"))
    with pytest.raises(KeyError, match="clip_log_high"):
        trg(td.clone().set("clip_log_low", torch.zeros(B)))
    bad2 = td.clone().update(
        {"clip_log_low": torch.zeros(B, 2), "clip_log_high": torch.zeros(B, 2)}
    )
    with pytest.raises(ValueError, match="shape"):
        trg(bad2)
    with pytest.raises(KeyError, match="action"):
        KLToClip(actor, delta=0.05)(td.exclude("action"))
    with pytest.raises(ValueError, match="delta"):
        TRGClipPPOLoss(actor, critic(), delta=-1.0)
    with pytest.raises(ValueError, match="delta"):
        KLToClip(actor, delta="adaptive")
    with pytest.raises(ValueError, match="method"):
        TRGClipPPOLoss(actor, critic(), delta=0.1, method="fast")
    with pytest.raises(ValueError, match="clip_epsilon"):
        TRGClipPPOLoss(actor, critic(), clip_epsilon=1.5)
    with pytest.raises(TypeError, match="actor_network"):
        KLToClip(nn.Linear(2, 2))
    nan_td = td.clone()
    nan_td["loc"][0, 0] = math.nan
    with pytest.raises(ValueError, match="loc or scale"):
        KLToClip(actor, delta=0.05)(nan_td)
    with pytest.raises(ValueError, match="loc or scale"):
        TRGClipPPOLoss(actor, critic(), delta=0.05)(nan_td)
    with pytest.raises(KeyError, match="advantage"):
        cat = categorical_actor()
        KLToClip(cat, delta="auto")(batch(cat).exclude("advantage"))


def test_unsupported_distribution_is_named():
    torch.manual_seed(0)
    net = TensorDictModule(nn.Linear(OBS, 2 * ACT), ["observation"], ["param"])

    class Split(nn.Module):
        def forward(self, x):
            a, b = x.chunk(2, -1)
            return a.exp() + 0.5, b.exp() + 0.5

    net = TensorDictModule(
        nn.Sequential(nn.Linear(OBS, 2 * ACT), Split()),
        ["observation"],
        ["concentration1", "concentration0"],
    )
    actor = ProbabilisticActor(
        net,
        ["concentration1", "concentration0"],
        distribution_class=torch.distributions.Kumaraswamy,
        return_log_prob=True,
    )
    td = TensorDict({"observation": torch.randn(B, OBS)}, [B])
    with torch.no_grad():
        actor(td)
    # not an exponential family: refused by name, with the docs section on adding one
    with pytest.raises(NotImplementedError, match=r"Kumaraswamy.*Adding a family"):
        KLToClip(actor, delta=0.05)(td)


def test_reference_method_does_not_truncate():
    """method='reference' (algo=trgppo_paper): the released code's bounds, untruncated."""
    actor = gaussian_actor(IndependentNormal)
    td = batch(actor)
    perturb(actor, scale=0.05)
    trg = TRGClipPPOLoss(actor, critic(), log_statistics=True, clip_epsilon=0.2, method="reference")
    assert trg.truncate is False
    out = trg(td)
    assert out["clip_lower_min"] < 0.8  # far from the mode wider than PPO's ...
    assert out["clip_upper_mean"] >= 1.2 - 1e-6  # u(0) = 1 + eps under the code's delta
    # the module gives the same bounds and keeps them untruncated too
    kl = KLToClip(actor, clip_epsilon=0.2, method="reference")
    assert kl.truncate is False
    kl(td)
    # ... near it about 0.84, narrower than PPO's 0.8, and kept as it is
    assert bool((td["clip_log_low"] > math.log(0.8)).any())
    torch.testing.assert_close(
        trg(td)["clip_lower_mean"], out["clip_lower_mean"]
    )  # the loss reads the module's bounds unchanged
    # opting back in to the truncation
    out_t = TRGClipPPOLoss(actor, critic(), log_statistics=True, method="reference", truncate=True)(
        td.exclude("clip_log_low", "clip_log_high")
    )
    assert out_t["clip_lower_mean"] <= 0.8 + 1e-6
    with pytest.raises(ValueError, match="delta_side"):
        KLToClip(actor, delta_side="middle")
    with pytest.raises(ValueError, match="method"):
        TRGClipPPOLoss(actor, critic(), method="tabular")


def test_anneal_factor_shrinks_the_range_in_ratio_space():
    actor = categorical_actor()
    td = batch(actor)
    full = KLToClip(actor, delta=0.001, truncate=False)(td.clone())
    half = KLToClip(actor, delta=0.001, truncate=False, anneal_factor=0.5)(td.clone())
    torch.testing.assert_close(
        half["clip_log_high"].exp() - 1, 0.5 * (full["clip_log_high"].exp() - 1)
    )
    torch.testing.assert_close(
        1 - half["clip_log_low"].exp(), 0.5 * (1 - full["clip_log_low"].exp())
    )


# ------------------------------------------------ drop-in parity with TorchRL's PPO scripts


def torchrl_script_actor(kind: str):
    """The actor as sota-implementations/ppo builds it (ppo_mujoco.py / ppo_atari.py)."""
    torch.manual_seed(0)
    if kind == "mujoco":
        net = nn.Sequential(
            nn.Linear(OBS, 64), nn.Tanh(), nn.Linear(64, ACT),
            AddStateIndependentNormalScale(ACT, scale_lb=1e-8),
        )  # fmt: skip
        return ProbabilisticActor(
            TensorDictModule(net, ["observation"], ["loc", "scale"]),
            ["loc", "scale"],
            distribution_class=TanhNormal,
            distribution_kwargs={
                "low": -torch.ones(ACT),
                "high": torch.ones(ACT),
                "tanh_loc": False,
            },
            return_log_prob=True,
        )
    net = nn.Sequential(nn.Linear(OBS, 64), nn.ReLU(), nn.Linear(64, N_ACTIONS))
    return ProbabilisticActor(
        TensorDictModule(net, ["observation"], ["logits"]),
        ["logits"],
        distribution_class=OneHotCategorical,
        return_log_prob=True,
    )


def collected(actor):
    """A batch laid out as TorchRL's collectors write it, next step included."""
    td = batch(actor)
    td["next"] = TensorDict(
        {
            "observation": torch.randn(B, OBS),
            "reward": torch.randn(B, 1),
            "done": torch.zeros(B, 1, dtype=torch.bool),
            "terminated": torch.zeros(B, 1, dtype=torch.bool),
        },
        [B],
    )
    return td


@pytest.mark.parametrize("kind", ["mujoco", "atari"])
def test_annealed_clip_epsilon_reaching_zero(kind):
    """TorchRL's scripts anneal loss.clip_epsilon in place; at 0 the range is PPO's, [1, 1]."""
    actor = torchrl_script_actor(kind)
    td = collected(actor)
    loss = TRGClipPPOLoss(actor, critic(), log_statistics=True, clip_epsilon=0.2, delta="auto")
    ppo = ClipPPOLoss(actor, critic(), clip_epsilon=0.2)
    kl_to_clip = KLToClip(actor, clip_epsilon=loss.clip_epsilon)  # shares the schedule
    for alpha in (1.0, 0.5, 1e-4, 0.0):
        loss.clip_epsilon.copy_(torch.tensor(0.2 * alpha))
        ppo.clip_epsilon.copy_(torch.tensor(0.2 * alpha))
        out = loss(td.clone())
        assert torch.isfinite(out["loss_objective"])
        assert out["clip_upper_mean"] >= 1 + 0.2 * alpha - 1e-6
        bounded = kl_to_clip(td.clone())
        assert torch.isfinite(bounded["clip_log_high"]).all()
    # at eps = 0 both ranges are exactly [1, 1], so the losses agree
    assert out["clip_upper_max"] == 1 and out["clip_lower_min"] == 1
    assert (bounded["clip_log_high"] == 0).all() and (bounded["clip_log_low"] == 0).all()
    perturb(actor, 0.05)
    torch.testing.assert_close(
        loss(td.clone())["loss_objective"], ppo(td.clone())["loss_objective"]
    )


def test_legacy_actor_critic_keywords():
    actor, value = torchrl_script_actor("mujoco"), critic()
    loss = TRGClipPPOLoss(actor=actor, critic=value, clip_epsilon=0.2)
    assert loss.actor_network is not None and loss.critic_network is not None
    assert torch.isfinite(loss(collected(actor))["loss_objective"])
    with pytest.raises(TypeError, match="actor_network"):
        TRGClipPPOLoss(critic=value)


@pytest.mark.parametrize("kind", ["mujoco", "atari"])
def test_in_keys_select_round_trip(kind):
    """loss(td.select(*loss.in_keys, ...)) works where ClipPPOLoss's does."""
    actor = torchrl_script_actor(kind)
    td = collected(actor)
    loss = TRGClipPPOLoss(actor, critic(), clip_epsilon=0.2)
    params = ["loc", "scale"] if kind == "mujoco" else ["logits"]
    assert set(params) <= set(loss.in_keys)
    assert set(ClipPPOLoss(actor, critic()).in_keys) <= set(loss.in_keys)
    out = loss(td.select(*loss.in_keys, "advantage", "value_target"))
    assert torch.isfinite(out["loss_objective"])
    # without the advantage the loss runs its value estimator, as ClipPPOLoss does
    out = loss(td.select(*loss.in_keys))
    assert torch.isfinite(out["loss_objective"])


@pytest.mark.compile
# the categorical head's compilation (about half a minute from a cold cache) with the slow
# tests, so README's test command stays well under eight minutes on two cores
@pytest.mark.parametrize("kind", ["mujoco", pytest.param("atari", marks=pytest.mark.slow)])
def test_compiles_with_fullgraph(kind):
    actor = torchrl_script_actor(kind)
    td = collected(actor)
    perturb(actor, 0.05)
    # TorchRL 0.15's own ClipPPOLoss breaks the graph in the entropy of a OneHotCategorical
    # (sample_and_log_prob on _one_hot_wrapper): compare without the entropy term there
    kw = {"clip_epsilon": 0.2, "validate": False, "entropy_bonus": kind == "mujoco"}
    eager = TRGClipPPOLoss(actor, critic(), log_statistics=True, **kw)
    compiled = torch.compile(
        TRGClipPPOLoss(actor, critic(), log_statistics=True, **kw), fullgraph=True
    )
    keys = ("loss_objective", "loss_critic", "clip_upper_mean", "kl_max")
    a, b = eager(td.clone()), compiled(td.clone())
    for key in keys:
        torch.testing.assert_close(b[key], a[key], rtol=1e-5, atol=1e-6)
    if kind == "mujoco":
        # the defaults (validate=True) do not compile: the error says why and what to set
        checked = torch.compile(TRGClipPPOLoss(actor, critic()), fullgraph=True)
        with pytest.raises(Exception, match=r"validate=True\) checks every batch"):
            checked(td.clone())


@pytest.mark.parametrize(
    "dist_class,kwargs,fast",
    [
        (TanhNormal, {}, True),
        (TanhNormal, {"tanh_loc": True}, False),
        (IndependentNormal, {}, True),
    ],
)
def test_statistics_read_the_old_parameters_without_rebuilding(dist_class, kwargs, fast):
    """The fast path for the statistics' KL gives what rebuilding the distribution gives."""
    from torchrl_trgppo.bounds import (
        gaussian_parts,
        old_distribution,
        policy_kl,
        stored_gaussian_params,
    )

    actor = gaussian_actor(dist_class, kwargs)
    td = batch(actor)
    params = stored_gaussian_params(actor, td)
    assert (params is not None) == fast
    loc, scale, _ = gaussian_parts(old_distribution(actor, td))
    if fast:
        torch.testing.assert_close(params[0], loc)
        torch.testing.assert_close(params[1], scale)
    KLToClip(actor)(td)
    perturb(actor, 0.05)
    out = TRGClipPPOLoss(actor, critic(), log_statistics=True)(td)
    new = actor.get_dist(td.clone(False))
    kl = policy_kl(old_distribution(actor, td), new)
    torch.testing.assert_close(out["kl_max"], kl.max())
    torch.testing.assert_close(out["kl_mean"], kl.mean())
    # 1 / exp(max(-log_low)) against exp(min(log_low)): two roundings of one number, so
    # equal only within float32's rounding (a relative 1.2e-7 each; one ulp apart on an
    # AVX2 CPU, equal on an AVX-512 one)
    torch.testing.assert_close(
        out["clip_lower_min"], td["clip_log_low"].exp().min(), rtol=3e-7, atol=0
    )


def test_broken_batches_raise_by_name():
    """NaN bounds, NaN log-probs and bad tensor deltas stop with a named error."""
    actor = gaussian_actor(IndependentNormal)
    td = batch(actor)
    KLToClip(actor)(td)
    bad = td.clone()
    bad["clip_log_high"][3] = math.nan
    with pytest.raises(ValueError, match=r"clip_log_low.*NaN"):
        TRGClipPPOLoss(actor, critic())(bad)
    nan_lp = td.exclude("clip_log_low", "clip_log_high")
    nan_lp["action_log_prob"][0] = math.nan
    with pytest.raises(ValueError, match="log_prob"):
        KLToClip(actor)(nan_lp)
    for delta in (torch.tensor(-1.0), torch.tensor([0.1, math.nan]), True):
        with pytest.raises(ValueError, match="delta"):
            KLToClip(actor, delta=delta)
        with pytest.raises(ValueError, match="delta"):
            TRGClipPPOLoss(actor, critic(), delta=delta)


def test_policy_kl_is_kl_old_new_summed_over_action_dims():
    """Against torch's own KL of the independent Gaussians: direction and the sum over dims."""
    from torch import distributions as D

    from torchrl_trgppo import policy_kl

    torch.manual_seed(0)
    loc0, loc1 = torch.randn(5, ACT), torch.randn(5, ACT)
    s0, s1 = torch.rand(5, ACT) + 0.3, torch.rand(5, ACT) + 0.3
    old, new = IndependentNormal(loc0, s0), IndependentNormal(loc1, s1)
    want = D.kl_divergence(
        D.Independent(D.Normal(loc0, s0), 1), D.Independent(D.Normal(loc1, s1), 1)
    )
    torch.testing.assert_close(policy_kl(old, new), want)
    reverse = D.kl_divergence(
        D.Independent(D.Normal(loc1, s1), 1), D.Independent(D.Normal(loc0, s0), 1)
    )
    assert not torch.allclose(want, reverse)


def test_kl_to_clip_truncates_to_ppo_unless_told_not_to():
    actor = gaussian_actor()
    td = batch(actor)
    eps = 0.2
    cut = KLToClip(actor, delta=1e-4, clip_epsilon=eps)(td.clone())
    raw = KLToClip(actor, delta=1e-4, clip_epsilon=eps, truncate=False)(td.clone())
    assert (cut["clip_log_high"] >= math.log1p(eps) - 1e-7).all()
    assert (cut["clip_log_low"] <= math.log1p(-eps) + 1e-7).all()
    assert (raw["clip_log_high"] < math.log1p(eps)).any()  # a tiny delta: narrower than PPO


def test_the_loss_statistics_are_the_max_and_mean_they_are_named():
    actor, value = gaussian_actor(), critic()
    td = KLToClip(actor, delta=0.05)(batch(actor))
    out = TRGClipPPOLoss(actor, value, log_statistics=True, delta=0.05)(td)
    high, low = td["clip_log_high"].exp(), td["clip_log_low"].exp()
    torch.testing.assert_close(out["clip_upper_max"], high.max())
    torch.testing.assert_close(out["clip_upper_mean"], high.mean())
    torch.testing.assert_close(out["clip_lower_min"], low.min())
    assert out["clip_upper_max"] > out["clip_upper_mean"]


def test_the_private_torchrl_hooks_the_loss_overrides_still_exist():
    """TRGClipPPOLoss overrides ClipPPOLoss's private _clip_bounds and _log_weight and reads
    _cached_critic_network_params_detached; a TorchRL release that renames one would
    silently bypass TRGPPO's bounds. pyproject pins the torchrl series this was checked on."""
    import inspect

    from torchrl.objectives import PPOLoss

    assert isinstance(inspect.getattr_static(ClipPPOLoss, "_clip_bounds"), property)
    assert "self._clip_bounds" in inspect.getsource(ClipPPOLoss.forward)
    assert "self._log_weight(" in inspect.getsource(ClipPPOLoss.forward)
    assert callable(PPOLoss._log_weight)
    assert "_cached_critic_network_params_detached" in dir(PPOLoss)


@pytest.mark.parametrize("dist_class", [TanhNormal, IndependentNormal])
def test_bounds_of_a_batch_with_several_dimensions_are_per_sample(dist_class):
    """[envs, time] batches (a collector's) get the bounds of their flattened samples,
    from KLToClip and from the loss's own path, each in the shape of the log-prob."""
    actor = gaussian_actor(dist_class)
    flat = KLToClip(actor, delta="auto")(batch(actor))
    shaped = batch(actor).reshape(4, B // 4)
    KLToClip(actor, delta="auto")(shaped)
    loss = TRGClipPPOLoss(actor, critic(), delta="auto", clip_epsilon=0.2)
    assert torch.isfinite(loss(shaped.clone())["loss_objective"])  # resolves the keys too
    bare = shaped.exclude("clip_log_low", "clip_log_high")
    own = own_bounds(loss, bare)
    for key, from_loss in zip(("clip_log_low", "clip_log_high"), own):
        assert shaped[key].shape == shaped["action_log_prob"].shape == (4, B // 4)
        torch.testing.assert_close(shaped[key].reshape(-1), flat[key])
        torch.testing.assert_close(from_loss, shaped[key])
    # the statistics are over the whole batch: one number each, those of the flat batch
    loss = TRGClipPPOLoss(actor, critic(), delta="auto", log_statistics=True)
    of_shaped, of_flat = loss(shaped.clone()), loss(shaped.clone().reshape(-1))
    for key in ("clip_upper_mean", "clip_upper_max", "clip_lower_mean", "clip_lower_min",
                "clip_wider_fraction", "kl_mean", "kl_max"):  # fmt: skip
        assert of_shaped[key].shape == (), key
        torch.testing.assert_close(of_shaped[key], of_flat[key])


LIMITS = {"low": -2 * torch.ones(ACT), "high": 3 * torch.ones(ACT)}


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"method": "isotropic"},
        {"method": "reference"},
        {"delta_side": "lower"},
        {"truncate": False},
        {"anneal_factor": 0.5},
        {"clip_epsilon": 0.1},
    ],
    ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "defaults",
)
@pytest.mark.parametrize("kind", ["fast", "rebuilt", "categorical"])
def test_loss_bounds_equal_klto_clip_under_every_option(kind, options):
    """Every TRGPPO setting reaches the bounds the loss computes itself, on both of its
    Gaussian paths (the stored loc/scale, here of a TanhNormal on [-2, 3], and the
    rebuilt distribution of tanh_loc=True) and the discrete one: they equal the bounds
    KLToClip computes with the same settings, and the settings change them."""
    if kind == "fast":
        actor = gaussian_actor(TanhNormal, dict(LIMITS))
    elif kind == "rebuilt":
        actor = gaussian_actor(TanhNormal, {"tanh_loc": True})
    else:
        actor = categorical_actor()
    if kind == "categorical" and ({"method", "delta_side"} & set(options)):
        pytest.skip("the Gaussian methods and delta_side have no discrete counterpart")
    td = batch(actor)
    auto = kind == "categorical" or {"delta_side", "clip_epsilon"} & set(options)
    delta = "auto" if auto else 0.02
    if "truncate" in options:  # a trust region narrow enough that truncation acts
        delta = 0.002
    loss = TRGClipPPOLoss(actor, critic(), delta=delta, **options)
    expected = KLToClip(actor, delta=delta, **options)(td.clone())
    default = KLToClip(actor, delta=delta)(td.clone())
    bare = td.exclude("clip_log_low", "clip_log_high")
    from torchrl_trgppo.bounds import stored_gaussian_params

    params = stored_gaussian_params(loss.actor_network, bare)
    assert (params is not None) == (kind == "fast")
    # one bounds layer for both: its one call gives what KLToClip writes
    for key, from_loss in zip(("clip_log_low", "clip_log_high"), own_bounds(loss, bare)):
        torch.testing.assert_close(from_loss, expected[key])
    if options:  # the setting matters here, so a loss that dropped it would differ
        keys = ("clip_log_low", "clip_log_high")
        assert not all(torch.equal(expected[k], default[k]) for k in keys)


def test_loss_arguments_reach_clip_ppo_loss():
    """clip_epsilon and TorchRL's legacy actor=/critic= keywords reach ClipPPOLoss; outside
    forward _clip_bounds is PPO's range; bad settings and a missing actor stop, by name,
    at construction."""
    actor, value = gaussian_actor(), critic()
    loss = TRGClipPPOLoss(actor, value, clip_epsilon=0.1)
    assert float(loss.clip_epsilon) == pytest.approx(0.1)
    low, high = loss._clip_bounds
    assert float(low) == pytest.approx(math.log(0.9)) and float(high) == pytest.approx(
        math.log(1.1)
    )
    td = batch(actor)
    aliased = TRGClipPPOLoss(actor=actor, critic=value, clip_epsilon=0.1)
    torch.testing.assert_close(aliased(td.clone())["loss_critic"], loss(td.clone())["loss_critic"])
    with pytest.raises(TypeError, match=r"^TRGClipPPOLoss needs actor_network \(or its alias"):
        TRGClipPPOLoss(critic_network=value)
    with pytest.raises(KeyError, match="TRGClipPPOLoss needs action at 'action'"):
        TRGClipPPOLoss(actor, value, delta=0.02)(td.exclude("action"))
    with pytest.raises(ValueError, match="delta_side"):
        TRGClipPPOLoss(actor, value, delta_side="middle")
    for bad in (-1, True, 1.5):
        with pytest.raises(ValueError, match=r"^seed_dims must be a non-negative integer"):
            TRGClipPPOLoss(actor, value, seed_dims=bad)
    with pytest.raises(ValueError, match=r"^truncate must be True, False or None, got 'yes'"):
        TRGClipPPOLoss(actor, value, truncate="yes")


@pytest.mark.parametrize("kind", ["fast", "rebuilt", "categorical"])
def test_validate_false_skips_the_checks(kind):
    """validate=True stops on a NaN in the batch on each of the loss's paths;
    validate=False (the compiled / accelerator setting) does not look."""
    if kind == "categorical":
        actor, key = categorical_actor(), "logits"
    else:
        actor = gaussian_actor(TanhNormal, {"tanh_loc": kind == "rebuilt"})
        key = "loc"
    td = batch(actor)
    td[key][0] = float("nan")
    if kind == "categorical":
        td["action_log_prob"][0] = float("nan")
    with pytest.raises(ValueError):
        TRGClipPPOLoss(actor, critic(), delta=0.02)(td.clone())
    TRGClipPPOLoss(actor, critic(), delta=0.02, validate=False)(td.clone())


def test_stored_bounds_of_the_wrong_shape_stop():
    """Bounds whose shape is not the log-prob's stop with the keys named, even when only
    one of the two is off."""
    actor = gaussian_actor()
    td = KLToClip(actor)(batch(actor))
    loss = TRGClipPPOLoss(actor, critic())
    for key in ("clip_log_low", "clip_log_high"):
        bad = td.clone()
        bad.batch_size = []
        bad[key] = bad[key][:-1]
        with pytest.raises(ValueError, match="shapes"):
            loss(bad)


@pytest.mark.parametrize("seed_dims", [0, 1])
@pytest.mark.parametrize("as_tensor,eps", [(False, 0.1), (True, 0.25)])
def test_statistics_count_a_range_wider_on_either_side(as_tensor, eps, seed_dims):
    """clip_wider_fraction counts samples wider than PPO's range on either side, and
    not those at exactly PPO's range as the truncation rounds it in the bounds' dtype
    (float64 here, where float32 would round eps = 0.1's lower side and 0.25's upper side
    the other way); the means and extremes are over the last dimension, in the bounds'
    dtype, over the whole batch or, with seed_dims=1, per run (row). clip_epsilon as a
    number (eager) and as ClipPPOLoss's float32 buffer (compiled / accelerator) agree."""
    from torchrl_trgppo.bounds import bound_statistics

    sides = torch.log1p(torch.tensor([-eps, eps], dtype=torch.float64)).tolist()
    lower, upper = sides
    # per row: wider above only, wider below only, exactly PPO's, wider on both sides
    log_high = torch.tensor([[upper + 0.1, upper, upper, upper + 0.3]] * 2, dtype=torch.float64)
    log_low = torch.tensor([[lower, lower - 0.2, lower, lower - 0.1]] * 2, dtype=torch.float64)
    log_high[1, 0] = upper  # the second row has one wider sample fewer
    kl = torch.rand(2, 4)
    clip = torch.tensor(eps) if as_tensor else eps
    out = bound_statistics(log_low, log_high, kl, clip, seed_dims)
    if seed_dims:
        wider = torch.tensor([3 / 4, 2 / 4], dtype=torch.float64)
    else:
        wider = torch.tensor(5 / 8, dtype=torch.float64)
        log_low, log_high, kl = log_low.reshape(-1), log_high.reshape(-1), kl.reshape(-1)
    torch.testing.assert_close(out["clip_wider_fraction"], wider)
    torch.testing.assert_close(out["clip_upper_mean"], log_high.exp().mean(-1))
    torch.testing.assert_close(out["clip_lower_mean"], log_low.exp().mean(-1))
    torch.testing.assert_close(out["clip_upper_max"], log_high.exp().amax(-1))
    torch.testing.assert_close(out["clip_lower_min"], log_low.exp().amin(-1))
    torch.testing.assert_close(out["kl_max"], kl.double().amax(-1))
    torch.testing.assert_close(out["kl_mean"], kl.double().mean(-1))


def test_resolve_delta_gives_each_policy_its_rule():
    """resolve_delta: a number passes through; "auto" is the Gaussian mode-matched rule
    for the actor's action dimension, method and side, and the discrete per-batch rule
    (per run with seed_dims), which needs the advantage."""
    from torchrl_trgppo import discrete_delta_from_epsilon, gaussian_delta_from_epsilon
    from torchrl_trgppo.bounds import old_distribution, resolve_delta

    actor = gaussian_actor(IndependentNormal)
    td = batch(actor)
    dist = old_distribution(actor, td)
    assert resolve_delta(0.03, dist, 0.2, "exact") == 0.03
    rules = {"exact": "consistent", "isotropic": "consistent", "reference": "reference"}
    for method, rule in rules.items():
        for side in ("upper", "lower"):
            expected = gaussian_delta_from_epsilon(0.15, ACT, side, rule)
            got = resolve_delta("auto", dist, 0.15, method, delta_side=side)
            assert got == pytest.approx(expected, rel=1e-12), (method, side)
    cat = categorical_actor()
    td = batch(cat)
    dist = old_distribution(cat, td)
    log_prob, adv = td["action_log_prob"], td["advantage"].squeeze(-1)
    got = resolve_delta("auto", dist, 0.2, "exact", log_prob, adv)
    torch.testing.assert_close(got, discrete_delta_from_epsilon(log_prob, adv, 0.2))
    runs = resolve_delta(
        "auto", dist, 0.2, "exact", log_prob.view(4, -1), adv.view(4, -1), seed_dims=1
    )
    assert runs.shape == (4, 1)
    for k in range(4):
        one = discrete_delta_from_epsilon(log_prob.view(4, -1)[k], adv.view(4, -1)[k], 0.2)
        torch.testing.assert_close(runs[k, 0], one)
    message = (
        "delta='auto' for a categorical policy uses the paper's per-batch rule, which "
        "needs the advantage: run the value estimator (GAE) before KLToClip, or set a "
        "numeric delta."
    )
    with pytest.raises(KeyError) as info:
        resolve_delta("auto", dist, 0.2, "exact", log_prob)
    assert info.value.args[0] == message
    # runs over [seeds, envs, time]: the rule over each run's own samples
    cube = resolve_delta(
        "auto", dist, 0.2, "exact", log_prob.view(4, 4, 4), adv.view(4, 4, 4), seed_dims=1
    )
    assert cube.shape == (4, 1, 1)
    torch.testing.assert_close(cube.reshape(4), runs.reshape(4))
    # the default side is the upper one; a torch Normal of shape B + [d] reads d there
    normal = torch.distributions.Normal(torch.zeros(B, 5), torch.ones(B, 5))
    upper = gaussian_delta_from_epsilon(0.2, 5, "upper", "consistent")
    assert resolve_delta("auto", normal, 0.2, "exact") == pytest.approx(upper, rel=1e-12)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"delta": "big"}, r"^delta must be a positive number or 'auto', got 'big'\.$"),
        ({"delta": 0.0}, r"^delta must be a positive number or 'auto', got 0\.0\.$"),
        ({"delta": math.inf}, r"^delta must be a positive number or 'auto', got inf\.$"),
        ({"delta": True}, r"^delta must be a positive number or 'auto', got True\.$"),
        ({"delta": [0.1]}, r"^delta must be a positive number or 'auto', got \[0\.1\]\.$"),
        ({"delta": torch.tensor([1, 2])}, r"^delta must be positive and finite everywhere"),
        ({"delta": torch.tensor([0.1, 0.0])}, r"^delta must be positive and finite everywhere"),
        ({"clip_epsilon": (0.1, 0.2, 0.3)}, r"^clip_epsilon tuple must have length 2"),
        ({"clip_epsilon": (-0.1, 0.2)}, r"^clip_epsilon low must be non-negative"),
        ({"clip_epsilon": (1.0, 0.2)}, r"^clip_epsilon low must be < 1"),
        ({"clip_epsilon": (0.1, math.inf)}, r"^clip_epsilon high must be finite"),
        ({"clip_epsilon": torch.tensor([0.1, 0.2])},
         r"^clip_epsilon must be a number or a one-element floating-point tensor, got "
         r"shape \(2,\) and dtype torch\.float32\.$"),
        ({"clip_epsilon": -0.1}, r"^clip_epsilon must be non-negative, got -0\.1\.$"),
        ({"clip_epsilon": 1.0},
         r"^clip_epsilon must be < 1 \(to keep 1 - eps > 0\), got 1\.0: it must lie in "
         r"\[0, 1\)\.$"),
        ({"clip_epsilon": torch.tensor(1.0)},
         r"^clip_epsilon must be < 1 \(to keep 1 - eps > 0\), got tensor\(1\.\)"),
        ({"method": "approx"}, r"^method must be one of"),
        ({"delta_side": "both"}, r"^delta_side must be one of"),
    ],
)  # fmt: skip
def test_trgppo_settings_are_checked_by_name(kwargs, message):
    """Each bad setting stops at construction with its own message; the good ones near
    each limit pass (a tensor delta below 1, a clip_epsilon in [0, 1), 0 included)."""
    from torchrl_trgppo.bounds import check_trgppo_settings

    settings = {"delta": "auto", "clip_epsilon": 0.2, "method": "exact", "delta_side": "upper"}
    with pytest.raises(ValueError, match=message):
        check_trgppo_settings(**{**settings, **kwargs})
    for good in (
        {"delta": torch.tensor([0.5, 1e-3])},
        {"delta": 1e-9},
        {"delta": 1e9},
        {"clip_epsilon": torch.tensor(0.999)},
        {"clip_epsilon": 1e-6},
        {"clip_epsilon": 0.0},  # one rule with the math's: a schedule may reach 0
        {"clip_epsilon": (0.2, 0.28)},  # ClipPPOLoss's asymmetric range
        {"clip_epsilon": (0.0, 1.5)},  # its high side may pass 1
        {"clip_epsilon": (torch.tensor(0.1), torch.tensor(0.3))},
    ):
        check_trgppo_settings(**{**settings, **good})


def test_bounds_layer_defaults():
    """The bounds layer's defaults are the documented ones: the exact method, truncated
    to PPO's range, no annealing, inputs checked."""
    from torchrl_trgppo.bounds import (
        gaussian_sample_log_bounds,
        old_distribution,
        trgppo_log_bounds,
        whiten,
    )
    from torchrl_trgppo.kl2clip import truncate_log_bounds

    actor = gaussian_actor(IndependentNormal)
    td = batch(actor)
    dist = old_distribution(actor, td)
    z = whiten(td["action"], td["loc"], td["scale"])
    log_prob = td["action_log_prob"]
    expected = truncate_log_bounds(*gaussian_log_bounds(z, 0.005), 0.2)
    for got in (
        trgppo_log_bounds(dist, td["action"], log_prob, 0.005, 0.2),
        gaussian_sample_log_bounds(z, log_prob, 0.005, 0.2),
    ):
        for a, b in zip(got, expected):
            torch.testing.assert_close(a, b.to(log_prob.dtype))
            assert a.dtype == log_prob.dtype
    bad = log_prob.clone()
    bad[3] = float("nan")
    bad_lp = r"^log_prob \(the stored sample log-probability\) holds NaN or inf\.$"
    bad_z = r"^the whitened action z = \(x - loc\) / scale holds NaN or inf: a NaN or inf in "
    with pytest.raises(ValueError, match=bad_lp):
        gaussian_sample_log_bounds(z, bad, 0.005, 0.2)
    with pytest.raises(ValueError, match=bad_lp):  # a [runs, samples] batch is checked too
        gaussian_sample_log_bounds(z.view(4, -1, ACT), bad.view(4, -1), 0.005, 0.2)
    z_bad = z.clone()
    z_bad[5, 1] = float("inf")
    with pytest.raises(ValueError, match=bad_z):
        gaussian_sample_log_bounds(z_bad, log_prob, 0.005, 0.2)
    # a per-dimension log-prob (a Normal not summed over the action) is named
    with pytest.raises(
        ValueError,
        match=r"^the Gaussian bounds have shape \(64,\) but the "
        r"stored log-prob has shape \(64, 3\): the policy's log-prob must sum",
    ):
        gaussian_sample_log_bounds(z, z.clone(), 0.005, 0.2, validate=False)
    # un-squashed in float64 (atanh of a float32 action near the limit loses digits)
    y = torch.tensor([[0.999999, -0.3, 0.5]])
    squashed = whiten(y, torch.zeros(1, 3), torch.ones(1, 3), squash=True)
    torch.testing.assert_close(squashed, torch.atanh(y.double()), rtol=1e-12, atol=0)
    # whitened in float64 from float32 inputs, with no float32 rounding on the way
    torch.testing.assert_close(
        z, (td["action"].double() - td["loc"].double()) / td["scale"].double(), rtol=0, atol=0
    )
    with pytest.raises(ValueError):
        trgppo_log_bounds(dist, td["action"], bad, 0.005, 0.2)
    # delta="auto": the upper side and the method's rule by default
    from torchrl_trgppo import gaussian_delta_from_epsilon

    for method, rule in (("exact", "consistent"), ("reference", "reference")):
        delta = gaussian_delta_from_epsilon(0.2, ACT, "upper", rule)
        auto = trgppo_log_bounds(dist, td["action"], log_prob, "auto", 0.2, method)
        given = trgppo_log_bounds(dist, td["action"], log_prob, delta, 0.2, method)
        for a, b in zip(auto, given):
            torch.testing.assert_close(a, b)
    # annealed, the range is truncated after the annealing (the general path)
    annealed = gaussian_sample_log_bounds(z, log_prob, 0.005, 0.2, anneal_factor=0.5)
    from torchrl_trgppo.bounds import anneal_log_bounds

    shrunk = truncate_log_bounds(*anneal_log_bounds(*gaussian_log_bounds(z, 0.005), 0.5), 0.2)
    for a, b in zip(annealed, shrunk):
        torch.testing.assert_close(a, b.to(log_prob.dtype))
    # a [runs, samples] discrete batch is one batch unless seed_dims says otherwise
    cat = categorical_actor()
    td = batch(cat)
    cat_dist = old_distribution(cat, td)
    lp, adv = td["action_log_prob"], td["advantage"].squeeze(-1)
    pooled = trgppo_log_bounds(cat_dist, td["action"], lp, "auto", 0.2, advantage=adv)
    folded = trgppo_log_bounds(
        old_distribution(cat, td.view(4, -1)), td["action"].view(4, -1, N_ACTIONS),
        lp.view(4, -1), "auto", 0.2, advantage=adv.view(4, -1),
    )  # fmt: skip
    for a, b in zip(folded, pooled):
        torch.testing.assert_close(a.reshape(-1), b)


def test_squash_limits():
    """(mid, half) of a tanh squash, None for (-1, 1), numbers kept as numbers and tensors
    (one limit a tensor is enough) made float64 on the given device."""
    from torchrl_trgppo.bounds import squash_limits

    assert squash_limits(-1, 1) is None
    assert squash_limits(-2, 3) == (0.5, 2.5)
    assert squash_limits(-1.0, 2.0) == (0.5, 1.5)
    assert squash_limits(torch.tensor(-1.0), torch.tensor([1.0, 1.0])) is None
    ones = torch.ones(3)
    for low, high in ((-ones, 2 * ones), (-2 * ones, ones), (-ones, 2.0), (-2.0, ones)):
        mid, half = squash_limits(low, high, "cpu")
        assert mid.dtype == half.dtype == torch.float64
        torch.testing.assert_close(mid, (torch.as_tensor(high) + low).double() / 2)
        torch.testing.assert_close(half, (torch.as_tensor(high) - low).double() / 2)
    mixed = squash_limits(torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 1.0]))
    torch.testing.assert_close(mixed[0], torch.tensor([0.0, -0.5], dtype=torch.float64))


def test_the_bounds_layer_keeps_the_device_and_the_float64_limits():
    """On the "meta" device (shapes, no values), the fused truncation's limits and the
    host-epsilon rule; in float64 the limits are float64's log(1 -/+ eps)."""
    from torchrl_trgppo.bounds import gaussian_sample_log_bounds, host_epsilon

    meta = torch.device("meta")
    z, lp = torch.empty(4, 3, device=meta), torch.empty(4, device=meta)
    for eps in (0.2, torch.tensor(0.2, device=meta)):
        for out in gaussian_sample_log_bounds(z, lp, 0.02, eps, validate=False):
            assert out.device == meta and out.shape == (4,)
    eps_meta = torch.tensor(0.2, device=meta)
    assert host_epsilon(eps_meta) is eps_meta  # not read: off the CPU it would synchronise
    read = host_epsilon(torch.tensor(0.25))  # a CPU tensor: read, a number
    assert type(read) is float and read == 0.25
    z = torch.zeros(4, 3, dtype=torch.float64)  # at the mode, a narrow delta: PPO's range
    lp = torch.zeros(4, dtype=torch.float64)
    for eps in (0.2, torch.tensor(0.2, dtype=torch.float64)):
        low, high = gaussian_sample_log_bounds(z, lp, 1e-4, eps)
        e = torch.tensor(0.2, dtype=torch.float64)
        assert low.dtype == torch.float64
        assert (low == torch.log1p(-e)).all() and (high == torch.log1p(e)).all()


def test_nested_keys_of_the_stored_parameters_are_read():
    from torchrl_trgppo.bounds import stored_gaussian_params

    torch.manual_seed(0)
    net = TensorDictModule(
        nn.Sequential(nn.Linear(OBS, 2 * ACT), NormalParamExtractor()),
        ["observation"],
        [("params", "loc"), ("params", "scale")],
    )
    actor = ProbabilisticActor(
        net,
        {"loc": ("params", "loc"), "scale": ("params", "scale")},
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    td = batch(actor)
    loc, scale = stored_gaussian_params(actor, td)
    assert loc is td["params", "loc"] and scale is td["params", "scale"]
    loss = TRGClipPPOLoss(actor, critic())
    assert ("params", "loc") in loss.in_keys and ("params", "scale") in loss.in_keys
    from torchrl_trgppo.bounds import trgppo_log_bounds

    # the stored loc/scale read at their nested keys give the rebuilt policy's bounds
    expected = trgppo_log_bounds(
        trg_old(loss, td), td["action"], td["action_log_prob"], "auto", 0.2
    )
    own = own_bounds(loss, td)
    torch.testing.assert_close(own[1], expected[1])
    torch.testing.assert_close(own[0], expected[0])


def test_a_module_that_is_no_actor_is_named():
    from torchrl_trgppo.bounds import prob_module

    with pytest.raises(TypeError, match=r"ProbabilisticActor\); got Linear\.$"):
        prob_module(nn.Linear(2, 2))


def test_bounds_settings_are_checked_and_kept():
    """BoundsSettings keeps each setting as given (resolved: truncate, float factor) and
    refuses a bad anneal_factor or validate by name; the loss's and KLToClip's
    attributes read and set them there, checked again."""
    from torchrl_trgppo.bounds import BoundsSettings

    s = BoundsSettings(delta=0.02, anneal_factor=1, validate=False, seed_dims=2)
    assert (s.delta, s.truncate, s.validate, s.seed_dims) == (0.02, True, False, 2)
    assert type(s.anneal_factor) is float and s.anneal_factor == 1.0
    for bad in (0, 0.0, -0.5, 1.5, True, math.nan, "half"):
        with pytest.raises(ValueError, match=r"^anneal_factor must lie in \(0, 1\], got "):
            BoundsSettings(anneal_factor=bad)
    with pytest.raises(ValueError, match=r"^validate must be True or False, got 'yes'\.$"):
        BoundsSettings(validate="yes")
    actor = gaussian_actor(IndependentNormal)
    for module in (TRGClipPPOLoss(actor, critic(), seed_dims=1), KLToClip(actor, seed_dims=1)):
        assert module.seed_dims == 1 and module.anneal_factor == 1.0
        module.anneal_factor = 0.25
        assert module.bounds_source.settings.anneal_factor == 0.25
        with pytest.raises(ValueError, match=r"^anneal_factor must lie in"):
            module.anneal_factor = 2.0


def test_missing_inputs_are_named_with_the_caller():
    actor = gaussian_actor(IndependentNormal)
    td = batch(actor).exclude("action_log_prob")
    message = (
        r"^\"{} needs sample_log_prob at 'action_log_prob' to compute the clipping bounds; "
        r"set it with {}\.set_keys\(sample_log_prob=\.\.\.\)\.\"$"
    )
    with pytest.raises(KeyError, match=message.format("KLToClip", "KLToClip")):
        KLToClip(actor)(td)
    with pytest.raises(KeyError, match=message.format("TRGClipPPOLoss", "TRGClipPPOLoss")):
        TRGClipPPOLoss(actor, critic())(td)


def test_stored_bounds_at_nested_keys_are_the_ones_used():
    """Bounds the data holds at nested keys are read (not recomputed): constant stored
    ranges [0.5, 2] show in the statistics."""
    actor = gaussian_actor(IndependentNormal)
    td = batch(actor)
    td["trg", "low"] = torch.full((B,), math.log(0.5))
    td["trg", "high"] = torch.full((B,), math.log(2.0))
    # bounds written by hand carry no record of what made them: taken as they are only
    # where the loss is built to
    with pytest.raises(ValueError, match=r"carry no record.*stored_bounds='use'"):
        loss = TRGClipPPOLoss(actor, critic())
        loss.set_keys(log_low=("trg", "low"), log_high=("trg", "high"))
        loss(td.clone())
    loss = TRGClipPPOLoss(actor, critic(), log_statistics=True, stored_bounds="use")
    loss.set_keys(log_low=("trg", "low"), log_high=("trg", "high"))
    out = loss(td)
    torch.testing.assert_close(out["clip_upper_max"], torch.tensor(2.0))
    torch.testing.assert_close(out["clip_lower_min"], torch.tensor(0.5))


def test_stored_bounds_made_with_other_settings_are_refused_by_name():
    """KLToClip(delta=0.01) then a loss with delta=0.5: the loss's settings would be
    silently ignored; it refuses the stored bounds and names both deltas, takes them with
    stored_bounds='use', and takes them silently where the settings are the same (a
    shared, annealed clip_epsilon included)."""
    actor = gaussian_actor(IndependentNormal)
    td = KLToClip(actor, delta=0.01)(batch(actor))
    with pytest.raises(ValueError, match=r"delta: 0.01 stored, 0.5 here"):
        TRGClipPPOLoss(actor, critic(), delta=0.5)(td.clone())
    TRGClipPPOLoss(actor, critic(), delta=0.5, stored_bounds="use")(td.clone())
    loss = TRGClipPPOLoss(actor, critic(), delta=0.01, anneal_factor=0.5)
    with pytest.raises(ValueError, match=r"anneal_factor: 1 stored, 0.5 here"):
        loss(td.clone())
    loss.anneal_factor = 1.0
    out = loss(td.clone())  # the same settings: taken
    assert torch.isfinite(out["loss_objective"])
    # a schedule shared with the loss: the record follows the buffer annealed in place
    kl_to_clip = KLToClip(actor, delta=0.01, clip_epsilon=loss.clip_epsilon)
    loss.clip_epsilon.mul_(0.5)
    out = loss(kl_to_clip(batch(actor)))
    assert torch.isfinite(out["loss_objective"])
    with pytest.raises(ValueError, match=r"clip_epsilon_low: 0.1 stored, 0.2 here"):
        TRGClipPPOLoss(actor, critic(), delta=0.01)(kl_to_clip(batch(actor)))


def test_kl_statistics_fall_back_to_the_per_sample_estimate():
    """Without the old policy's parameters in the data (bounds stored, loc/scale gone),
    kl_mean/kl_max are the unbiased per-sample estimate r - 1 - log r of the log-ratio."""
    actor = gaussian_actor(IndependentNormal)
    td = KLToClip(actor)(batch(actor))
    perturb(actor, 0.05)
    bare = td.exclude("loc", "scale")
    out = TRGClipPPOLoss(actor, critic(), log_statistics=True)(bare)
    with torch.no_grad():
        new_log_prob = actor.get_dist(bare.clone(False)).log_prob(bare["action"])
    log_ratio = new_log_prob - bare["action_log_prob"]
    estimate = torch.expm1(log_ratio) - log_ratio
    torch.testing.assert_close(out["kl_mean"], estimate.mean())
    torch.testing.assert_close(out["kl_max"], estimate.max())
    # and with neither the old parameters nor a log-ratio there is nothing to measure
    loss = TRGClipPPOLoss(actor, critic())
    bounds = loss.bounds_source(bare, loss.tensor_keys, loss.clip_epsilon)
    message = r"^\"the KL statistics need the old policy's distribution parameters in the data"
    with pytest.raises(KeyError, match=message):
        bounds.kl(actor.get_dist(bare.clone(False)))


# --------------------------------------------------------------------------------------
# Asymmetric clip_epsilon = (low, high), as ClipPPOLoss takes it
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["gaussian", "categorical"])
def test_asymmetric_clip_epsilon_truncates_to_its_own_sides(kind):
    """clip_epsilon=(low, high) truncates to [1 - low, 1 + high] (every range contains
    it, the narrowest ones meet it), keeps ClipPPOLoss's clip_epsilon_low/high buffers,
    and (low, low) is the symmetric loss exactly."""
    actor = gaussian_actor() if kind == "gaussian" else categorical_actor()
    td = batch(actor)
    loss = TRGClipPPOLoss(actor, critic(), delta=1e-4, clip_epsilon=(0.1, 0.3))
    buffers = dict(loss.named_buffers())
    assert "clip_epsilon" not in buffers
    assert buffers["clip_epsilon_low"] == 0.1 and buffers["clip_epsilon_high"] == 0.3
    low, high = own_bounds(loss, td)
    assert bool((low.exp() <= 0.9 + 1e-6).all() and (high.exp() >= 1.3 - 1e-6).all())
    assert low.exp().max().item() == pytest.approx(0.9, abs=1e-6)
    assert high.exp().min().item() == pytest.approx(1.3, abs=1e-6)
    symmetric = TRGClipPPOLoss(actor, critic(), delta=1e-4, clip_epsilon=0.2)
    equal = TRGClipPPOLoss(actor, critic(), delta=1e-4, clip_epsilon=(0.2, 0.2))
    for a, b in zip(own_bounds(symmetric, td), own_bounds(equal, td)):
        assert torch.equal(a, b)
    torch.testing.assert_close(symmetric(td)["loss_objective"], equal(td)["loss_objective"])
    with pytest.raises(ValueError, match="clip_value=True"):
        TRGClipPPOLoss(actor, critic(), clip_epsilon=(0.2, 0.28), clip_value=True)


def test_asymmetric_clip_epsilon_is_schedulable_in_place():
    """Setting clip_epsilon_high on the loss moves the truncation at once (the buffer
    is read per batch); the wrong flavour is refused as ClipPPOLoss refuses it; a
    KLToClip given the loss's two buffers follows the same schedule."""
    actor = gaussian_actor()
    td = batch(actor)
    loss = TRGClipPPOLoss(actor, critic(), delta=1e-4, clip_epsilon=(0.2, 0.2))
    kl_to_clip = KLToClip(
        actor, delta=1e-4, clip_epsilon=(loss.clip_epsilon_low, loss.clip_epsilon_high)
    )
    loss.clip_epsilon_high = 0.5
    assert isinstance(loss.clip_epsilon_high, torch.Tensor)
    low, high = own_bounds(loss, td)
    assert high.exp().min().item() == pytest.approx(1.5, abs=1e-6)
    assert low.exp().max().item() == pytest.approx(0.8, abs=1e-6)
    written = kl_to_clip(td.clone())
    torch.testing.assert_close(written["clip_log_high"], high)
    with pytest.raises(AttributeError, match="asymmetric"):
        loss.clip_epsilon = 0.1


@pytest.mark.parametrize("side", ["upper", "lower"])
def test_asymmetric_auto_delta_matches_each_side(side):
    """delta="auto" (Gaussian) matches 1 + high on the upper side and 1 - low on the
    lower: at the mode the untruncated range meets that side exactly. The categorical
    rule uses g(p+, 1 + high) and g(p-, 1 - low)."""
    from torchrl_trgppo.kl2clip import (
        discrete_delta_from_epsilon,
        gaussian_delta_from_epsilon,
    )

    eps = (0.15, 0.3)
    delta = gaussian_delta_from_epsilon(eps, ACT, side)
    z = torch.zeros(1, ACT, dtype=torch.float64)
    low, high = gaussian_log_bounds(z, delta)
    if side == "upper":
        assert high.exp().item() == pytest.approx(1.3, rel=1e-9)
    else:
        assert low.exp().item() == pytest.approx(0.85, rel=1e-9)
    actor = gaussian_actor(IndependentNormal)
    td = batch(actor)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td_mode = actor(td.clone())  # the action at the mode: z = 0
    out = KLToClip(actor, clip_epsilon=eps, delta_side=side, truncate=False)(td_mode)
    want = math.log1p(0.3) if side == "upper" else math.log1p(-0.15)
    got = out["clip_log_high" if side == "upper" else "clip_log_low"]
    torch.testing.assert_close(got, torch.full_like(got, want), rtol=1e-5, atol=1e-6)
    log_prob = torch.tensor([0.5, 0.2, 0.7], dtype=torch.float64).log()
    adv = torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    from torchrl_trgppo import bernoulli_kl

    want = max(
        bernoulli_kl(log_prob[0], log_prob[0] + math.log1p(0.3)).item(),
        bernoulli_kl(log_prob[2], log_prob[2] + math.log1p(-0.15)).item(),
    )
    assert discrete_delta_from_epsilon(log_prob, adv, eps).item() == pytest.approx(want, rel=1e-12)


def test_epsilon_assigned_after_construction_is_checked():
    """kl_to_clip.clip_epsilon = 1.5 gave all-NaN bounds at the next batch; it now stops
    where it arrives, for KLToClip and the loss alike, a number or a tensor."""
    actor = gaussian_actor(IndependentNormal)
    kl_to_clip = KLToClip(actor)
    loss = TRGClipPPOLoss(actor, critic())
    for module, value in ((kl_to_clip, 1.5), (kl_to_clip, torch.tensor(-0.1)),
                          (loss, torch.tensor(1.5))):  # fmt: skip
        with pytest.raises(ValueError, match="clip_epsilon"):
            module.clip_epsilon = value
    loss.clip_epsilon = torch.tensor(0.1)
    kl_to_clip.clip_epsilon = 0.1
    out = loss(kl_to_clip(batch(actor)))
    assert torch.isfinite(out["loss_objective"])
    pair = TRGClipPPOLoss(actor, critic(), clip_epsilon=(0.2, 0.3))
    with pytest.raises(ValueError, match="clip_epsilon low"):
        pair.clip_epsilon_low = torch.tensor(1.2)
