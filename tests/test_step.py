"""The update's minibatch step: one compiled graph computes the eager step."""

from __future__ import annotations

import copy
import os
import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir

from torchrl_trgppo.experiments.cli import register_configs
from torchrl_trgppo.experiments.config import CONFIG_DIR
from torchrl_trgppo.experiments.step import MinibatchStep, clipped_per_seed
from torchrl_trgppo.experiments.trainer import Trainer

register_configs()  # configs/' schema in Hydra's ConfigStore, as the app has it

SMALL = ["ppo.frames_per_batch=256", "ppo.minibatch_size=64", "ppo.epochs=2", "progress=false",
         "logger=none", "eval.every=0", "total_frames=512", "compile=false"]  # fmt: skip


def trainer_for(tmp_path, *overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return Trainer(compose("config", overrides=[*SMALL, *overrides]), tmp_path)


def test_clipping_out_of_place_is_clip_grad_norm_for_one_seed():
    torch.manual_seed(0)
    grads = [torch.randn(1, 4, 5), torch.randn(1, 1, 5) * 3]
    params = [torch.nn.Parameter(torch.zeros_like(g)) for g in grads]
    for p, g in zip(params, grads):
        p.grad = g.clone()
    norm = torch.nn.utils.clip_grad_norm_(params, 0.5, foreach=True)
    total, scaled = clipped_per_seed(grads, 0.5, 1)
    torch.testing.assert_close(total, norm.reshape(1))
    for p, s in zip(params, scaled):
        torch.testing.assert_close(p.grad, s)


@pytest.mark.compile
@pytest.mark.parametrize(
    ("extra", "norms"),
    # the default (one seed) in the main suite; stacked seeds and a second compiled step
    # with another clipping norm, two compilations of about half a minute, with the slow
    # tests
    [
        (["env=hopper"], (0.5,)),
        pytest.param(["env=cartpole", "num_seeds=2"], (0.5, 1e-3), marks=pytest.mark.slow),
    ],
)
def test_the_compiled_step_is_the_eager_step(tmp_path, extra, norms):
    """From the same parameters and Adam state, a run of compiled steps (an annealed
    learning rate included, so a tensor, not a recompilation) ends where the eager steps
    end, to float32 rounding (inductor fuses the arithmetic)."""
    trainer = trainer_for(tmp_path, *extra)
    n = trainer.num_seeds
    data = trainer.prepare(trainer.seed_major(next(iter(trainer.collector))))
    trainer.collector.shutdown()
    inputs = trainer.loss_inputs(data)
    steps = {}
    # a second compiled step with another clipping norm, built in the same process: its
    # graph is its own (step_guards drops the guards that would tell the two apart)
    for compiled, max_norm in [(c, m) for m in norms for c in (False, True)]:
        loss = copy.deepcopy(trainer.loss)
        optim = torch.optim.Adam(loss.parameters(), lr=3e-4, eps=1e-5, fused=True)
        steps[compiled, max_norm] = MinibatchStep(loss, optim, n, max_norm, compile=compiled)
    for i in range(6):
        minibatch = inputs[:, 64 * (i % 4) : 64 * (i % 4 + 1)]
        outs = {}
        for key, step in steps.items():
            step.optim.param_groups[0]["lr"] = 3e-4 * (1 - i / 6)
            outs[key] = step(minibatch)
        for max_norm in norms:
            (eager, eager_norm), (graph, graph_norm) = outs[False, max_norm], outs[True, max_norm]
            assert eager.keys() == graph.keys() >= {"loss_objective", "loss_critic",
                                                    "clip_fraction"}  # fmt: skip
            for k in eager:
                assert eager[k].shape == graph[k].shape == (n,)
                torch.testing.assert_close(graph[k], eager[k], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(graph_norm, eager_norm, rtol=1e-5, atol=1e-6)
    for max_norm in norms:
        eager, graph = steps[False, max_norm], steps[True, max_norm]
        for a, b in zip(eager.params, graph.params):
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
        for a, b in zip(eager.params, graph.params):  # the same Adam state
            sa, sb = eager.optim.state[a], graph.optim.state[b]
            assert float(sa["step"]) == float(sb["step"]) == 6
            torch.testing.assert_close(sb["exp_avg_sq"], sa["exp_avg_sq"], rtol=1e-4, atol=1e-10)
    if len(norms) > 1:  # the two norms trained apart (the second graph clips at its own)
        first, second = (steps[True, m].params for m in norms)
        assert max((a - b).abs().max() for a, b in zip(first, second)) > 1e-5


@pytest.mark.slow  # two processes, ~15 s
def test_the_loss_inputs_come_in_one_order_whatever_the_hash_seed(tmp_path):
    """TorchRL's ``in_keys`` is ordered by Python's string hashing, which changes with
    every process; the minibatch's entries, which the compiled graph takes in their
    order (and inductor's on-disk cache keys on), do not."""
    script = (
        "import sys\n"
        "from hydra import compose, initialize_config_dir\n"
        "from torchrl_trgppo.experiments.cli import register_configs\n"
        "from torchrl_trgppo.experiments.config import CONFIG_DIR\n"
        "from torchrl_trgppo.experiments.trainer import Trainer\n"
        "register_configs()\n"
        "with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):\n"
        f"    cfg = compose('config', overrides={[*SMALL, 'env=hopper']!r})\n"
        "trainer = Trainer(cfg, sys.argv[1])\n"
        "data = trainer.prepare(trainer.seed_major(next(iter(trainer.collector))))\n"
        "print('IN_KEYS', list(trainer.loss.in_keys))\n"
        "print('LOSS_INPUTS', list(trainer.loss_inputs(data).keys(True, True)))\n"
    )
    out = {}
    for seed in ("1", "2"):  # two seeds under which TorchRL's orders differ
        env = {**os.environ, "PYTHONHASHSEED": seed}
        run = subprocess.run([sys.executable, "-c", script, str(tmp_path / seed)], env=env,
                             capture_output=True, text=True, check=True)  # fmt: skip
        lines = [line.split(" ", 1) for line in run.stdout.splitlines()]
        out[seed] = {k: v for k, *v in lines if k in ("IN_KEYS", "LOSS_INPUTS")}
    assert len({str(o["IN_KEYS"]) for o in out.values()}) > 1  # TorchRL's order moves ...
    assert len({str(o["LOSS_INPUTS"]) for o in out.values()}) == 1  # ... the minibatch's not


def test_compile_needs_one_adam_group():
    net = torch.nn.Linear(2, 2)
    with pytest.raises(TypeError, match=r"compile=true steps a torch\.optim\.Adam"):
        MinibatchStep(net, torch.optim.SGD(net.parameters(), lr=0.1), 1, 0.5, compile=True)


def test_inductor_cache_per_capability(monkeypatch):
    from torchrl_trgppo.experiments.step import inductor_cache_per_capability

    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    folder = inductor_cache_per_capability()
    assert inductor_cache_per_capability() == folder  # called again: the same folder
    capability = torch.backends.cpu.get_cpu_capability().lower()
    assert folder.endswith(f"_{capability}") and "torchinductor_" in folder
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == folder
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())  # as torch._dynamo sets it
    assert inductor_cache_per_capability() == folder
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", "/somewhere/else")
    assert inductor_cache_per_capability() is None  # the user's folder stays
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == "/somewhere/else"
