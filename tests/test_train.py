"""The Hydra training app: composition, short runs, resume, reproducibility, bad configs."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import MissingConfigException

from torchrl_trgppo.experiments.cli import register_configs
from torchrl_trgppo.experiments.config import CONFIG_DIR
from torchrl_trgppo.experiments.evaluate import Evaluator
from torchrl_trgppo.experiments.trainer import ConfigError, Trainer

register_configs()  # configs/' schema in Hydra's ConfigStore, as the app has it

ROOT = Path(__file__).resolve().parents[1]
ENVS = sorted(p.stem for p in (ROOT / "configs" / "env").glob("*.yaml"))
ALGOS = sorted(p.stem for p in (ROOT / "configs" / "algo").glob("*.yaml"))
TIMING = {"fps", "time_s", "collect_s", "prepare_s", "update_s", "eval_s"}
SMALL = ["ppo.frames_per_batch=256", "ppo.minibatch_size=64", "ppo.epochs=2", "progress=false"]


# the suite's runs are eager: compile=null would compile each tiny run's step (10-40 s
# apiece); tests/test_step.py checks the compiled step against the eager one
EAGER = ["compile=false"]


def cfg_for(*overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose("config", overrides=[*EAGER, *overrides])


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def run_cli(run_dir, *overrides, timeout=240):
    cmd = [
        sys.executable,
        str(ROOT / "examples" / "train.py"),
        *EAGER,
        f"hydra.run.dir={run_dir}",
        *overrides,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_every_env_and_algo_composes():
    assert {"hopper", "walker2d", "halfcheetah", "swimmer", "reacher", "humanoid"} <= set(ENVS)
    assert {"invertedpendulum", "cartpole", "acrobot", "breakout", "beamrider"} <= set(ENVS)
    assert set(ALGOS) == {
        "trgppo",
        "trgppo_isotropic",
        "trgppo_paper",
        "ppo",
        "ppo_entropy",
        "ppo_wide",
        "ppo_penalty",
    }
    # every pair under the default protocol; protocol=paper with every env and every algo
    # (a file sets its own group's keys, so the pairs add nothing there; a compose of the
    # typed configuration costs about 0.2 s)
    for env in ENVS:
        for algo in ALGOS:
            cfg = cfg_for(f"env={env}", f"algo={algo}")
            assert cfg.env.name == env and cfg.algo.name == algo
            assert cfg.total_frames > 0 and cfg.ppo.frames_per_batch % cfg.ppo.minibatch_size == 0
    for env, algo in [*((e, "trgppo") for e in ENVS), *(("hopper", a) for a in ALGOS)]:
        cfg = cfg_for(f"env={env}", f"algo={algo}", "protocol=paper")
        assert (cfg.protocol.name, cfg.env.name, cfg.algo.name) == ("paper", env, algo)
    # the paper's settings are the defaults
    cfg = cfg_for()
    assert (cfg.env.id, cfg.algo.name, cfg.total_frames) == ("Hopper-v5", "trgppo", 1_000_000)
    assert (cfg.ppo.frames_per_batch, cfg.ppo.epochs, cfg.ppo.minibatch_size) == (2048, 10, 64)
    assert cfg_for("env=humanoid").total_frames == 20_000_000
    assert cfg_for("env=breakout").collector.num_envs == 8


@pytest.mark.parametrize(
    "env,algo",
    [("hopper", "trgppo"), ("cartpole", "trgppo"), ("cartpole", "ppo_penalty"), ("swimmer", "ppo")],
)
def test_a_few_iterations_end_to_end(tmp_path, env, algo):
    cfg = cfg_for(f"env={env}", f"algo={algo}", "total_frames=768", *SMALL)
    summary = Trainer(cfg, tmp_path).run(progress=False)
    assert summary["frames"] == 768 and summary["complete"]
    table = rows(tmp_path / "metrics.csv")
    assert [int(r["iteration"]) for r in table] == [1, 2, 3]
    for r in table:
        for key in ("kl_max", "entropy", "clip_upper_mean", "loss_objective", "fps"):
            assert r[key] not in ("", "nan"), key
    if algo == "trgppo":
        assert float(table[-1]["clip_upper_max"]) > 1.2
    for name in ("summary.json", "learning_curve.png", "checkpoint.pt"):
        assert (tmp_path / name).is_file()
    # the run records where it ran, which the report states (no machine hard-coded there)
    assert f"{os.cpu_count()} cores, torch {torch.__version__}" in summary["machine"]
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert state["frames"] == 768 and state["iteration"] == 3


def test_resume_goes_on_with_the_metrics_files_own_columns(tmp_path):
    # a run begun by an older app, whose metrics.csv lacks a column this one writes
    common = ["env=hopper", "total_frames=768", "checkpoint_every=256", *SMALL]
    Trainer(cfg_for(*common, "stop_at_frames=512"), tmp_path).run(progress=False)
    path = tmp_path / "metrics.csv"
    old = [{k: v for k, v in r.items() if k != "kl_beta"} for r in rows(path)]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(old[0]))
        writer.writeheader()
        writer.writerows(old)
    # that app's checkpoint stood on its own rows
    from torchrl_trgppo.experiments.checkpoint import rows_digest, save_checkpoint

    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    state["rows"][0]["sha256"] = rows_digest(path, state["rows"][0]["rows"])
    save_checkpoint(state, tmp_path / "checkpoint.pt")
    Trainer(cfg_for(*common, "resume=true"), tmp_path).run(progress=False)
    with path.open(newline="") as f:
        table = list(csv.reader(f))
    assert table[0] == list(old[0]) and len(table) == 4
    assert {len(r) for r in table} == {len(table[0])}


def test_the_kl_penalty_adapts_beta_once_per_iteration(tmp_path):
    # Schulman et al.'s rule: every minibatch of an iteration penalised with one beta,
    # halved or doubled after the update from its mean KL; TorchRL's per-minibatch rule
    # (beta_update=minibatch) moves it by 2^(minibatches) within one iteration
    common = ["env=hopper", "algo=ppo_penalty", "total_frames=1280", *SMALL]
    Trainer(cfg_for(*common), tmp_path / "it").run(progress=False)
    table = rows(tmp_path / "it" / "metrics.csv")
    betas = [float(r["kl_beta"]) for r in table]
    assert betas[0] == 1.0
    for r, before, after in zip(table, betas, betas[1:]):
        kl = float(r["kl_mean"])
        want = 2.0 if kl > 0.015 else 0.5 if kl < 0.01 / 1.5 else 1.0
        assert after == before * want, (r["iteration"], kl)
    Trainer(cfg_for(*common, "algo.beta_update=minibatch"), tmp_path / "mb").run(progress=False)
    per_minibatch = [float(r["kl_beta"]) for r in rows(tmp_path / "mb" / "metrics.csv")]
    for k, b in enumerate(per_minibatch, start=1):  # 256 / 64 x 2 epochs: 8 steps each
        assert math.log2(b).is_integer() and abs(math.log2(b)) <= 8 * k
    assert per_minibatch[0] < 1.0  # the first minibatch's KL is 0: halved at once
    assert per_minibatch != betas


@pytest.mark.parametrize(
    "env,kind,num_envs",
    [
        ("cartpole", "torchrl", 1),
        ("cartpole", "multisync", 1),
        # MuJoCo: one environment (TorchRL's unbatched step), several (a SerialEnv), workers
        ("hopper", "torchrl", 1),
        ("hopper", "torchrl", 2),
        ("hopper", "multisync", 1),
        pytest.param("breakout", "torchrl", 1, marks=pytest.mark.slow),
    ],
)
def test_torchrl_collectors(tmp_path, env, kind, num_envs):
    evals = ["eval.every=0"] if kind == "multisync" else []
    algo = ["algo=trgppo"] if env == "breakout" else []
    cfg = cfg_for(
        f"env={env}", *algo, f"collector.kind={kind}", f"collector.num_envs={num_envs}",
        "total_frames=512", *evals, *SMALL,
    )  # fmt: skip
    summary = Trainer(cfg, tmp_path).run(progress=False)
    assert summary["frames"] == 512
    assert float(rows(tmp_path / "metrics.csv")[-1]["kl_max"]) >= 0


def test_atari_runs_a_few_steps(tmp_path):
    cfg = cfg_for(
        "env=breakout", "algo=trgppo", "total_frames=128", "collector.num_envs=2",
        "ppo.frames_per_batch=64", "ppo.minibatch_size=32", "ppo.epochs=1", "progress=false",
    )  # fmt: skip
    summary = Trainer(cfg, tmp_path).run(progress=False)
    assert summary["frames"] == 128


def test_cli_main_job_command_shape(tmp_path):
    out = run_cli(tmp_path, "total_frames=512", *SMALL)
    assert out.returncode == 0, out.stderr[-2000:]
    # the run ends in words; the JSON stays in summary.json unless print_json asks for it
    lines = out.stdout.strip().splitlines()[-3:]
    assert lines[0].startswith("hopper trgppo (modern protocol), seed 0: 512 frames in "), lines
    assert "frames/s), status complete" in lines[0]
    assert lines[1].startswith("  training return ") and "last evaluation return" in lines[1]
    assert lines[2] == f"run folder: {tmp_path}"
    assert '"timesteps_to_threshold"' not in out.stdout
    assert len(rows(tmp_path / "metrics.csv")) == 2
    again = run_cli(tmp_path / "json", "total_frames=256", *SMALL, "print_json=true")
    assert '"timesteps_to_threshold"' in again.stdout, again.stderr[-2000:]


@pytest.mark.parametrize(
    ("body", "status", "message"),
    [
        ("sys.exit(3)", 3, ""),  # (a return, status 0: test_cli_main_job_command_shape)
        # a process each (~6 s of imports): the other two with the slow tests
        pytest.param("sys.exit('no such run')", 1, "no such run", marks=pytest.mark.slow),
        # a thread the interpreter would join: its own exit, the same status
        pytest.param(
            "threading.Thread(target=time.sleep, args=(0.3,)).start(); sys.exit(4)",
            4,
            "",
            marks=pytest.mark.slow,
        ),
    ],
)
def test_the_app_exits_with_its_status_after_the_exit_handlers(body, status, message):
    """``exit_after`` (the app's exit without the interpreter's teardown) keeps the exit
    status, runs the ``atexit`` handlers and loses no buffered output."""
    script = (
        "import atexit, sys, threading, time\n"
        "atexit.register(lambda: print('handler ran'))  # the last to run: before the imports'\n"
        "from torchrl_trgppo.experiments.cli import exit_after\n"
        "def main():\n"
        "    print('buffered', end='')\n"
        f"    {body}\n"
        "exit_after(main)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # stdout buffered
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         env=env, timeout=120)  # fmt: skip
    assert out.returncode == status, out.stderr[-2000:]
    assert out.stdout == "bufferedhandler ran\n"
    assert message in out.stderr


def test_same_seed_same_metrics(tmp_path):
    tables = []
    for k in range(2):
        cfg = cfg_for("env=hopper", "total_frames=768", "seed=3", *SMALL)
        Trainer(cfg, tmp_path / str(k)).run(progress=False)
        tables.append(rows(tmp_path / str(k) / "metrics.csv"))
    drop = {"fps", "time_s", "collect_s", "prepare_s", "update_s", "eval_s"}
    strip = [[{k: v for k, v in r.items() if k not in drop} for r in t] for t in tables]
    assert strip[0] == strip[1]


def test_stop_at_frames_then_resume_keeps_the_schedules(tmp_path):
    common = ["env=hopper", "total_frames=1536", "checkpoint_every=256", *SMALL]
    Trainer(cfg_for(*common, "stop_at_frames=512"), tmp_path / "a").run(progress=False)
    assert len(rows(tmp_path / "a" / "metrics.csv")) == 2
    summary = Trainer(cfg_for(*common, "resume=true"), tmp_path / "a").run(progress=False)
    assert summary["complete"]
    Trainer(cfg_for(*common), tmp_path / "b").run(progress=False)
    resumed, straight = rows(tmp_path / "a" / "metrics.csv"), rows(tmp_path / "b" / "metrics.csv")
    assert [r["iteration"] for r in resumed] == [str(i) for i in range(1, 7)]
    # the learning-rate annealing follows total_frames across the stop
    assert [r["lr"] for r in resumed] == [r["lr"] for r in straight]
    drop = lambda t: [{k: v for k, v in r.items() if k not in TIMING} for r in t]  # noqa: E731
    # an exact continuation: the running episodes, the simulator, the normalisation, the
    # generators all go on where they stopped, so every row after the stop is the same
    assert drop(resumed) == drop(straight)


@pytest.mark.parametrize(
    "extra",
    [
        ["env=cartpole"],
        ["num_seeds=2", "protocol=paper"],
        # the emulator, the max-pool frames, the frame stack, lives (ALE's cloneState)
        pytest.param(["env=pong", "collector.num_envs=2"], marks=pytest.mark.slow),
    ],
)
def test_resume_is_an_exact_continuation(tmp_path, extra):
    common = ["env=hopper", "total_frames=1280", "checkpoint_every=256", *SMALL, *extra]
    Trainer(cfg_for(*common, "stop_at_frames=512"), tmp_path / "a").run(progress=False)
    Trainer(cfg_for(*common, "resume=true"), tmp_path / "a").run(progress=False)
    Trainer(cfg_for(*common), tmp_path / "b").run(progress=False)
    drop = lambda t: [{k: v for k, v in r.items() if k not in TIMING} for r in t]  # noqa: E731
    for table in sorted((tmp_path / "b").rglob("metrics.csv")):
        twin = tmp_path / "a" / table.relative_to(tmp_path / "b")
        assert len(rows(table)) == 5
        assert drop(rows(twin)) == drop(rows(table)), table


def test_resume_restores_every_piece_of_state(tmp_path):
    """What the checkpoint holds comes back: weights, Adam, normalisation, the generators,
    the recent returns, the counters (each dropped piece fails here)."""
    from torchrl_trgppo.experiments.envs import normalization_state

    common = ["env=hopper", "total_frames=1536", "checkpoint_every=256", "num_seeds=2", *SMALL]
    Trainer(cfg_for(*common, "stop_at_frames=512"), tmp_path).run(progress=False)
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    trainer = Trainer(cfg_for(*common, "resume=true"), tmp_path)
    for k, v in trainer.loss.state_dict().items():
        torch.testing.assert_close(v, saved["loss"][k], rtol=0, atol=0)
    for a, b in zip(
        trainer.optim.state_dict()["state"].values(), saved["optimizer"]["state"].values()
    ):
        for k in b:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    for env, norm in zip(trainer.collector.envs, saved["normalization"]):
        for k, v in normalization_state(env).items():
            torch.testing.assert_close(v, norm[k], rtol=0, atol=0)
    for g, rng in zip(trainer.generators, saved["rng"]):
        assert torch.equal(g.get_state(), rng)
    assert [list(r) for r in trainer.recent_returns] == [
        r.tolist() for r in saved["recent_returns"]
    ]
    assert (trainer.iteration, trainer.frames) == (2, 512)
    assert trainer.collector.frames == 1024
    trainer.collector.shutdown()


@pytest.mark.slow
def test_sigkill_and_resume_lose_at_most_one_interval(tmp_path):
    overrides = ["env=hopper", "total_frames=20480", "checkpoint_every=512", *SMALL]
    cmd = [
        sys.executable,
        str(ROOT / "examples" / "train.py"),
        *EAGER,
        f"hydra.run.dir={tmp_path}",
        *overrides,
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    metrics = tmp_path / "metrics.csv"
    while time.time() < deadline:
        if (tmp_path / "checkpoint.pt").exists() and metrics.exists() and len(rows(metrics)) >= 5:
            break
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    written = len(rows(metrics))
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert written - saved["iteration"] <= 512 // 256 + 1  # at most one interval lost
    out = run_cli(tmp_path, *overrides, "resume=true")
    assert out.returncode == 0, out.stderr[-2000:]
    table = rows(metrics)
    assert [int(r["iteration"]) for r in table] == list(range(1, 81))
    assert int(table[-1]["frames"]) == 20480


@pytest.mark.parametrize(
    "overrides,setting",
    [
        (["total_frames=0"], "total_frames"),
        (["total_frames=-5"], "total_frames"),
        (["ppo.minibatch_size=4096"], "ppo.minibatch_size"),
        (["ppo.frames_per_batch=1000"], "ppo.frames_per_batch"),
        (["algo.delta=-1"], "algo.delta"),
        (["stop_at_frames=0"], "stop_at_frames"),
        (["collector.kind=ray"], "collector.kind"),
        (["collector.kind=multisync", "resume=true"], "multisync"),
        (["algo.method=tabular"], "algo.method"),
        (["algo.delta_side=both"], "algo.delta_side"),
        (["algo=trgppo_paper", "algo.discrete_variant=atari"], "algo.discrete_variant"),
        (["ppo.advantage_normalization=epoch"], "ppo.advantage_normalization"),
        (["eval.episodes=0"], "eval"),
        (["collector.kind=multisync"], "eval.every"),
        (["algo.delta=true"], "algo.delta"),
        (["ppo.gamma=1.5"], "ppo.gamma"),
        (["ppo.gae_lambda=0"], "ppo.gae_lambda"),
        (["ppo.max_grad_norm=-1"], "ppo.max_grad_norm"),
        (["threads=0"], "threads"),
        (["env.id=Hopper-v99"], "Hopper-v5"),
        (["algo=ppo_penalty", "algo.beta_update=epoch"], "algo.beta_update"),
        (["algo=ppo_penalty", "algo.dtarg=0"], "algo.dtarg"),
        (["algo=ppo_penalty", "algo.beta=-1"], "algo.beta"),
    ],
)
def test_bad_configuration_names_the_setting(tmp_path, overrides, setting):
    with pytest.raises(ConfigError, match=setting.replace(".", r"\.")):
        Trainer(cfg_for(*overrides), tmp_path)
    assert not (tmp_path / "metrics.csv").exists()


def test_bad_configuration_from_the_command_line(tmp_path):
    out = run_cli(tmp_path / "x", "resume=true", timeout=60)
    assert out.returncode == 2 and "resume" in out.stderr and "checkpoint" in out.stderr
    # an unknown option of a group stops the composition the app makes, naming both (the
    # app's own process for these: test_unknown_options_from_the_command_line, slow)
    for group, option in (("env", "pacman"), ("algo", "sac")):
        with pytest.raises(MissingConfigException, match=f"'{group}/{option}'"):
            cfg_for(f"{group}={option}")


@pytest.mark.slow  # a process each, ~7 s of imports
def test_unknown_options_from_the_command_line(tmp_path):
    # refused at Hydra's composition: exit status 2, as the app's own refusals
    out = run_cli(tmp_path / "y", "env=pacman", timeout=60)
    assert out.returncode == 2 and "env" in out.stderr and "pacman" in out.stderr
    out = run_cli(tmp_path / "z", "algo=sac", timeout=60)
    assert out.returncode == 2 and "algo" in out.stderr
    out = run_cli(tmp_path / "w", "ppo.lr=abc", timeout=60)
    assert out.returncode == 2 and "ppo.lr" in out.stderr


def test_protocol_paper_settings_compose():
    paper, modern = cfg_for("protocol=paper"), cfg_for()
    assert modern.protocol.name == "modern"  # the default stays
    assert (paper.ppo.lr, paper.ppo.anneal_lr, paper.collector.num_envs) == (3e-4, False, 2)
    assert paper.ppo.frames_per_batch // paper.ppo.minibatch_size == 32
    assert paper.ppo.advantage_normalization == "batch"
    assert (paper.protocol.clip_action, paper.protocol.reset_return_at_done) == (False, False)
    assert paper.protocol.time_limit_terminal and not modern.protocol.time_limit_terminal
    assert paper.protocol.log_std_init == 0.0
    assert cfg_for("protocol=paper", "env=halfcheetah").protocol.log_std_init == -1.34
    assert cfg_for("env=halfcheetah").protocol.log_std_init == 0.0


def test_protocol_paper_runs_with_constant_lr_and_an_eval_return_on_every_row(tmp_path):
    cfg = cfg_for("protocol=paper", "algo=trgppo_paper", "total_frames=768", *SMALL)
    trainer = Trainer(cfg, tmp_path)
    # the paper's protocol, as built: raw actions, running return kept, batch-wise advantages
    env = trainer.collector.envs[0]
    wrappers = []
    while hasattr(env, "env"):
        wrappers.append(type(env).__name__)
        env = env.env
    assert "ClipAction" not in wrappers
    norms = [e for e in trainer.collector.envs]
    assert len(norms) == 2
    assert not trainer.loss.normalize_advantage and trainer.batch_advantage_norm
    assert not trainer.loss.truncate and trainer.kl_to_clip.method == "reference"
    summary = trainer.run(progress=False)
    assert summary["protocol"] == "paper"
    table = rows(tmp_path / "metrics.csv")
    assert len(table) == 3
    assert {r["lr"] for r in table} == {"0.0003"}
    for r in table:
        assert r["eval_return"] not in ("", "nan")
    # the modern protocol anneals, and evaluates as SB3's EvalCallback: 5 episodes after
    # every 10th update, side by side; NaN on the rows between
    cfg = cfg_for("total_frames=5120", *SMALL)
    assert (cfg.eval.every, cfg.eval.episodes) == (10, 5)
    trainer = Trainer(cfg, tmp_path / "m")
    assert len(trainer.evaluator.envs) == 5
    trainer.run(progress=False)
    modern = rows(tmp_path / "m" / "metrics.csv")
    assert float(modern[0]["lr"]) > float(modern[-1]["lr"])
    evaluated = [int(r["iteration"]) for r in modern if r["eval_return"] not in ("", "nan")]
    assert evaluated == [10, 20]


@pytest.mark.parametrize("seeds", [1, 2])
def test_batched_evaluation_episodes_are_the_sequential_ones(tmp_path, seeds):
    """Three episodes side by side (per seed, with stacked seeds too) give each episode
    the return it has when played alone on one environment with the seed it is reset
    with (returns of a deterministic policy; the batched product may round differently
    in the last float32 digits)."""
    trainer = Trainer(cfg_for("env=hopper", "eval.episodes=3", "total_frames=256",
                              f"num_seeds={seeds}", *SMALL), tmp_path)  # fmt: skip
    batched = trainer.evaluator(7)
    spec, actor = trainer.spec, trainer.actor
    train_envs = [group[0] for group in trainer.env_groups]
    seeds = trainer.evaluator.seeds
    returns = []
    for k in range(3):
        one = Evaluator(spec, actor, train_envs, seeds=[s + k for s in seeds], episodes=1)
        # episode k of evaluation 7 is reset with seed + 7000 + k: the one-episode
        # evaluator's episode 0 with its seed shifted by k
        returns.append(one(7))
        one.close()
    for j in range(len(seeds)):
        assert batched[j] == pytest.approx(sum(r[j] for r in returns) / 3, rel=1e-4)
    trainer.collector.shutdown()


def test_halfcheetah_paper_log_std(tmp_path):
    trainer = Trainer(cfg_for("protocol=paper", "env=halfcheetah", "total_frames=256", *SMALL),
                      tmp_path)  # fmt: skip
    scale = [p for n, p in trainer.actor.named_parameters() if "scale" in n]
    assert len(scale) == 1 and torch.allclose(scale[0], torch.full_like(scale[0], -1.34))


def test_released_atari_variant_for_categorical_policies(tmp_path):
    cfg = cfg_for("env=cartpole", "algo=trgppo_paper", "algo.discrete_variant=released_atari",
                  "total_frames=768", *SMALL)  # fmt: skip
    trainer = Trainer(cfg, tmp_path)
    assert trainer.kl_to_clip.delta == 0.001 and not trainer.kl_to_clip.truncate
    assert trainer.anneal_bounds
    trainer.run(progress=False)
    # annealed with the remaining training: at the third of three batches 1 - 512/768
    assert trainer.kl_to_clip.anneal_factor == pytest.approx(1 / 3)
    text = Trainer(cfg_for("env=cartpole", "algo=trgppo_paper", "total_frames=256", *SMALL),
                   tmp_path / "t")  # fmt: skip
    assert text.kl_to_clip.delta == "auto" and text.kl_to_clip.truncate
    assert not text.anneal_bounds


def test_a_checkpoint_knows_its_run(tmp_path):
    """Issue 13: resume refuses another configuration by name; a new run never picks up an
    old checkpoint; broken checkpoint files give one line."""
    common = ["env=cartpole", "total_frames=768", *SMALL]
    Trainer(cfg_for(*common, "algo=trgppo"), tmp_path).run(progress=False)
    for override, name in (("algo=ppo", "algo.name"), ("total_frames=512", "total_frames"),
                           ("protocol=paper", "protocol."), ("seed=1", "seed")):  # fmt: skip
        with pytest.raises(ConfigError, match=re.escape(name)):
            Trainer(cfg_for(*common, "algo=trgppo", override, "resume=true"), tmp_path)
    with pytest.raises(ConfigError, match="earlier run"):
        Trainer(cfg_for(*common, "algo=trgppo"), tmp_path)
    assert len(rows(tmp_path / "metrics.csv")) == 3  # nothing was touched
    for content in (b"", b"not a checkpoint", (tmp_path / "checkpoint.pt").read_bytes()[:100]):
        (tmp_path / "checkpoint.pt").write_bytes(content)
        with pytest.raises(ConfigError, match="not a readable checkpoint"):
            Trainer(cfg_for(*common, "algo=trgppo", "resume=true"), tmp_path)
    torch.save({"weights": torch.zeros(2)}, tmp_path / "checkpoint.pt")
    with pytest.raises(ConfigError, match="not a checkpoint of this training app"):
        Trainer(cfg_for(*common, "algo=trgppo", "resume=true"), tmp_path)


def test_a_resume_runs_the_update_as_its_checkpoint_did(tmp_path):
    """A checkpoint records whether the update was compiled; a resume under the other mode
    is refused by name (the two round apart: the continuation would not be exact)."""
    from torchrl_trgppo.experiments.config import compile_step

    common = ["env=cartpole", "algo=trgppo", "total_frames=768", *SMALL]
    Trainer(cfg_for(*common, "stop_at_frames=256"), tmp_path).run(progress=False)
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["compiled"] is False
    compiled = cfg_for(*common, "resume=true", "compile=null")
    if compile_step(compiled):  # a machine where compile=null compiles TRGPPO's step
        with pytest.raises(ConfigError, match=r"a compiled update, .* by an eager one"):
            Trainer(compiled, tmp_path)
    Trainer(cfg_for(*common, "resume=true"), tmp_path).run(progress=False)  # eager: goes on


def test_a_missing_logger_extra_is_refused_with_the_settings(tmp_path):
    """logger=wandb (or tensorboard, mlflow) without its package stops before any
    environment is built, naming the package and the extra to install."""
    import importlib.util

    for backend in ("wandb", "tensorboard", "mlflow"):
        if importlib.util.find_spec(backend) is not None:
            continue
        overrides = [f"logger.backend={backend}"] if backend == "mlflow" else [f"logger={backend}"]
        with pytest.raises(ConfigError, match=rf"logger\.backend={backend} needs the {backend}"):
            Trainer(cfg_for("env=cartpole", *SMALL, *overrides), tmp_path / backend)
        assert not (tmp_path / backend / "metrics.csv").exists()


def test_the_hydra_record_keeps_every_segments_overrides(tmp_path):
    """.hydra/segments.yaml lists the first run's overrides and each resume's;
    overrides.yaml is the last segment's."""
    from omegaconf import OmegaConf

    common = ["env=cartpole", "algo=ppo", "total_frames=768", *SMALL]
    out = run_cli(tmp_path, *common, "stop_at_frames=256", timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    out = run_cli(tmp_path, *common, "resume=true", timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    segments = [list(s) for s in OmegaConf.load(tmp_path / ".hydra" / "segments.yaml")]
    assert len(segments) == 2
    assert "stop_at_frames=256" in segments[0] and "resume=true" not in segments[0]
    assert "resume=true" in segments[1]
    assert list(OmegaConf.load(tmp_path / ".hydra" / "overrides.yaml")) == segments[1]


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_sigint_and_sigterm_checkpoint_and_stop_cleanly(tmp_path, signum):
    overrides = ["env=hopper", "total_frames=20480", "checkpoint_every=10240", *SMALL]
    cmd = [sys.executable, str(ROOT / "examples" / "train.py"), *EAGER, f"hydra.run.dir={tmp_path}",
           *overrides]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    metrics = tmp_path / "metrics.csv"
    deadline = time.time() + 120
    while time.time() < deadline and not (metrics.exists() and len(rows(metrics)) >= 3):
        time.sleep(0.2)
    os.kill(proc.pid, signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, err.decode()[-2000:]  # a stopped run is not a success
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "stopped"
    written = len(rows(metrics))
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert saved["iteration"] == written < 80  # the checkpoint holds every written row
    assert "resume=true" in err.decode()
    out = run_cli(tmp_path, *overrides, "resume=true")
    assert out.returncode == 0, out.stderr[-2000:]
    assert [int(r["iteration"]) for r in rows(metrics)] == list(range(1, 81))


@pytest.mark.parametrize("paper", [False, True])
def test_stacked_normalization_is_the_wrappers_bit_for_bit(paper):
    """StackedNormalize (the collector's, from two environments on) gives the values
    BaselinesNormalize gives one environment at a time: two sets of statistics shared by
    two environments each, Hopper's frequent resets, both protocols' settings."""
    import numpy as np

    from torchrl_trgppo.experiments.envs import (
        EnvSpec,
        StackedNormalize,
        make_gym_env,
        normalization_state,
        share_normalization,
    )

    spec = EnvSpec(id="Hopper-v5", clip_action=not paper, reset_return_at_done=not paper)
    seeds = [3, 1003, 4, 1004]

    def envs():
        out = [make_gym_env(spec, s) for s in seeds]
        share_normalization(out[:2])
        share_normalization(out[2:])
        for env, s in zip(out, seeds):
            env.reset(seed=s)
        return out

    ref, mine = envs(), envs()
    stacked = StackedNormalize(mine)
    inner = [env.env for env in mine]  # below BaselinesNormalize (ClipAction stays)
    rng = np.random.default_rng(0)
    resets = 0
    for _batch in range(3):  # statistics gathered and written back per chunk, as per batch
        stacked.load()
        for _ in range(100):
            action = rng.uniform(-1.5, 1.5, (4, 3))
            want_obs, want_reward, want_first, done = [], [], [], []
            for env, a in zip(ref, action):
                o, r, term, trunc, _ = env.step(a)
                want_obs.append(o)
                want_reward.append(r)
                done.append(term or trunc)
                if term or trunc:
                    want_first.append(env.reset()[0])
            raw = [env.step(a)[:4] for env, a in zip(inner, action)]
            first = [env.reset()[0] for env, d in zip(inner, done) if d]
            resets += len(first)
            obs, reward, reset = stacked.step(
                np.stack([r[0] for r in raw]), np.array([r[1] for r in raw]), np.array(done),
                np.stack(first) if first else None,
            )  # fmt: skip
            assert np.array_equal(obs, np.stack(want_obs))
            assert np.array_equal(reward, np.array(want_reward))
            if first:
                assert np.array_equal(reset, np.stack(want_first))
        stacked.store()
        for a, b in zip(ref, mine):
            sa, sb = normalization_state(a), normalization_state(b)
            assert sa.keys() == sb.keys()
            assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert resets > 4  # the reset path ran


def test_one_run_per_folder(tmp_path):
    """A second process on a live run's folder is refused with one line naming the
    holder (exit 2, the folder untouched by it); the lock dies with its holder, so a
    killed run's folder takes the next run (its stale run.lock no obstacle)."""
    overrides = ["env=cartpole", "total_frames=10240000", *SMALL]
    cmd = [
        sys.executable,
        str(ROOT / "examples" / "train.py"),
        *EAGER,
        f"hydra.run.dir={tmp_path}",
        *overrides,
    ]
    first = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not (tmp_path / "metrics.csv").exists():
            time.sleep(0.2)
        assert (tmp_path / "run.lock").read_text().startswith(f"pid {first.pid} ")
        second = run_cli(tmp_path, *overrides)
        assert second.returncode == 2, second.stderr[-2000:]
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and f"in use by pid {first.pid}" in lines[0], lines
    finally:
        first.kill()
        first.wait()
    after = run_cli(tmp_path, *overrides[:1], "total_frames=512", *SMALL, "resume=false")
    assert after.returncode == 0, after.stderr[-2000:]


def test_a_plain_run_prints_no_dependency_warning(tmp_path):
    """HalfCheetah's XML (gymnasium's) makes MuJoCo warn of a deprecated compiler
    attribute at every environment built: dropped where gymnasium compiles the model;
    nothing else of a dependency warns in a plain run."""
    out = run_cli(tmp_path, "env=halfcheetah", "total_frames=256", *SMALL)
    assert out.returncode == 0, out.stderr[-2000:]
    text = out.stdout + out.stderr
    assert "settotalmass" not in text and "Warning" not in text and "WARNING" not in text, text


def test_a_run_folder_that_cannot_hold_the_run_is_refused_before_any_environment(tmp_path):
    """A run folder below a file, or with a folder where the run writes a file, is refused
    by name before anything is built or written."""
    from torchrl_trgppo.experiments.checkpoint import check_run_folder

    (tmp_path / "a_file").write_text("x")
    with pytest.raises(ConfigError, match=r"a_file is a file \(hydra\.run\.dir\)"):
        Trainer(cfg_for("env=cartpole", *SMALL), tmp_path / "a_file" / "run")
    for name in ("checkpoint.pt", "summary.json", "metrics.csv"):
        run = tmp_path / f"run_{name}"
        (run / name).mkdir(parents=True)
        with pytest.raises(ConfigError, match=rf"{re.escape(name)} is a folder where the run"):
            Trainer(cfg_for("env=cartpole", *SMALL), run)
        assert sorted(p.name for p in run.iterdir()) == [name]  # nothing written
    check_run_folder(tmp_path / "fresh" / "run")  # a new folder is made
    assert (tmp_path / "fresh" / "run").is_dir()


def test_an_unusable_inductor_cache_runs_eagerly_or_is_refused(tmp_path, monkeypatch):
    """compile: null with an inductor cache folder below a file runs eagerly with a
    warning line naming it; compile=true is refused by name."""
    import shutil

    from torchrl_trgppo.experiments.config import ConfigWarning, compile_step

    if shutil.which(os.environ.get("CXX", "g++")) is None or (
        torch.backends.cpu.get_cpu_capability() == "DEFAULT"
    ):
        pytest.skip("compile: null runs eagerly here whatever the cache (no compiler, or scalar)")
    blocker = tmp_path / "cache_is_a_file"
    blocker.write_text("x")
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(blocker / "inductor"))
    with pytest.warns(ConfigWarning, match="runs the update eagerly: the inductor cache"):
        compiled = compile_step(cfg_for("env=cartpole", "algo=trgppo", "compile=null"))
    assert compiled is False
    with pytest.raises(ConfigError, match=r"compile=true: the inductor cache folder .* is a file"):
        compile_step(cfg_for("env=cartpole", "algo=trgppo", "compile=true"))
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR")
    assert compile_step(cfg_for("env=cartpole", "algo=trgppo", "compile=null")) is True


def test_a_disk_full_mid_run_ends_in_one_line(tmp_path):
    """A write that fails mid-run (here a file-size limit, as a full disk fails it) ends
    the run with one line naming the path and the cause, exit status 1, no traceback."""
    import resource

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    cmd = [sys.executable, str(ROOT / "examples" / "train.py"), *EAGER,
           f"hydra.run.dir={tmp_path}", "env=cartpole", "total_frames=2048", *SMALL]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=180, cwd=ROOT,
                         preexec_fn=limit)  # fmt: skip
    assert out.returncode == 1, out.stderr[-2000:]
    assert "file system error:" in out.stderr and "Traceback" not in out.stderr
    assert "File too large" in out.stderr
