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
