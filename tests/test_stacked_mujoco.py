"""StackedMujoco is gymnasium's step, bit for bit, for every task it takes."""

import gymnasium as gym
import numpy as np
import pytest

from torchrl_trgppo.experiments.envs import EnvSpec, episode_state, make_gym_env
from torchrl_trgppo.experiments.stacked_mujoco import stacked_mujoco

TASKS = ["HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "Swimmer-v5", "InvertedPendulum-v5"]


def below_clip(env):
    """make_gym_env's chain below BaselinesNormalize and ClipAction (RawReturn on top)."""
    while not type(env).__name__ == "RawReturn":
        env = env.env
    return env


def twins(task, n, seed=0):
    spec = EnvSpec(task)
    make = [[below_clip(make_gym_env(spec, seed + i)) for i in range(n)] for _ in range(2)]
    for envs in make:
        for i, env in enumerate(envs):
            env.reset(seed=seed + i)
    return make


@pytest.mark.parametrize("task", TASKS)
def test_the_stacked_step_is_gymnasiums_to_the_bit(task):
    n, steps = 3, 1100  # past HalfCheetah's and Swimmer's 1000-step time limit
    reference, envs = twins(task, n)
    physics = stacked_mujoco(envs)
    assert physics is not None
    rng = np.random.default_rng(0)
    low, high = envs[0].action_space.low, envs[0].action_space.high
    ends = 0
    for t in range(steps):
        # actions beyond the bounds too (the paper protocol sends them unclipped)
        actions = rng.normal(size=(n, *low.shape)).astype(np.float32) * (high - low)
        # some environments sit a step out, as finished evaluation episodes do
        active = rng.random(n) < 0.8 if t % 7 == 0 else None
        obs, reward, terminated, truncated, ret = physics.step(actions, active)
        for i, env in enumerate(reference):
            if active is not None and not active[i]:
                continue
            o, r, term, trunc, info = env.step(actions[i])
            assert np.array_equal(obs[i], o), (t, i)
            assert obs[i].dtype == o.dtype
            assert reward[i] == r and terminated[i] == term and truncated[i] == trunc, (t, i)
            assert ret[i] == info["raw_return"]
            if term or trunc:
                ends += 1
                assert np.array_equal(physics.reset(i, seed=1000 + t), env.reset(seed=1000 + t)[0])
    physics.store()
    for a, b in zip(reference, envs):
        sa, sb = episode_state(a), episode_state(b)
        assert sa["mujoco"].equal(sb["mujoco"])
        # mj_rnePostConstraint's outputs too (the contact forces some tasks observe)
        da, db = a.unwrapped.data, b.unwrapped.data
        assert np.array_equal(da.cfrc_ext, db.cfrc_ext) and np.array_equal(da.cacc, db.cacc)
        assert (sa["elapsed_steps"], sa["raw_return"]) == (sb["elapsed_steps"], sb["raw_return"])
    assert ends > 0  # the episodes' ends and their resets are in the comparison


def test_load_reads_the_wrappers_counters():
    reference, envs = twins("Hopper-v5", 2)
    for _ in range(5):
        for env in envs:
            env.step(np.zeros(3, np.float32))
    physics = stacked_mujoco(envs)  # built (and loaded) after the wrappers' five steps
    for _ in range(5):
        for env in reference:
            env.step(np.zeros(3, np.float32))
    _, _, _, _, ret = physics.step(np.zeros((2, 3), np.float32))
    for i, env in enumerate(reference):
        _, _, _, _, info = env.step(np.zeros(3, np.float32))
        assert ret[i] == info["raw_return"]
    physics.store()
    assert (
        [e.env._elapsed_steps for e in envs] == [e.env._elapsed_steps for e in reference] == [6, 6]
    )


def test_other_tasks_and_chains_keep_gymnasiums_step():
    reacher = [below_clip(make_gym_env(EnvSpec("Reacher-v5"), i)) for i in range(2)]
    assert stacked_mujoco(reacher) is None
    cheetah = [below_clip(make_gym_env(EnvSpec("HalfCheetah-v5"), i)) for i in range(2)]
    assert stacked_mujoco(cheetah) is not None
    # a wrapper of the user's in the chain, or a task's setting that differs
    assert stacked_mujoco([cheetah[0], gym.wrappers.ClipAction(cheetah[1])]) is None
    cheetah[1].unwrapped._ctrl_cost_weight = 0.2
    assert stacked_mujoco(cheetah) is None
    assert stacked_mujoco([]) is None


def test_wrong_action_shape_names_the_argument():
    _, envs = twins("HalfCheetah-v5", 2)
    physics = stacked_mujoco(envs)
    with pytest.raises(ValueError, match="actions"):
        physics.step(np.zeros((2, 5), np.float32))


@pytest.mark.parametrize(("task", "paper"), [("Hopper-v5", False), ("HalfCheetah-v5", True)])
def test_collector_and_evaluator_are_gymnasiums_bit_for_bit(task, paper):
    """Whole rollouts (2 seeds x 2 environments with shared statistics, both protocols'
    settings) and evaluation returns with StackedMujoco equal gymnasium's own step's."""
    import torch

    from torchrl_trgppo.experiments.collector import GymCollector
    from torchrl_trgppo.experiments.envs import normalization_state, share_normalization
    from torchrl_trgppo.experiments.evaluate import Evaluator
    from torchrl_trgppo.experiments.models import build_seed_actor_critic

    spec = EnvSpec(task, clip_action=not paper, reset_return_at_done=not paper)
    probe = make_gym_env(spec, 0)
    out = {}
    for stacked in (True, False):
        actor, _, gens = build_seed_actor_critic([0, 1], probe.observation_space.shape,
                                                 probe.action_space)  # fmt: skip
        # 2 batches of 600 steps per environment: past HalfCheetah's 1000-step limit
        coll = GymCollector([lambda i=i: make_gym_env(spec, i) for i in range(4)], actor, 2400,
                            num_seeds=2, generators=gens, stacked_step=stacked)  # fmt: skip
        assert (coll.physics is not None) == stacked
        share_normalization(coll.envs[:2])
        share_normalization(coll.envs[2:])
        batches = [coll.rollout() for _ in range(2)]
        evaluator = Evaluator(spec, actor, coll.envs[::2], [0, 1], episodes=2)
        if not stacked:
            evaluator.physics = None
        returns = [evaluator(i) for i in range(2)]
        states = [(episode_state(e), normalization_state(e)) for e in coll.envs]
        out[stacked] = batches, returns, states
    (b1, r1, s1), (b2, r2, s2) = out[True], out[False]
    assert int(sum(b["next", "done"].sum() for b in b1)) > 0  # episode ends in the batches
    for x, y in zip(b1, b2):
        assert set(x.keys(True, True)) == set(y.keys(True, True))
        for key in x.keys(True, True):
            assert torch.equal(x[key], y[key]), key
    assert r1 == r2
    for (ea, na), (eb, nb) in zip(s1, s2):
        assert ea["mujoco"].equal(eb["mujoco"]) and ea["raw_return"] == eb["raw_return"]
        assert ea["elapsed_steps"] == eb["elapsed_steps"] and ea["norm_ret"] == eb["norm_ret"]
        assert all(torch.equal(na[k], nb[k]) for k in na)
