"""Gymnasium's MuJoCo tasks stepped side by side, without gymnasium's Python per step.

A gymnasium ``-v5`` MuJoCo step is two MuJoCo calls on the environment's own ``model``
and ``data`` (``mj_step`` over the frame skip, then ``mj_rnePostConstraint``;
``gymnasium/envs/mujoco/mujoco_env.py``, ``_step_mujoco_simulation``), a few numpy lines
for the task's observation, reward and termination, and the ``TimeLimit`` and
:class:`~torchrl_trgppo.experiments.envs.RawReturn` wrappers' counters. On HalfCheetah
the physics is about 23 us of the 31 the whole chain costs, and the collector's loop
over the environments adds to the rest. :class:`StackedMujoco` makes the same two MuJoCo
calls on every environment's own model and data, so the physics is gymnasium's bit for
bit (the same library on the same state), and computes the tasks' observations, rewards,
terminations and the wrappers' counters once, on the stacked arrays, with gymnasium's
operations in gymnasium's order and dtypes: the values are equal to the last bit
(``tests/test_stacked_mujoco.py``, every supported task, with episode ends).

Written by hand because no kept library does it: EnvPool steps its own port of the tasks,
whose dynamics drift from gymnasium's (``benchmarks/README.md``, "EnvPool"), and
gymnasium's vector environments run the same per-environment Python step. Resets stay
gymnasium's (its reset noise and seeding, through the wrappers). Supported: HalfCheetah,
Hopper, Walker2d, Swimmer and InvertedPendulum (``-v5``); any other task, or a wrapper
chain other than :func:`~torchrl_trgppo.experiments.envs.make_gym_env`'s, keeps
gymnasium's own step (:func:`stacked_mujoco` returns ``None``).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from torchrl_trgppo.experiments.envs import RawReturn

__all__ = ["StackedMujoco", "stacked_mujoco"]


def _forward_velocity(before, after, dt):
    # (x_after - x_before) / dt, as the locomotion tasks' step computes it
    return (after[:, 0] - before[:, 0]) / dt


def _control_cost(env, actions):
    # self._ctrl_cost_weight * np.sum(np.square(action)), per row (float32 actions stay
    # float32 here, as gymnasium's scalar does under NumPy 2's promotion rules)
    return env._ctrl_cost_weight * np.sum(np.square(actions), axis=1)


def _runner(excluded: int):
    """HalfCheetah's step (``excluded=1``: the observation leaves out x) and Swimmer's
    (``2``: x and y; its reward reads the x of ``xy_velocity``): never terminated."""

    def step(env, before, qpos, qvel, actions, dt):
        x_velocity = _forward_velocity(before, qpos, dt)
        exclude = env._exclude_current_positions_from_observation
        position = qpos[:, excluded:] if exclude else qpos
        obs = np.concatenate((position, qvel), axis=1)
        reward = env._forward_reward_weight * x_velocity - _control_cost(env, actions)
        return obs, reward, np.zeros(len(qpos), bool)

    return step


def _between(low, x, high):
    return (low < x) & (x < high)


def _hopper_like(env, before, qpos, qvel, actions, dt, healthy):
    x_velocity = _forward_velocity(before, qpos, dt)
    position = qpos[:, 1:] if env._exclude_current_positions_from_observation else qpos
    obs = np.concatenate((position, np.clip(qvel, -10, 10)), axis=1)
    healthy_reward = healthy * env._healthy_reward
    rewards = env._forward_reward_weight * x_velocity + healthy_reward
    reward = rewards - _control_cost(env, actions)
    terminated = ~healthy & env._terminate_when_unhealthy
    return obs, reward, terminated


def _hopper(env, before, qpos, qvel, actions, dt):
    state = np.concatenate((qpos, qvel), axis=1)[:, 2:]  # state_vector()[2:]
    min_state, max_state = env._healthy_state_range
    min_z, max_z = env._healthy_z_range
    min_angle, max_angle = env._healthy_angle_range
    healthy = (
        np.all(_between(min_state, state, max_state), axis=1)
        & _between(min_z, qpos[:, 1], max_z)
        & _between(min_angle, qpos[:, 2], max_angle)
    )
    return _hopper_like(env, before, qpos, qvel, actions, dt, healthy)


def _walker2d(env, before, qpos, qvel, actions, dt):
    min_z, max_z = env._healthy_z_range
    min_angle, max_angle = env._healthy_angle_range
    healthy = _between(min_z, qpos[:, 1], max_z) & _between(min_angle, qpos[:, 2], max_angle)
    return _hopper_like(env, before, qpos, qvel, actions, dt, healthy)


def _inverted_pendulum(env, before, qpos, qvel, actions, dt):
    obs = np.concatenate((qpos, qvel), axis=1)
    terminated = ~np.isfinite(obs).all(axis=1) | (np.abs(obs[:, 1]) > 0.2)
    # reward = int(not terminated); RawReturn and the collector take it as a float
    return obs, (~terminated).astype(np.float64), terminated


# the tasks by gymnasium's module and class: the -v5 versions (gymnasium gives a task a
# new version whenever its step changes)
_TASKS = {
    ("gymnasium.envs.mujoco.half_cheetah_v5", "HalfCheetahEnv"): _runner(excluded=1),
    ("gymnasium.envs.mujoco.hopper_v5", "HopperEnv"): _hopper,
    ("gymnasium.envs.mujoco.walker2d_v5", "Walker2dEnv"): _walker2d,
    ("gymnasium.envs.mujoco.swimmer_v5", "SwimmerEnv"): _runner(excluded=2),
    ("gymnasium.envs.mujoco.inverted_pendulum_v5", "InvertedPendulumEnv"): _inverted_pendulum,
}


def _task_key(task) -> tuple[str, str]:
    return type(task).__module__, type(task).__name__


# the task attributes a step reads: environments that differ in one cannot share a step
_PARAMETERS = (
    "frame_skip",
    "_exclude_current_positions_from_observation",
    "_forward_reward_weight",
    "_ctrl_cost_weight",
    "_healthy_reward",
    "_terminate_when_unhealthy",
    "_healthy_state_range",
    "_healthy_z_range",
    "_healthy_angle_range",
)


def _chain(env):
    """``(raw_return, time_limit, task)`` for make_gym_env's chain below ClipAction, else None."""
    if type(env) is not RawReturn or type(env.env) is not gym.wrappers.TimeLimit:
        return None
    order = env.env.env
    if type(order) is not gym.wrappers.OrderEnforcing:
        return None
    task = order.env
    if isinstance(task, gym.Wrapper) or _task_key(task) not in _TASKS:
        return None
    if getattr(task, "render_mode", None) is not None or env.env._max_episode_steps is None:
        return None
    return env, env.env, task


def stacked_mujoco(envs: list[gym.Env]) -> StackedMujoco | None:
    """A :class:`StackedMujoco` over ``envs`` (each :class:`RawReturn` over gymnasium's
    ``TimeLimit`` and ``OrderEnforcing`` over one supported task, as
    :func:`~torchrl_trgppo.experiments.envs.make_gym_env` builds it below ``ClipAction``),
    or ``None`` where any is not, or where they are not the same task with the same
    settings."""
    chains = [_chain(env) for env in envs]
    if not chains or any(c is None for c in chains):
        return None
    tasks = [c[2] for c in chains]
    first = tasks[0]

    def settings(task):
        return (type(task), task.model.nu, task.model.nq, task.model.nv,
                *(getattr(task, name, None) for name in _PARAMETERS))  # fmt: skip

    if any(settings(task) != settings(first) for task in tasks[1:]):
        return None
    return StackedMujoco(envs, chains)


class StackedMujoco:
    """Steps ``envs`` (see :func:`stacked_mujoco`) with gymnasium's physics on each one's
    own ``model``/``data`` and the task's step on the stacked arrays.

    The counters of the ``TimeLimit`` and ``RawReturn`` wrappers are read by
    :meth:`load` and written back by :meth:`store` (the collector calls them around a
    batch, so checkpoints and ``episode_state`` see the wrappers' own); :meth:`reset`
    resets one environment through its wrappers and zeroes its counters here.
    """

    def __init__(self, envs: list[gym.Env], chains: list):
        import mujoco

        self.envs = envs
        self._raw = [c[0] for c in chains]
        self._limits = [c[1] for c in chains]
        tasks = [c[2] for c in chains]
        self._task = tasks[0]
        self._step_task = _TASKS[_task_key(self._task)]
        self._physics = [(t.model, t.data) for t in tasks]
        self._frame_skip = int(self._task.frame_skip)
        self._dt = np.array([t.dt for t in tasks])
        self._mj_step, self._rne = mujoco.mj_step, mujoco.mj_rnePostConstraint
        n, model = len(envs), self._task.model
        self._qpos = np.empty((n, model.nq))
        self._qvel = np.empty((n, model.nv))
        self._before = np.empty((n, model.nq))
        self._max_steps = np.array([lim._max_episode_steps for lim in self._limits])
        self.load()

    def load(self) -> None:
        """Read the wrappers' counters (elapsed steps, raw return and length)."""
        self._elapsed = np.array([lim._elapsed_steps for lim in self._limits])
        self._ret = np.array([raw._ret for raw in self._raw], dtype=np.float64)
        self._len = np.array([raw._len for raw in self._raw])

    def store(self) -> None:
        """Write the counters back into the wrappers."""
        for i, (lim, raw) in enumerate(zip(self._limits, self._raw)):
            lim._elapsed_steps = int(self._elapsed[i])
            raw._ret, raw._len = float(self._ret[i]), int(self._len[i])

    def reset(self, i: int, **kwargs):
        """Reset environment ``i`` through its wrappers; its first observation."""
        obs, _ = self.envs[i].reset(**kwargs)
        self._elapsed[i], self._ret[i], self._len[i] = 0, 0.0, 0
        return obs

    def step(self, actions: np.ndarray, active: np.ndarray | None = None):
        """Step every environment (or those where ``active``) with its row of ``actions``.

        Returns ``(observations, rewards, terminated, truncated, raw_returns)``, one row
        per environment as gymnasium's chain returns them (float64 observations and
        rewards, ``info["raw_return"]``); the rows of inactive environments are not
        meaningful and their counters do not move.
        """
        nu = self._task.model.nu
        if actions.shape != (len(self.envs), nu):
            raise ValueError(
                f"actions: expected shape {(len(self.envs), nu)} (environments, model.nu), "
                f"got {actions.shape}."
            )
        qpos, qvel, before = self._qpos, self._qvel, self._before
        mj_step, rne, skip = self._mj_step, self._rne, self._frame_skip
        for i, (model, data) in enumerate(self._physics):
            if active is not None and not active[i]:
                continue
            before[i] = data.qpos
            data.ctrl[:] = actions[i]
            mj_step(model, data, nstep=skip)
            rne(model, data)
            qpos[i] = data.qpos
            qvel[i] = data.qvel
        obs, reward, terminated = self._step_task(self._task, before, qpos, qvel, actions, self._dt)
        moved = slice(None) if active is None else active
        self._elapsed[moved] += 1
        self._ret[moved] += reward[moved]
        self._len[moved] += 1
        truncated = self._elapsed >= self._max_steps
        return obs, reward, terminated, truncated, self._ret.copy()
