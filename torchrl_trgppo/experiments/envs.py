"""Gymnasium environments with the preprocessing of OpenAI Baselines' PPO.

MuJoCo and classic-control tasks get Baselines' ``VecNormalize`` semantics (running
observation normalisation, reward scaling by the running std of the discounted return,
both clipped to +-10). Atari tasks (ale-py ships the
ROMs) get the usual DeepMind preprocessing: no-op reset, frame skip 4 with max-pooling,
84x84 grayscale, 4 stacked frames, rewards clipped to their sign.

Every environment reports the raw (unnormalised) running episode return in
``info["raw_return"]``, which the collectors store so that the logged returns are the
task's own.
"""

from __future__ import annotations

import contextlib
import math
import sys
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

__all__ = [
    "BaselinesNormalize",
    "EnvSpec",
    "FrozenStackedNormalize",
    "RawReturn",
    "StackedNormalize",
    "below_normalization",
    "episode_state",
    "frozen_normalization_view",
    "load_episode_state",
    "load_normalization_state",
    "make_gym_env",
    "normalization_state",
    "share_normalization",
    "without_settotalmass_warning",
]


@dataclass
class EnvSpec:
    """What a task is: its gymnasium id, family and the paper's return threshold."""

    id: str
    kind: str = "mujoco"  # mujoco | classic | atari
    threshold: float | None = None
    obs_norm: bool = True
    reward_norm: bool = True
    clip: float = 10.0
    # the paper's protocol sends the raw Gaussian action (the authors' run.py) ...
    clip_action: bool = True
    # ... and keeps Baselines' running return across episode ends (vec_normalize.py:49-56)
    reset_return_at_done: bool = True


class RawReturn(gym.Wrapper):
    """Puts the raw running episode return and length in ``info`` (before any scaling)."""

    def __init__(self, env):
        super().__init__(env)
        self._ret = 0.0
        self._len = 0

    def reset(self, **kwargs):
        self._ret, self._len = 0.0, 0
        obs, info = self.env.reset(**kwargs)
        info["raw_return"] = np.float64(0.0)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._ret += float(reward)
        self._len += 1
        info["raw_return"] = np.float64(self._ret)
        info["raw_length"] = self._len
        return obs, reward, terminated, truncated, info


class _RunningMeanStd:
    """Running mean and variance, updated one sample at a time (Chan et al.'s merge with
    a batch of one, as Baselines' ``RunningMeanStd`` with its initial count of 1e-4).

    A scalar statistic (the return's) is kept as Python floats: the same float64
    arithmetic as numpy's, without numpy's per-call cost on 0-d arrays."""

    def __init__(self, shape=()):
        if shape == ():
            self.mean, self.var = 0.0, 1.0
        else:
            self.mean = np.zeros(shape, np.float64)
            self.var = np.ones(shape, np.float64)
        self.count = 1e-4

    def update(self, x) -> None:
        delta = x - self.mean
        total = self.count + 1.0
        self.mean = self.mean + delta / total
        self.var = (self.var * self.count + delta * delta * self.count / total) / total
        self.count = total


class BaselinesNormalize(gym.Wrapper):
    """Baselines' ``VecNormalize`` for one environment.

    Observations are standardised by their running mean and std and clipped to
    ``+-clip``; rewards are divided by the running std of the discounted return and
    clipped. gymnasium's ``NormalizeObservation``/``NormalizeReward`` do the same but
    recompute batch moments of a single sample at every step, which costs more than the
    MuJoCo step itself.
    """

    def __init__(
        self,
        env,
        obs: bool = True,
        reward: bool = True,
        clip: float = 10.0,
        gamma: float = 0.99,
        epsilon: float = 1e-8,
        reset_return_at_done: bool = True,
    ):
        super().__init__(env)
        self.obs_rms = _RunningMeanStd(env.observation_space.shape) if obs else None
        self.ret_rms = _RunningMeanStd(()) if reward else None
        self.ret = 0.0
        self.clip, self.gamma, self.epsilon = clip, gamma, epsilon
        self.reset_return_at_done = reset_return_at_done
        # an evaluation copy reads the training statistics and must not move them
        self.update = True
        if obs:
            self.observation_space = gym.spaces.Box(
                -clip, clip, env.observation_space.shape, np.float64
            )

    def _obs(self, obs):
        if self.obs_rms is None:
            return obs
        if self.update:
            self.obs_rms.update(obs)
        out = (obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon)
        # np.clip's values (NaN stays NaN) at a third of its cost on a small array
        return np.minimum(np.maximum(out, -self.clip, out=out), self.clip, out=out)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        if self.reset_return_at_done:
            self.ret = 0.0
        return self._obs(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.ret_rms is not None and self.update:
            self.ret = self.ret * self.gamma + float(reward)
            self.ret_rms.update(self.ret)
            reward = float(reward) / math.sqrt(self.ret_rms.var + self.epsilon)
            # np.clip's value for a float (NaN stays NaN: max and min keep their first argument)
            reward = min(max(reward, -self.clip), self.clip)
            if (terminated or truncated) and self.reset_return_at_done:
                self.ret = 0.0
        return self._obs(obs), reward, terminated, truncated, info


class StackedNormalize:
    """:class:`BaselinesNormalize` of many environments at once, on their stacked arrays.

    A collector steps each environment below its ``BaselinesNormalize`` wrapper and
    normalises the stacked observations and rewards here: one numpy operation per step
    for all environments instead of a dozen per environment, which at ten environments
    is a fifth of the collection. The statistics are the wrappers' own (shared by
    :func:`share_normalization`, read by evaluations and checkpoints): :meth:`load`
    gathers them before a batch, :meth:`store` writes them back after it. The updates run
    in the wrappers' order (the environments of one set of statistics one after another,
    a step's observation before the reset's), so every value is the wrappers' bit for bit.

    Args:
        norms: the environments' ``BaselinesNormalize`` wrappers (statistics updated,
            one setting for all).
    """

    def __init__(self, norms: list[BaselinesNormalize]):
        first = norms[0]
        settings = {
            (n.obs_rms is None, n.ret_rms is None, n.clip, n.gamma, n.epsilon,
             n.reset_return_at_done, n.update)
            for n in norms
        }  # fmt: skip
        if len(settings) != 1 or not first.update:
            raise ValueError("StackedNormalize needs updating wrappers of one setting.")
        self.norms = norms
        self.clip, self.gamma, self.epsilon = first.clip, first.gamma, first.epsilon
        self.reset_return_at_done = first.reset_return_at_done
        self.with_obs, self.with_reward = first.obs_rms is not None, first.ret_rms is not None

    @staticmethod
    def _groups(stats: list) -> tuple[list, np.ndarray, list[np.ndarray]]:
        # the distinct statistics, each environment's one, and the environments by their
        # rank among those sharing one (no two of a rank share: one numpy update each)
        objs, group, rank, seen = [], [], [], {}
        for s in stats:
            if id(s) not in seen:
                seen[id(s)] = len(objs)
                objs.append(s)
            group.append(seen[id(s)])
            rank.append(sum(1 for g in group[:-1] if g == group[-1]))
        rank = np.asarray(rank)
        return objs, np.asarray(group), [np.flatnonzero(rank == r) for r in range(rank.max() + 1)]

    def load(self) -> None:
        """Gather the wrappers' statistics and running returns (before a batch)."""
        if self.with_obs:
            self.obs_objs, self.obs_group, self.obs_ranks = self._groups(
                [n.obs_rms for n in self.norms]
            )
            self.obs_mean = np.stack([o.mean for o in self.obs_objs])
            self.obs_var = np.stack([o.var for o in self.obs_objs])
            self.obs_count = np.array([o.count for o in self.obs_objs], np.float64)
            self.obs_solo = len(self.obs_objs) == len(self.norms)
        if self.with_reward:
            self.ret_objs, self.ret_group, self.ret_ranks = self._groups(
                [n.ret_rms for n in self.norms]
            )
            self.ret_mean = np.array([o.mean for o in self.ret_objs], np.float64)
            self.ret_var = np.array([o.var for o in self.ret_objs], np.float64)
            self.ret_count = np.array([o.count for o in self.ret_objs], np.float64)
            self.ret = np.array([n.ret for n in self.norms], np.float64)
            self.ret_solo = len(self.ret_objs) == len(self.norms)

    def store(self) -> None:
        """Write the statistics and running returns back into the wrappers (after a batch)."""
        if self.with_obs:
            for g, o in enumerate(self.obs_objs):
                o.mean, o.var = self.obs_mean[g].copy(), self.obs_var[g].copy()
                o.count = float(self.obs_count[g])
        if self.with_reward:
            for g, o in enumerate(self.ret_objs):
                o.mean, o.var = float(self.ret_mean[g]), float(self.ret_var[g])
                o.count = float(self.ret_count[g])
            for n, ret in zip(self.norms, self.ret):
                n.ret = float(ret)

    def _observations(self, idx, obs: np.ndarray) -> np.ndarray:
        # _RunningMeanStd.update and BaselinesNormalize._obs, row by row; idx None: every
        # environment, one statistics each (the default), without gathers
        g = slice(None) if idx is None else self.obs_group[idx]
        mean, var, count = self.obs_mean[g], self.obs_var[g], self.obs_count[g][:, None]
        delta = obs - mean
        total = count + 1.0
        mean = mean + delta / total
        var = (var * count + delta * delta * count / total) / total
        self.obs_mean[g], self.obs_var[g], self.obs_count[g] = mean, var, total[:, 0]
        out = (obs - mean) / np.sqrt(var + self.epsilon)
        return np.minimum(np.maximum(out, -self.clip, out=out), self.clip, out=out)

    def _rewards(self, idx, reward: np.ndarray) -> np.ndarray:
        # BaselinesNormalize.step's reward scaling, row by row (idx as above)
        g = slice(None) if idx is None else self.ret_group[idx]
        e = slice(None) if idx is None else idx
        ret = self.ret[e] * self.gamma + reward
        self.ret[e] = ret
        count = self.ret_count[g]
        delta = ret - self.ret_mean[g]
        total = count + 1.0
        self.ret_mean[g] = self.ret_mean[g] + delta / total
        var = (self.ret_var[g] * count + delta * delta * count / total) / total
        self.ret_var[g], self.ret_count[g] = var, total
        out = reward / np.sqrt(var + self.epsilon)
        return np.minimum(np.maximum(out, -self.clip, out=out), self.clip, out=out)

    def step(self, obs, reward, done, reset_obs):
        """The wrappers' outputs for one step of every environment: ``obs`` (stacked raw
        observations), ``reward`` and ``done`` (``[n]``), ``reset_obs`` (the raw first
        observations of the environments that were reset, in their order, or ``None``).
        Returns the normalised ``(obs, reward, reset_obs)``."""
        reward = np.asarray(reward, np.float64)
        finished = np.flatnonzero(done)
        if self.with_reward:
            if self.ret_solo:
                reward = self._rewards(None, reward)
            else:
                reward = reward.copy()
                for idx in self.ret_ranks:
                    reward[idx] = self._rewards(idx, reward[idx])
            if self.reset_return_at_done:
                self.ret[finished] = 0.0
        if not self.with_obs:
            return obs, reward, reset_obs
        obs = np.asarray(obs, np.float64)
        out_reset = None
        if self.obs_solo:
            obs = self._observations(None, obs)
            if len(finished):  # the reset's observation comes after the step's
                out_reset = self._observations(finished, np.asarray(reset_obs, np.float64))
            return obs, reward, out_reset
        obs = obs.copy()
        position = np.full(len(done), -1)
        position[finished] = np.arange(len(finished))
        if len(finished):
            reset_obs = np.asarray(reset_obs, np.float64)
            out_reset = np.empty_like(reset_obs)
        for idx in self.obs_ranks:
            obs[idx] = self._observations(idx, obs[idx])
            ridx = idx[done[idx]]
            if len(ridx):
                out_reset[position[ridx]] = self._observations(ridx, reset_obs[position[ridx]])
        return obs, reward, out_reset


class FrozenStackedNormalize:
    """The observation normalisation of :func:`frozen_normalization_view` environments
    (an evaluation's), for many at once: the statistics do not move during an evaluation,
    so :meth:`load` reads them once and every step is one operation on the stacked
    observations, with the wrappers' values.

    Args:
        norms: the environments' ``BaselinesNormalize`` wrappers (frozen views).
    """

    def __init__(self, norms: list[BaselinesNormalize]):
        if any(n.update for n in norms) or len({n.obs_rms is None for n in norms}) != 1:
            raise ValueError("FrozenStackedNormalize needs frozen views of one setting.")
        self.norms = norms
        self.clip, self.epsilon = norms[0].clip, norms[0].epsilon
        self.with_obs = norms[0].obs_rms is not None

    def load(self) -> None:
        """Read the training statistics of this moment (before an evaluation)."""
        if self.with_obs:
            self.mean = np.stack([n.obs_rms.mean for n in self.norms])
            self.std = np.sqrt(np.stack([n.obs_rms.var for n in self.norms]) + self.epsilon)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The normalised observations of the stacked raw ones (``BaselinesNormalize._obs``)."""
        if not self.with_obs:
            return obs
        out = (obs - self.mean) / self.std
        return np.minimum(np.maximum(out, -self.clip, out=out), self.clip, out=out)


def below_normalization(envs: list[gym.Env], frozen: bool = False):
    """How to step ``envs`` with their normalisation (and ``ClipAction``'s clip) done on
    the stacked arrays: ``(normalize, inner, action_bounds)``.

    From two environments on, where every one ends in an (updating, or with ``frozen`` a
    frozen-view) :class:`BaselinesNormalize`: ``normalize`` is a :class:`StackedNormalize`
    (a :class:`FrozenStackedNormalize`), ``inner`` the environments below the wrapper and
    below ``ClipAction`` where all have it, and ``action_bounds`` the ``(low, high)`` to
    clip all actions with at once (else ``None``). Otherwise ``(None, envs, None)``: at
    one environment numpy on one-row arrays costs more than the wrapper's Python floats
    (HalfCheetah rollouts, paired: 2 environments equal, 10 environments 123 -> 100 us
    per frame).
    """
    if len(envs) < 2 or not all(
        isinstance(env, BaselinesNormalize) and env.update != frozen for env in envs
    ):
        return None, envs, None
    normalize = FrozenStackedNormalize(envs) if frozen else StackedNormalize(envs)
    inner, bounds = [env.env for env in envs], None
    if all(isinstance(env, gym.wrappers.ClipAction) for env in inner):
        space = inner[0].env.action_space
        inner, bounds = [env.env for env in inner], (space.low, space.high)
    return normalize, inner, bounds


def share_normalization(envs: list[gym.Env]) -> None:
    """One set of running statistics for all ``envs``, as Baselines' ``VecNormalize``
    keeps one for its vector of environments (each keeps its own running return)."""
    norms = [_find(env, BaselinesNormalize) for env in envs]
    if not norms or norms[0] is None:
        return
    for norm in norms[1:]:
        norm.obs_rms, norm.ret_rms = norms[0].obs_rms, norms[0].ret_rms


def frozen_normalization_view(env: gym.Env, source: gym.Env) -> None:
    """Make ``env`` normalise observations with ``source``'s statistics, without updating
    them: an evaluation environment reads the training run's normalisation."""
    norm, src = _find(env, BaselinesNormalize), _find(source, BaselinesNormalize)
    if norm is None or src is None:
        return
    norm.update = False
    norm.obs_rms = src.obs_rms


class _SignReward(gym.RewardWrapper):
    def reward(self, reward):
        return float(np.sign(reward))


# gymnasium's half_cheetah.xml sets the compiler attribute settotalmass, which MuJoCo 3.3
# and later deprecate with a warning at every compile (each environment built, training
# and evaluation alike); the model is as specified and the fix belongs to gymnasium's XML
_SETTOTALMASS = "compiler attribute 'settotalmass' is deprecated"


@contextlib.contextmanager
def without_settotalmass_warning():
    """While gymnasium compiles a MuJoCo model: MuJoCo's ``settotalmass`` deprecation
    warning dropped (the fix belongs to gymnasium's XML), any other printed as MuJoCo
    prints it; nothing where MuJoCo is not installed."""
    try:
        import mujoco
    except ImportError:
        yield
        return

    previous = mujoco.get_mju_user_warning()

    def warn(message: str) -> None:
        if _SETTOTALMASS in message:
            return
        if previous is not None:
            previous(message)
        else:
            print(f"WARNING: {message}", file=sys.stderr)

    mujoco.set_mju_user_warning(warn)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def make_gym_env(spec: EnvSpec, seed: int) -> gym.Env:
    """Build one seeded gymnasium environment with Baselines' preprocessing."""
    if spec.kind == "atari":
        import ale_py

        gym.register_envs(ale_py)
        # frameskip happens in AtariPreprocessing (with max-pooling), not in ALE
        env = gym.make(
            spec.id, frameskip=1, repeat_action_probability=0.0, disable_env_checker=True
        )
        env = RawReturn(env)
        env = gym.wrappers.AtariPreprocessing(env, noop_max=30, frame_skip=4, screen_size=84)
        env = gym.wrappers.FrameStackObservation(env, 4)
        env = _SignReward(env)
    else:
        quiet = (
            without_settotalmass_warning() if spec.kind == "mujoco" else contextlib.nullcontext()
        )
        with quiet:
            env = gym.make(spec.id, disable_env_checker=True)
        env = RawReturn(env)
        if isinstance(env.action_space, gym.spaces.Box) and spec.clip_action:
            # the policy is an unbounded Gaussian, as in Baselines: the env sees it clipped
            env = gym.wrappers.ClipAction(env)
        if spec.obs_norm or spec.reward_norm:
            env = BaselinesNormalize(
                env,
                spec.obs_norm,
                spec.reward_norm,
                spec.clip,
                reset_return_at_done=spec.reset_return_at_done,
            )
    env.action_space.seed(seed)
    env.observation_space.seed(seed)
    return env


def _find(env, cls):
    while isinstance(env, gym.Wrapper):
        if isinstance(env, cls):
            return env
        env = env.env
    return None


def normalization_state(env: gym.Env) -> dict[str, torch.Tensor]:
    """The running statistics of the observation and reward normalisers, as tensors."""
    norm = _find(env, BaselinesNormalize)
    state = {}
    if norm is None:
        return state
    for name in ("obs_rms", "ret_rms"):
        rms = getattr(norm, name)
        if rms is not None:
            state[f"{name}_mean"] = torch.as_tensor(np.asarray(rms.mean, np.float64))
            state[f"{name}_var"] = torch.as_tensor(np.asarray(rms.var, np.float64))
            state[f"{name}_count"] = torch.tensor(float(rms.count), dtype=torch.float64)
    state["ret"] = torch.tensor(float(norm.ret), dtype=torch.float64)
    return state


def load_normalization_state(env: gym.Env, state: dict[str, torch.Tensor]) -> None:
    """Restore what :func:`normalization_state` saved."""
    norm = _find(env, BaselinesNormalize)
    if norm is None:
        return
    for name in ("obs_rms", "ret_rms"):
        rms = getattr(norm, name)
        if rms is not None and f"{name}_mean" in state:
            shape = np.shape(rms.mean)
            mean = state[f"{name}_mean"].numpy().reshape(shape).copy()
            var = state[f"{name}_var"].numpy().reshape(shape).copy()
            # a scalar statistic stays a Python float (see _RunningMeanStd)
            rms.mean, rms.var = (float(mean), float(var)) if shape == () else (mean, var)
            rms.count = float(state[f"{name}_count"])
    norm.ret = float(state.get("ret", torch.tensor(0.0)))


def episode_state(env: gym.Env) -> dict | None:
    """Everything an unfinished episode needs to go on exactly after a resume, as
    checkpointable data, or ``None`` for an environment this cannot capture.

    MuJoCo tasks: the simulator's full integration state (``mj_getState`` with
    ``mjSTATE_INTEGRATION``: time, positions, velocities, actuators, warm start); classic
    control: the task's ``state``; Atari: the emulator (ALE's ``cloneState`` with its
    random generator, serialised), the preprocessing's last two raw frames (max-pooled
    into the next observation), lives and game-over flag, and the frame stack; all: the
    environment's random generator (its next reset and no-op count), the time limit's
    step count, the running raw return and the normaliser's running discounted return.
    """
    import json

    u = env.unwrapped
    out: dict = {}
    if hasattr(u, "model") and hasattr(u, "data") and hasattr(u.data, "qpos"):
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(u.model, spec))
        mujoco.mj_getState(u.model, u.data, state, spec)
        out["mujoco"] = torch.from_numpy(state)
    elif hasattr(u, "ale"):
        out["atari"] = _atari_state(env)
    elif getattr(u, "state", None) is not None:
        out["state"] = torch.as_tensor(np.asarray(u.state, dtype=np.float64))
        out["steps_beyond_terminated"] = getattr(u, "steps_beyond_terminated", None)
    else:
        return None
    # 128-bit integers travel as text: weights_only loading takes plain data only
    out["np_random"] = json.dumps(u.np_random.bit_generator.state)
    limit = _find(env, gym.wrappers.TimeLimit)
    out["elapsed_steps"] = None if limit is None else limit._elapsed_steps
    raw = _find(env, RawReturn)
    out["raw_return"] = (raw._ret, raw._len)
    norm = _find(env, BaselinesNormalize)
    out["norm_ret"] = None if norm is None else float(norm.ret)
    return out


def load_episode_state(env: gym.Env, state: dict) -> None:
    """Put ``env`` back where :func:`episode_state` found it (after any reset)."""
    import json

    u = env.unwrapped
    if "mujoco" in state:
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        mujoco.mj_setState(u.model, u.data, state["mujoco"].numpy().copy(), spec)
        mujoco.mj_forward(u.model, u.data)
    elif "atari" in state:
        _load_atari_state(env, state["atari"])
    else:
        u.state = state["state"].numpy().copy()
        if state.get("steps_beyond_terminated", None) is not None or hasattr(
            u, "steps_beyond_terminated"
        ):
            u.steps_beyond_terminated = state["steps_beyond_terminated"]
    u.np_random.bit_generator.state = json.loads(state["np_random"])
    limit = _find(env, gym.wrappers.TimeLimit)
    if limit is not None and state["elapsed_steps"] is not None:
        limit._elapsed_steps = state["elapsed_steps"]
    raw = _find(env, RawReturn)
    raw._ret, raw._len = state["raw_return"]
    norm = _find(env, BaselinesNormalize)
    if norm is not None and state["norm_ret"] is not None:
        norm.ret = state["norm_ret"]


def _atari_state(env: gym.Env) -> dict:
    u = env.unwrapped
    out = {
        "ale": torch.frombuffer(bytearray(u.ale.cloneState(include_rng=True).serialize()),
                                dtype=torch.uint8),
    }  # fmt: skip
    prep = _find(env, gym.wrappers.AtariPreprocessing)
    if prep is not None:
        out["obs_buffer"] = [torch.from_numpy(np.array(b)) for b in prep.obs_buffer]
        out["lives"], out["game_over"] = int(prep.lives), bool(prep.game_over)
    stack = _find(env, gym.wrappers.FrameStackObservation)
    if stack is not None:
        out["obs_queue"] = [torch.from_numpy(np.array(f)) for f in stack.obs_queue]
    return out


def _load_atari_state(env: gym.Env, state: dict) -> None:
    import ale_py

    u = env.unwrapped
    u.ale.restoreState(ale_py.ALEState(state["ale"].numpy().tobytes()))
    prep = _find(env, gym.wrappers.AtariPreprocessing)
    if prep is not None:
        for buf, saved in zip(prep.obs_buffer, state["obs_buffer"]):
            buf[...] = saved.numpy()
        prep.lives, prep.game_over = state["lives"], state["game_over"]
    stack = _find(env, gym.wrappers.FrameStackObservation)
    if stack is not None:
        stack.obs_queue.clear()
        stack.obs_queue.extend(f.numpy().copy() for f in state["obs_queue"])
