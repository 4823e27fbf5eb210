"""Never silently wrong (issue 27, the app's part): typed settings refused at composition or
before any environment is built, a run tied to its rows, a diverged run is a failed run."""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException

from torchrl_trgppo.experiments import trainer as trainer_module
from torchrl_trgppo.experiments.cli import register_configs
from torchrl_trgppo.experiments.config import CONFIG_DIR, ConfigError, ConfigWarning, compile_step
from torchrl_trgppo.experiments.report import report
from torchrl_trgppo.experiments.trainer import Trainer

register_configs()

ROOT = Path(__file__).resolve().parents[1]
TINY = ["env=cartpole", "ppo.frames_per_batch=256", "ppo.minibatch_size=64", "ppo.epochs=2",
        "progress=false", "logger=none"]  # fmt: skip


# the suite's runs are eager: compile=null would compile each tiny run's step (10-40 s
# apiece); tests/test_step.py checks the compiled step against the eager one
EAGER = ["compile=false"]


def cfg_for(*overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose("config", overrides=[*EAGER, *overrides])


def run_cli(run_dir, *overrides, timeout=120):
    cmd = [sys.executable, str(ROOT / "examples" / "train.py"), *EAGER, f"hydra.run.dir={run_dir}",
           *overrides]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def strict(path):
    """``path`` read as strict JSON: NaN or Infinity fail."""

    def refuse(name):
        raise ValueError(f"{path} holds {name}, which is not JSON")

    return json.loads(Path(path).read_text(), parse_constant=refuse)


def folder_digest(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(Path(folder).rglob("*")) if p.is_file()}  # fmt: skip


# -- 1. typed settings ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides,key",
    [
        (["eval.every=1.5"], "eval.every"),
        (["ppo.lr=abc"], "ppo.lr"),
        (["algo.clip_epsilon=abc"], "algo.clip_epsilon"),
        (["stop_at_frames=abc"], "stop_at_frames"),
        (["env.threshold=abc"], "env.threshold"),
        (["seed=abc"], "seed"),
        (["total_frames=lots"], "total_frames"),
        (["resume=maybe"], "resume"),
        (["ppo.hidden=abc"], "ppo.hidden"),
        (["algo=ppo_penalty", "algo.beta=true"], "algo.beta"),
        (["ppo.gama=0.9"], "ppo.gama"),  # a typo, without Hydra's +
        (["algo=ppo", "algo.delta=0.1"], "algo.delta"),  # a TRGPPO setting on PPO
    ],
)
def test_a_wrong_type_or_unknown_key_is_refused_at_composition(overrides, key):
    with pytest.raises(ConfigCompositionException) as info:
        cfg_for(*overrides)
    chain, err = [], info.value
    while err is not None:
        chain.append(str(err))
        err = err.__cause__
    assert key in " ".join(chain)


def test_every_config_file_fills_its_schema():
    from omegaconf import OmegaConf

    from torchrl_trgppo.experiments import schema

    cfg = cfg_for("algo=ppo_penalty")
    assert OmegaConf.get_type(cfg) is schema.TrainConfig
    assert OmegaConf.get_type(cfg.algo) is schema.KLPenaltyAlgoConfig
    assert OmegaConf.get_type(cfg_for("algo=trgppo_paper").algo) is schema.TRGPPOAlgoConfig
    assert OmegaConf.get_type(cfg_for("algo=ppo_wide").algo) is schema.PPOAlgoConfig


def test_yes_and_no_are_booleans():
    cfg = cfg_for("protocol.time_limit_terminal=no", "protocol.clip_action=no")
    assert cfg.protocol.time_limit_terminal is False and cfg.protocol.clip_action is False
    assert cfg_for("protocol.time_limit_terminal=yes").protocol.time_limit_terminal is True


def test_a_key_added_with_plus_is_named_with_its_close_match(tmp_path):
    with pytest.raises(ConfigError, match=r"ppo\.gama is not a setting.*Did you mean ppo\.gamma"):
        Trainer(cfg_for("+ppo.gama=0.9"), tmp_path)
    with pytest.raises(ConfigError, match="foo is not a setting"):
        Trainer(cfg_for("+foo=1"), tmp_path)


@pytest.mark.parametrize(
    "overrides,message",
    [
        (["ppo.hidden=[-5]"], r"ppo\.hidden must be a non-empty list"),
        (["ppo.hidden=[]"], r"ppo\.hidden must be a non-empty list"),
        (["logger.backend=nonsense"], r"logger\.backend must be one of"),
        (["collector.num_workers=0"], r"collector\.num_workers must be an integer >= 1"),
        (["algo.delta=100"], r"algo\.delta=100 is above .* at most 10"),
        (["algo=trgppo_paper", "algo.delta=1"], r"algo\.delta=1 is above .*reference.* 0\.54"),
        (["ppo.max_grad_norm=inf"], r"ppo\.max_grad_norm must be a finite number > 0"),
        (["ppo.lr=inf"], r"ppo\.lr must be a finite number > 0"),
        (["protocol.log_std_init=nan"], r"protocol\.log_std_init must be a finite number"),
        (["eval.every=-1"], r"eval\.every must be an integer >= 0"),
    ],
)
def test_ranges_and_limits_are_checked_before_any_environment(tmp_path, monkeypatch, overrides,
                                                              message):  # fmt: skip
    def no_build(*args, **kwargs):
        raise AssertionError("the environments were built before the settings were checked")

    monkeypatch.setattr(trainer_module, "build", no_build)
    with pytest.raises(ConfigError, match=message):
        Trainer(cfg_for("env=hopper", *overrides), tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_the_delta_limit_depends_on_the_action_dimension(monkeypatch, tmp_path):
    # reference: delta / d <= 0.18, so delta = 1 is refused for Hopper (d = 3) and taken for
    # HalfCheetah (d = 6); discrete policies have no such limit
    from torchrl_trgppo.experiments.config import validate_config

    validate_config(cfg_for("env=halfcheetah", "algo=trgppo_paper", "algo.delta=1"))
    validate_config(cfg_for("env=cartpole", "algo.delta=100"))


def test_threads_above_the_cores_warn_with_the_cost():
    from torchrl_trgppo.experiments.config import validate_config

    with pytest.warns(ConfigWarning, match=r"threads=999 is more than the \d+ cores"):
        validate_config(cfg_for("threads=999"))


@pytest.mark.slow  # two processes of the CLI
def test_total_frames_off_the_batch_is_said_and_recorded(tmp_path):
    out = run_cli(tmp_path, *TINY, "total_frames=600")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "total_frames=600 is not a multiple of the batch" in out.stderr
    assert "trains 768 frames (3 batches)" in out.stderr
    summary = strict(tmp_path / "summary.json")
    planned = (summary["total_frames"], summary["frames_planned"], summary["frames"])
    assert planned == (600, 768, 768)
    assert summary["status"] == "complete"


# -- 2. a run is its rows ---------------------------------------------------------------------
def test_a_resume_refuses_rows_that_are_not_the_checkpoints(tmp_path):
    run, other = tmp_path / "run", tmp_path / "other"
    common = [*TINY, "total_frames=1024", "stop_at_frames=768"]
    for d in (run, other):
        assert Trainer(cfg_for(*common), d).run(progress=False)["status"] == "partial"
    record = torch.load(run / "checkpoint.pt", weights_only=True)
    assert record["rows"] == [{"file": "metrics.csv", "rows": 3,
                               "sha256": record["rows"][0]["sha256"]}]  # fmt: skip
    assert (
        len(record["run_id"]) == 32 and record["run_id"] == strict(run / "summary.json")["run_id"]
    )
    resume = [*TINY, "total_frames=1024", "resume=true"]

    def refused(folder, message):
        before = folder_digest(folder)
        with pytest.raises(ConfigError, match=message):
            Trainer(cfg_for(*resume), folder)
        assert folder_digest(folder) == before  # nothing touched

    alone = tmp_path / "alone"  # the checkpoint copied alone
    alone.mkdir()
    shutil.copy(run / "checkpoint.pt", alone)
    refused(alone, r"metrics\.csv is missing: the checkpoint .* stands on its first 3 rows")
    lines = (run / "metrics.csv").read_text().splitlines(keepends=True)
    (run / "metrics.csv").write_text("".join(lines[:2] + lines[3:]))  # a row deleted
    refused(run, r"metrics\.csv holds 2 rows, but the checkpoint")
    edited = lines[2].replace(lines[2].split(",")[2], "9999", 1)  # a row edited
    (run / "metrics.csv").write_text("".join([*lines[:2], edited, *lines[3:]]))
    refused(run, r"does not hold the rows the checkpoint was written after")
    (run / "metrics.csv").write_text("".join(lines))
    shutil.copy(other / "checkpoint.pt", run / "checkpoint.pt")  # another run's checkpoint
    refused(run, r"does not hold the rows")
    shutil.copy(other / "checkpoint.pt", run / "checkpoint.pt")
    shutil.copy(other / "metrics.csv", run / "metrics.csv")  # both of the other run: fine
    summary = Trainer(cfg_for(*resume), run).run(progress=False)
    assert summary["frames"] == 1024 and summary["status"] == "complete"
    assert summary["run_id"] == strict(other / "summary.json")["run_id"]


@pytest.mark.slow  # two processes of the CLI
def test_a_refused_resume_leaves_the_run_folder_and_its_hydra_record(tmp_path):
    out = run_cli(tmp_path, *TINY, "total_frames=512")
    assert out.returncode == 0, out.stderr[-2000:]
    assert (tmp_path / ".hydra" / "config.yaml").is_file()
    assert not list(tmp_path.glob("*.log"))  # the app prints; no log file
    before = folder_digest(tmp_path)
    out = run_cli(tmp_path, *TINY, "total_frames=512", "resume=true", "algo=ppo")
    assert out.returncode == 2 and "algo.name (checkpoint 'trgppo', now 'ppo')" in out.stderr
    assert folder_digest(tmp_path) == before


# -- 3. a diverged run is a failed run --------------------------------------------------------
def test_a_diverged_run_stops_fails_and_is_left_out_of_the_report(tmp_path):
    runs = tmp_path / "runs"
    bad = runs / "modern" / "cartpole" / "ppo" / "seed0"
    # Adam steps of 1e30 with no gradient clipping to speak of: the first update overflows
    out = run_cli(bad, *TINY, "algo=ppo", "total_frames=1280", "ppo.lr=1e30",
                  "ppo.max_grad_norm=1e30")  # fmt: skip
    assert out.returncode == 3, out.stderr[-2000:]
    assert "Training diverged at iteration 1 (seed 0): the loss (loss_objective) is not finite" in (
        out.stderr
    )
    summary = strict(bad / "summary.json")  # strict JSON: null, never NaN
    assert summary["status"] == "diverged" and not summary["complete"]
    assert summary["max_kl_mean"] is None and "iteration 1" in summary["diverged"]
    saved = torch.load(bad / "checkpoint.pt", weights_only=True)
    assert saved["iteration"] == 0  # the last finite state
    assert all(torch.isfinite(v).all() for v in saved["loss"].values() if v.is_floating_point())
    good = runs / "modern" / "cartpole" / "trgppo" / "seed0"
    Trainer(cfg_for(*TINY, "total_frames=512"), good).run(progress=False)
    found = report(runs, tmp_path / "out")
    assert [r["algo"] for r in found] == ["trgppo"]
    table = (tmp_path / "out" / "table.md").read_text()
    assert "Left out of these tables: 1 run(s) that diverged" in table
    assert "modern/cartpole/ppo/seed0" in table


def test_a_non_finite_parameter_is_named_with_its_seed(tmp_path):
    trainer = Trainer(cfg_for(*TINY, "total_frames=512", "num_seeds=2"), tmp_path)
    data = trainer.prepare(trainer.seed_major(next(iter(trainer.collector))))
    losses, grad_norm = trainer.update(data)
    assert trainer.check_finite(data, losses, grad_norm) is None
    name, p = next(iter(trainer.loss.named_parameters()))
    with torch.no_grad():
        p[1].reshape(-1)[0] = math.inf
    line = trainer.check_finite(data, losses, grad_norm)
    assert line == (f"Training diverged at iteration 0 (seed 1): the parameter {name} is not "
                    f"finite.")  # fmt: skip
    trainer.collector.shutdown()


def test_compile_is_refused_by_name_where_it_fails(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match=r"compile=true cannot compile algo=ppo_penalty.*beta"):
        Trainer(cfg_for("algo=ppo_penalty", "compile=true"), tmp_path)
    with pytest.raises(ConfigError, match=r"compile=true is for the TRGPPO .*algo=ppo's"):
        Trainer(cfg_for("algo=ppo", "compile=true"), tmp_path)
    monkeypatch.setenv("CXX", "no-such-compiler")
    with pytest.raises(ConfigError, match=r"compile=true needs a C\+\+ compiler.*no-such-compiler"):
        Trainer(cfg_for("compile=true"), tmp_path)


def test_compile_null_compiles_the_trgppo_step_where_it_works(monkeypatch):
    """The default: the TRGPPO algorithms' step compiles, the baselines' runs eagerly, and
    none compiles on a machine without a C++ compiler; compile=false is eager everywhere."""
    with_compiler = shutil.which("g++") is not None
    for algo in ("trgppo", "trgppo_paper", "trgppo_isotropic"):
        assert compile_step(cfg_for(f"algo={algo}", "compile=null")) is with_compiler
        assert compile_step(cfg_for(f"algo={algo}", "compile=false")) is False
    for algo in ("ppo", "ppo_entropy", "ppo_penalty"):
        assert compile_step(cfg_for(f"algo={algo}", "compile=null")) is False
    monkeypatch.setenv("CXX", "no-such-compiler")
    assert compile_step(cfg_for("algo=trgppo", "compile=null")) is False


@pytest.mark.slow
@pytest.mark.compile
@pytest.mark.parametrize("extra", [["env=hopper"], ["env=cartpole", "num_seeds=2"]])
def test_compiled_training_runs_without_graph_breaks(tmp_path, extra):
    """compile=true trains TRGPPO with one graph per minibatch step (seed-stacked too):
    the loss reads its stored bounds without a host read and the value clip is a number."""
    import torch._dynamo as dynamo

    dynamo.reset()
    dynamo.utils.counters.clear()
    cfg = cfg_for(*extra, *TINY[1:], "total_frames=512", "compile=true", "eval.every=0")
    summary = Trainer(cfg, tmp_path).run(progress=False)
    summary = summary if isinstance(summary, dict) else summary[0]
    assert summary["status"] == "complete"
    assert sum(dynamo.utils.counters["graph_break"].values()) == 0
