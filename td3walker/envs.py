"""Environments: ``make_env`` and the paper's training-only wrappers.

The paper's improvements are about a task's *failure*: BipedalWalker's fall and
LunarLander's crash each end the episode with -100. td3walker reads failure and success from
the env's own state, never from the reward, for the tasks it knows (``OUTCOMES``): a walker
falls (its hull touches the ground, or it leaves the course backwards) or reaches the end of
the course; a lander crashes (a body other than its legs touches the moon, or it flies off
the screen) or comes to rest (its body sleeps). Every env td3walker builds is wrapped in
``EpisodeOutcome``, which reports on each step ``info["fell"]`` (the failure),
``info["reached_goal"]`` (the success) and ``info["true_reward"]`` (gymnasium's own reward,
before any training wrapper changed it). The training wrappers sit on top:

- ``TrainingReward``: the -100 a failure earns becomes ``fall_reward`` (the paper: -1).
- ``TerminalOnFallOnly``: only a failure is terminal; a success ends the episode as
  truncated, so the TD target bootstraps as it does at the time limit.
- ``TimeOutTerminal``: the paper's default TD3 instead, where a time-out is terminal too (its
  *done*; gymnasium itself, and so td3walker by default, bootstraps a time-out). Any task.

On other tasks they do not apply, and asking for them is an error.

Every BipedalWalker env is also wrapped in ``FreshWorldEachEpisode``: each reset builds a new
Box2D world, so an episode depends on its seed and actions only, not on the episodes played
before it in the same env (see the class).

Evaluation always uses ``make_env(env_id)`` without the training wrappers. Nothing here knows about JAX.
"""

from __future__ import annotations

import Box2D
import gymnasium as gym
import numpy as np
from gymnasium.envs.box2d.bipedal_walker import TERRAIN_GRASS, TERRAIN_LENGTH, TERRAIN_STEP, BipedalWalker
from gymnasium.envs.box2d.lunar_lander import LunarLander

from td3walker.config import GYMNASIUM_FALL_REWARD
from td3walker.errors import EnvError

GOAL_X = (TERRAIN_LENGTH - TERRAIN_GRASS) * TERRAIN_STEP  # where gymnasium ends a successful run


def is_bipedal_walker(env: gym.Env) -> bool:
    return isinstance(env.unwrapped, BipedalWalker)


def walker_outcome(walker: BipedalWalker, obs) -> tuple[bool, bool]:
    """(fell, reached the goal): gymnasium's own tests, from the walker's state."""
    x = walker.hull.position[0]
    fell = bool(walker.game_over or x < 0)
    return fell, bool(not fell and x > GOAL_X)


def lander_outcome(lander: LunarLander, obs) -> tuple[bool, bool]:
    """(crashed, landed at rest): gymnasium's own tests, from the lander's state (a body at rest
    ends the episode as a landing, even after a touch of its hull)."""
    landed = not lander.lander.awake
    return bool(not landed and (lander.game_over or abs(obs[0]) >= 1.0)), bool(landed)


# the tasks whose failure and success td3walker reads: (their env class, the reader, the names of the two)
OUTCOMES = ((BipedalWalker, walker_outcome, ("falls", "goals")),
            (LunarLander, lander_outcome, ("crashes", "landings")))


def outcome_reader(env: gym.Env):
    """(reader, names) for a task td3walker knows the failure and success of, else None."""
    for kind, reader, names in OUTCOMES:
        if isinstance(env.unwrapped, kind):
            return reader, names
    return None


class FreshWorldEachEpisode(gym.Wrapper):
    """Builds a new Box2D world at each reset.

    gymnasium's BipedalWalker keeps one world for the env's life and only destroys and re-adds
    its bodies at reset. The world's contact and broad-phase bookkeeping then depends on the
    episodes before, and the same seed and actions can give another trajectory (tests/test_envs.py).
    With a new world each episode, a resumed run rebuilds its unfinished episode exactly, and
    an evaluation episode scores the same whichever episodes ran before it.
    """

    def reset(self, **kwargs):
        walker = self.env.unwrapped
        walker._destroy()  # its bodies leave the old world before that world is dropped
        walker.world = Box2D.b2World()
        return self.env.reset(**kwargs)


class EpisodeOutcome(gym.Wrapper):
    """Says, on each step, whether the task failed (``fell``) or succeeded (``reached_goal``),
    read from the env's state (``OUTCOMES``), and the true reward. Tasks td3walker does not know
    never fail or succeed."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        known = outcome_reader(env)
        self._read = known[0] if known else None

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        fell, reached_goal = self._read(self.env.unwrapped, obs) if self._read else (False, False)
        info = dict(info, fell=fell, reached_goal=reached_goal, true_reward=float(reward))
        return obs, reward, terminated, truncated, info


class TrainingReward(gym.Wrapper):
    """A failing step earns ``fall_reward`` instead of gymnasium's -100."""

    def __init__(self, env: gym.Env, fall_reward: float):
        super().__init__(env)
        self.fall_reward = float(fall_reward)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, self.fall_reward if info["fell"] else reward, terminated, truncated, info


class TimeOutTerminal(gym.Wrapper):
    """A time-out is terminal too, as *done* was in the paper's default TD3 (and in gym before
    gymnasium split it into terminated and truncated): the TD target does not bootstrap there."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if truncated and not terminated:
            terminated, truncated = True, False
        return obs, reward, terminated, truncated, info


class TerminalOnFallOnly(gym.Wrapper):
    """Only a failure is terminal; any other end of an episode becomes truncated."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated and not info["fell"]:
            terminated, truncated = False, True
        return obs, reward, terminated, truncated, info


def make_env(env_id: str, *, fall_reward: float = GYMNASIUM_FALL_REWARD, terminal_on_fall_only: bool = False,
             timeout_terminal: bool = False, render_mode: str | None = None) -> gym.Env:
    """Build a gymnasium env; with the defaults it is the unmodified task (true reward)."""
    if not isinstance(env_id, str) or env_id.count(":") > 1:
        raise EnvError(f"unknown or unusable env id {env_id!r}: expected a registered id, or module:EnvId")
    try:
        env = gym.make(env_id, render_mode=render_mode)
    except (gym.error.Error, ImportError, ValueError) as exc:  # ImportError: 'module:Env' ids import their module
        raise EnvError(f"unknown or unusable env id '{env_id}': {exc}") from None
    if not isinstance(env.action_space, gym.spaces.Box) or not isinstance(env.observation_space, gym.spaces.Box) \
            or len(env.observation_space.shape) != 1:
        env.close()
        raise EnvError(f"env '{env_id}' needs continuous (Box) actions and flat Box observations for TD3")
    modified = fall_reward != GYMNASIUM_FALL_REWARD or terminal_on_fall_only
    if modified and outcome_reader(env) is None:
        env.close()
        raise EnvError(f"env.fall_reward and env.terminal_on_fall_only need a task whose failure td3walker knows "
                       f"(BipedalWalker's fall, LunarLander's crash), not '{env_id}': train it with --preset td3, "
                       f"plain TD3")
    if is_bipedal_walker(env):
        env = FreshWorldEachEpisode(env)
    env = EpisodeOutcome(env)
    if fall_reward != GYMNASIUM_FALL_REWARD:
        env = TrainingReward(env, fall_reward)
    if terminal_on_fall_only and timeout_terminal:
        env.close()
        raise EnvError("env.terminal_on_fall_only and env.timeout_terminal contradict each other: only a failure "
                       "is terminal, or a time-out is too")
    if terminal_on_fall_only:
        env = TerminalOnFallOnly(env)
    if timeout_terminal:
        env = TimeOutTerminal(env)
    return env


def env_sizes(env: gym.Env) -> tuple[int, int, np.ndarray, np.ndarray]:
    """(obs_dim, act_dim, action_low, action_high) as float32 arrays."""
    space = env.action_space
    return (int(env.observation_space.shape[0]), int(space.shape[0]),
            space.low.astype(np.float32), space.high.astype(np.float32))
