"""Environments: ``make_env`` and the paper's training-only wrappers.

Every env td3walker builds is wrapped in ``EpisodeOutcome``, which reports on each step
``info["fell"]``, ``info["reached_goal"]`` and ``info["true_reward"]`` (gymnasium's own
reward, before any training wrapper changed it). The training wrappers sit on top:

- ``TrainingReward``: the -100 a fall earns becomes ``fall_reward`` (the paper: -1).
- ``TerminalOnFallOnly``: only a fall is terminal; reaching the goal ends the episode
  as truncated, so the TD target bootstraps as it does at the time limit.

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

from td3walker.config import GYMNASIUM_FALL_REWARD
from td3walker.errors import EnvError

GOAL_X = (TERRAIN_LENGTH - TERRAIN_GRASS) * TERRAIN_STEP  # where gymnasium ends a successful run


def is_bipedal_walker(env: gym.Env) -> bool:
    return isinstance(env.unwrapped, BipedalWalker)


class FreshWorldEachEpisode(gym.Wrapper):
    """Builds a new Box2D world at each reset.

    gymnasium's BipedalWalker keeps one world for the env's life and only destroys and re-adds
    its bodies at reset. The world's contact and broad-phase bookkeeping then depends on the
    episodes before, and the same seed and actions can give another trajectory (measured on
    BipedalWalker-v3: apart from the first step, or after 23-76 steps, then chaotically).
    With a new world each episode, a resumed run rebuilds its unfinished episode exactly, and
    an evaluation episode scores the same whichever episodes ran before it.
    """

    def reset(self, **kwargs):
        walker = self.env.unwrapped
        walker._destroy()  # its bodies leave the old world before that world is dropped
        walker.world = Box2D.b2World()
        return self.env.reset(**kwargs)


class EpisodeOutcome(gym.Wrapper):
    """Says, on each step, whether the walker fell or reached the goal, and the true reward.

    A fall is gymnasium's own test (hull touched the ground, or the walker left the course
    backwards), read from the env's state rather than guessed from the reward. Envs other
    than BipedalWalker never fall or reach a goal.
    """

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        fell = reached_goal = False
        if is_bipedal_walker(self.env):
            walker = self.env.unwrapped
            x = walker.hull.position[0]
            fell = bool(walker.game_over or x < 0)
            reached_goal = bool(not fell and x > GOAL_X)
        info = dict(info, fell=fell, reached_goal=reached_goal, true_reward=float(reward))
        return obs, reward, terminated, truncated, info


class TrainingReward(gym.Wrapper):
    """A falling step earns ``fall_reward`` instead of gymnasium's -100."""

    def __init__(self, env: gym.Env, fall_reward: float):
        super().__init__(env)
        self.fall_reward = float(fall_reward)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, self.fall_reward if info["fell"] else reward, terminated, truncated, info


class TerminalOnFallOnly(gym.Wrapper):
    """Only a fall is terminal; any other end of an episode becomes truncated."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated and not info["fell"]:
            terminated, truncated = False, True
        return obs, reward, terminated, truncated, info


def make_env(env_id: str, *, fall_reward: float = GYMNASIUM_FALL_REWARD, terminal_on_fall_only: bool = False,
             render_mode: str | None = None) -> gym.Env:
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
    if modified and not is_bipedal_walker(env):
        env.close()
        raise EnvError(f"env.fall_reward and env.terminal_on_fall_only apply to BipedalWalker only, not '{env_id}'")
    if is_bipedal_walker(env):
        env = FreshWorldEachEpisode(env)
    env = EpisodeOutcome(env)
    if fall_reward != GYMNASIUM_FALL_REWARD:
        env = TrainingReward(env, fall_reward)
    if terminal_on_fall_only:
        env = TerminalOnFallOnly(env)
    return env


def env_sizes(env: gym.Env) -> tuple[int, int, np.ndarray, np.ndarray]:
    """(obs_dim, act_dim, action_low, action_high) as float32 arrays."""
    space = env.action_space
    return (int(env.observation_space.shape[0]), int(space.shape[0]),
            space.low.astype(np.float32), space.high.astype(np.float32))
