"""Seeds batched in one process (``num_seeds=N``): no cross-talk, each seed stays a run."""

from __future__ import annotations

import copy
import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from torchrl_trgppo import KLToClip, TRGClipPPOLoss
from torchrl_trgppo.experiments.cli import register_configs
from torchrl_trgppo.experiments.config import CONFIG_DIR
from torchrl_trgppo.experiments.models import build_actor_critic, build_seed_actor_critic
from torchrl_trgppo.experiments.trainer import ConfigError, Trainer, clip_grad_norm_per_seed_

register_configs()  # configs/' schema in Hydra's ConfigStore, as the app has it

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["ppo.frames_per_batch=256", "ppo.minibatch_size=64", "ppo.epochs=2", "progress=false",
         "logger=none"]  # fmt: skip
TIMING = {"fps", "time_s", "collect_s", "prepare_s", "update_s", "eval_s"}


# the suite's runs are eager: compile=null would compile each tiny run's step (10-40 s
# apiece); tests/test_step.py checks the compiled step against the eager one
EAGER = ["compile=false"]


def cfg_for(*overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose("config", overrides=[*EAGER, *overrides])


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def assert_rows_close(ours, theirs, rel=1e-4):
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs):
        for key in a:
            if key in TIMING:
                continue
            assert float(a[key]) == pytest.approx(float(b[key]), rel=rel, abs=1e-6, nan_ok=True), (
                a["iteration"],
                key,
            )


@pytest.mark.parametrize(
    "env,algo,extra",
    [
        ("hopper", "trgppo", []),
        ("hopper", "ppo", ["protocol=paper"]),
        ("cartpole", "trgppo", []),  # the per-batch discrete delta, per seed
        ("hopper", "ppo_penalty", []),  # one adaptive beta per seed
    ],
)
def test_a_seed_in_a_batch_reproduces_its_solo_run(tmp_path, env, algo, extra):
    common = [f"env={env}", f"algo={algo}", "total_frames=768", *SMALL, *extra]
    Trainer(cfg_for(*common, "seed=4", "num_seeds=3"), tmp_path / "batch").run(progress=False)
    Trainer(cfg_for(*common, "seed=5"), tmp_path / "solo").run(progress=False)
    batched = rows(tmp_path / "batch" / "seed5" / "metrics.csv")
    assert len(batched) == 3
    # episode returns of the first batch, losses, KL, bounds, evaluation: every column
    assert_rows_close(batched, rows(tmp_path / "solo" / "metrics.csv"))
    # and the seeds are different runs
    other = rows(tmp_path / "batch" / "seed4" / "metrics.csv")
    assert [r["loss_critic"] for r in other] != [r["loss_critic"] for r in batched]
    for seed in (4, 5, 6):
        d = tmp_path / "batch" / f"seed{seed}"
        assert {"metrics.csv", "summary.json", "learning_curve.png"} <= {
            p.name for p in d.iterdir()
        }
    assert (tmp_path / "batch" / "checkpoint.pt").is_file()


def test_num_seeds_1_is_the_solo_run(tmp_path):
    common = ["env=hopper", "algo=trgppo", "total_frames=512", "seed=2", *SMALL]
    Trainer(cfg_for(*common, "num_seeds=1"), tmp_path / "a").run(progress=False)
    Trainer(cfg_for(*common), tmp_path / "b").run(progress=False)
    drop = lambda t: [{k: v for k, v in r.items() if k not in TIMING} for r in t]  # noqa: E731
    assert drop(rows(tmp_path / "a" / "metrics.csv")) == drop(rows(tmp_path / "b" / "metrics.csv"))


def test_per_seed_gradient_clipping_leaves_the_other_seeds_alone():
    torch.manual_seed(0)
    params = [torch.nn.Parameter(torch.randn(3, 4, 5)), torch.nn.Parameter(torch.randn(3, 1, 5))]
    grads = [torch.randn(3, 4, 5) * 0.01, torch.randn(3, 1, 5) * 0.01]
    grads[0][1] *= 1e6  # seed 1 diverges
    for p, g in zip(params, grads):
        p.grad = g.clone()
    norms = clip_grad_norm_per_seed_(params, 0.5)
    for k in range(3):
        solo = [torch.nn.Parameter(p.detach()[k].clone()) for p in params]
        for s, g in zip(solo, grads):
            s.grad = g[k].clone()
        norm = torch.nn.utils.clip_grad_norm_(solo, 0.5)
        assert norms[k] == pytest.approx(float(norm), rel=1e-6)
        for p, s in zip(params, solo):
            torch.testing.assert_close(p.grad[k], s.grad)
    assert torch.equal(params[0].grad[0], grads[0][0])  # below the threshold: untouched


def _one_update(trainer, batch, poison=None):
    data = trainer.prepare(batch.clone())
    if poison is not None:
        data["advantage"][poison] = float("nan")
    trainer.update(data)
    return [p.detach().clone() for p in trainer.params]


def test_a_nan_in_one_seed_does_not_touch_the_others(tmp_path):
    cfg = cfg_for("env=hopper", "algo=trgppo", "total_frames=512", "num_seeds=3", *SMALL)
    trainer = Trainer(cfg, tmp_path)
    batch = trainer.seed_major(next(iter(trainer.collector)))
    start = copy.deepcopy(
        (
            trainer.loss.state_dict(),
            trainer.optim.state_dict(),
            [g.get_state() for g in trainer.generators],
        )
    )
    clean = _one_update(trainer, batch)
    trainer.loss.load_state_dict(start[0])
    trainer.optim.load_state_dict(start[1])
    for g, s in zip(trainer.generators, start[2]):
        g.set_state(s)
    poisoned = _one_update(trainer, batch, poison=1)
    for a, b in zip(clean, poisoned):
        torch.testing.assert_close(a[[0, 2]], b[[0, 2]], rtol=0, atol=0)
        assert torch.isnan(b[1]).any()
    trainer.collector.shutdown()


def test_stacked_networks_start_as_their_solo_runs():
    import gymnasium as gym

    env = gym.make("Hopper-v5")
    actor, critic, gens = build_seed_actor_critic(
        [7, 8], env.observation_space.shape, env.action_space
    )
    torch.manual_seed(8)
    solo_actor, solo_critic = build_actor_critic(env.observation_space.shape, env.action_space)
    # the generator continues the solo run's global stream
    assert torch.equal(torch.randn(5, generator=gens[1]), torch.randn(5))
    obs = torch.randn(2, 6, 11)
    td = actor(TensorDict(observation=obs, batch_size=[2, 6]))
    solo = solo_actor(TensorDict(observation=obs[1], batch_size=[6]))
    torch.testing.assert_close(td["loc"][1], solo["loc"])
    torch.testing.assert_close(td["scale"][1], solo["scale"])
    value = critic(TensorDict(observation=obs, batch_size=[2, 6]))["state_value"]
    torch.testing.assert_close(
        value[1], solo_critic(TensorDict(observation=obs[1], batch_size=[6]))["state_value"]
    )


@pytest.mark.parametrize("env_name", ["Hopper-v5", "CartPole-v1"])
@pytest.mark.parametrize("seeds", [[3], [3, 4, 5]])
def test_the_inference_function_is_the_network_and_sees_updates(env_name, seeds):
    """The collector's and evaluator's per-step function gives the network's values
    exactly (the same operations), reads in-place weight updates, and knows only the
    networks it was written for."""
    import gymnasium as gym

    from torchrl_trgppo.experiments.collector import split_actor
    from torchrl_trgppo.experiments.models import NatureCNN, inference_function

    env = gym.make(env_name)
    actor, critic, _ = build_seed_actor_critic(seeds, env.observation_space.shape, env.action_space)
    net = split_actor(actor)[0].module
    for shape in [(len(seeds), 1), (len(seeds), 4)]:
        obs = torch.randn(*shape, env.observation_space.shape[0])
        with torch.no_grad():
            for module in (net, critic.module):
                want = module(obs)
                got = inference_function(module)(obs)
                for w, g in zip(*(((x,) if torch.is_tensor(x) else x) for x in (want, got))):
                    assert g.shape == w.shape and torch.equal(g, w)
    fn = inference_function(net)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.5)  # an optimizer's in-place step
    with torch.no_grad():
        head = lambda x: x[0] if isinstance(x, tuple) else x  # noqa: E731
        assert torch.equal(head(fn(obs)), head(net(obs)))
    assert inference_function(NatureCNN()) is None
    assert inference_function(torch.nn.Linear(3, 2)) is None


@pytest.mark.parametrize("env_name", ["Hopper-v5", "CartPole-v1"])
def test_kl_to_clip_and_the_loss_give_each_seed_its_solo_bounds(env_name):
    import gymnasium as gym

    env = gym.make(env_name)
    n, b = 3, 40
    actor, critic, _ = build_seed_actor_critic(
        list(range(n)), env.observation_space.shape, env.action_space
    )
    torch.manual_seed(0)
    obs = torch.randn(n, b, *env.observation_space.shape)
    with torch.no_grad():
        td = actor(TensorDict(observation=obs, batch_size=[n, b]))
    td["advantage"] = torch.randn(n, b, 1)
    td["advantage"][1] *= 50  # another scale in seed 1: the per-batch rule must not see it
    td["value_target"] = torch.randn(n, b, 1)
    batched = KLToClip(actor, seed_dims=1)(td.clone())
    loss = TRGClipPPOLoss(actor, critic, seed_dims=1, normalize_advantage=True,
                          normalize_advantage_exclude_dims=(0,), reduction="none",
                          log_statistics=True)  # fmt: skip
    out = loss(td.clone())
    for k in range(n):
        alone = KLToClip(actor)(td[k].clone())
        torch.testing.assert_close(batched["clip_log_low"][k], alone["clip_log_low"])
        torch.testing.assert_close(batched["clip_log_high"][k], alone["clip_log_high"])
    # the bounds the loss computes itself are KLToClip's, and its statistics are per seed
    high = batched["clip_log_high"]
    torch.testing.assert_close(out["clip_upper_mean"], high.exp().mean(-1))
    torch.testing.assert_close(out["clip_upper_max"], high.exp().amax(-1))
    torch.testing.assert_close(out["clip_lower_min"], batched["clip_log_low"].exp().amin(-1))
    # the policy has not moved: the per-state KL over [seeds, samples, d] is 0
    assert out["kl_max"].shape == (n,) and bool((out["kl_max"].abs() < 1e-5).all())
    assert out["loss_objective"].shape[:2] == (n, b)
    with pytest.raises(ValueError, match="seed_dims"):
        KLToClip(actor, seed_dims=-1)


@pytest.mark.parametrize(
    "overrides,setting",
    [
        (["num_seeds=0"], "num_seeds"),
        (["num_seeds=2", "collector.kind=torchrl"], "collector.kind"),
        (["num_seeds=2", "env=pong"], "Atari"),
    ],
)
def test_num_seeds_settings_it_cannot_run_are_refused_by_name(tmp_path, overrides, setting):
    with pytest.raises(ConfigError, match=setting):
        Trainer(cfg_for("env=hopper", *SMALL, *overrides), tmp_path)


@pytest.mark.slow
def test_a_batched_run_resumes_after_sigkill_without_duplicated_rows(tmp_path):
    overrides = ["env=hopper", "total_frames=10240", "checkpoint_every=512", "num_seeds=2",
                 "eval.every=0", *SMALL]  # fmt: skip
    cmd = [sys.executable, str(ROOT / "examples" / "train.py"), *EAGER, f"hydra.run.dir={tmp_path}",
           *overrides]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    metrics = [tmp_path / f"seed{k}" / "metrics.csv" for k in (0, 1)]
    while time.time() < deadline:
        if (
            (tmp_path / "checkpoint.pt").exists()
            and all(m.exists() for m in metrics)
            and min(len(rows(m)) for m in metrics) >= 5
        ):
            break
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert max(len(rows(m)) for m in metrics) - saved["iteration"] <= 512 // 256 + 1
    out = subprocess.run([*cmd, "resume=true"], cwd=ROOT, capture_output=True, text=True,
                         timeout=240)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    for m in metrics:
        table = rows(m)
        assert [int(r["iteration"]) for r in table] == list(range(1, 41))
        assert int(table[-1]["frames"]) == 10240
    assert rows(metrics[0])[-1]["loss_critic"] != rows(metrics[1])[-1]["loss_critic"]


def test_the_kl_penalty_adapts_one_beta_per_seed():
    import gymnasium as gym

    from torchrl_trgppo.experiments.seed_losses import SeedKLPENPPOLoss as _SeedKLPENPPOLoss

    env = gym.make("Hopper-v5")
    actor, critic, _ = build_seed_actor_critic(
        [0, 1], env.observation_space.shape, env.action_space
    )
    obs = torch.randn(2, 32, 11)
    with torch.no_grad():
        td = actor(TensorDict(observation=obs, batch_size=[2, 32]))
    td["loc"][0] += 1.0  # seed 0's old policy far from its current one; seed 1's the same
    td["advantage"] = torch.randn(2, 32, 1)
    td["value_target"] = torch.randn(2, 32, 1)
    kw = dict(num_seeds=2, dtarg=0.01, beta=1.0, reduction="none",
              normalize_advantage_exclude_dims=(0,))  # fmt: skip
    loss = _SeedKLPENPPOLoss(actor, critic, beta_update="minibatch", **kw)
    loss(td)
    assert loss.beta.flatten().tolist() == [2.0, 0.5]  # TorchRL's increment and decrement
    loss.adapt_beta(torch.tensor([1.0, 1.0]))  # stepped already, after the minibatch
    assert loss.beta.flatten().tolist() == [2.0, 0.5]
    # Schulman et al.'s rule: beta stays through the minibatches, steps per iteration
    loss = _SeedKLPENPPOLoss(actor, critic, **kw)
    assert loss.beta_update == "iteration"
    loss(td)
    loss(td)
    assert loss.beta.flatten().tolist() == [1.0, 1.0]
    loss.adapt_beta(torch.tensor([0.0151, 0.0066], dtype=torch.float64))
    assert loss.beta.flatten().tolist() == [2.0, 0.5]
    loss.adapt_beta(torch.tensor([0.0149, 0.0067]))  # inside [dtarg / 1.5, 1.5 dtarg]
    assert loss.beta.flatten().tolist() == [2.0, 0.5]
    with pytest.raises(ValueError, match="beta_update"):
        _SeedKLPENPPOLoss(actor, critic, beta_update="epoch", **kw)
