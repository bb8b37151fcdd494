"""Collecting experience: the training env, the exploration noise, and the episode in hand.

The collector steps its env with an actor plus Gaussian exploration noise (uniform random
actions before learning starts) and hands back each chunk of transitions for the replay
buffer. It records how the current episode began and which actions it took, so that a
resumed run can replay the unfinished episode exactly.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from td3walker import replay as replay_lib
from td3walker.config import TD3Config
from td3walker.counters import Counters
from td3walker.envs import env_sizes, make_env
from td3walker.errors import CheckpointError, TrainingDiverged
from td3walker.noise import exploration_sigma

EPISODE_KEYS = ("ep_return", "ep_training_return", "ep_length", "episode_reset", "numpy_rng")


class Collector:
    def __init__(self, config: TD3Config):
        self.config = config
        self.env = make_env(config.env.id, fall_reward=config.env.fall_reward,
                            terminal_on_fall_only=config.env.terminal_on_fall_only,
                            timeout_terminal=config.env.timeout_terminal)
        self.obs_dim, self.act_dim, self.low, self.high = env_sizes(self.env)
        self.scale = (self.high - self.low) / 2
        self.rng = np.random.default_rng(config.training.seed)  # actions: random, then noise
        self.obs: np.ndarray | None = None
        self.ep_return = self.ep_training_return = 0.0  # true and training reward of the episode in hand
        self.ep_length = 0
        self.episode_reset: dict = {}  # how the episode in hand began: a seed, or the env's RNG state
        self.episode_actions: list[np.ndarray] = []

    def reset(self, seed: int | None = None) -> None:
        """Begin an episode (with ``seed``: the run's first)."""
        if seed is not None:
            self.episode_reset = {"seed": seed}
        else:
            self.episode_reset = {"rng_state": self.env.unwrapped.np_random.bit_generator.state}
        self.episode_actions = []
        self.obs, _ = self.env.reset(seed=seed)

    def sigma(self, counters: Counters) -> float:
        learning_steps = counters.env_steps - self.config.algorithm.learning_starts
        return exploration_sigma(self.config.noise, learning_steps, counters.learning_episodes)

    def collect(self, n: int, actor: Callable[[np.ndarray], np.ndarray], counters: Counters,
                episode_ended: Callable[[dict], None]) -> replay_lib.Batch:
        """``n`` env steps with ``actor``; returns them as a chunk of ``training.chunk_size`` rows
        for the buffer (the first ``n`` filled). Each ended episode's row goes to ``episode_ended``."""
        size = self.config.training.chunk_size
        chunk = replay_lib.Batch(np.zeros((size, self.obs_dim), np.float32), np.zeros((size, self.act_dim), np.float32),
                                 np.zeros(size, np.float32), np.zeros((size, self.obs_dim), np.float32),
                                 np.zeros(size, np.float32))
        starts = self.config.algorithm.learning_starts
        for i in range(n):
            if counters.env_steps < starts:
                action = self.rng.uniform(self.low, self.high).astype(np.float32)
            else:
                noise = self.rng.normal(0.0, self.sigma(counters), self.act_dim) * self.scale
                action = np.clip(actor(self.obs) + noise, self.low, self.high).astype(np.float32)
                if not np.isfinite(action).all():  # NaN would reach the physics engine and crash it
                    raise TrainingDiverged(f"training diverged: the actor's action is not finite at env step "
                                           f"{counters.env_steps} (try a lower algorithm.actor_lr or critic_lr)")
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            self.episode_actions.append(action)
            chunk.obs[i], chunk.action[i], chunk.reward[i] = self.obs, action, reward
            chunk.next_obs[i], chunk.terminal[i] = next_obs, float(terminated)
            counters.env_steps += 1
            self.ep_return += info["true_reward"]
            self.ep_training_return += float(reward)
            self.ep_length += 1
            if terminated or truncated:
                self._end_episode(info, counters, episode_ended)
            else:
                self.obs = next_obs
        return chunk

    def _end_episode(self, info: dict, counters: Counters, episode_ended: Callable[[dict], None]) -> None:
        counters.episodes += 1
        episode_ended({"episode": counters.episodes, "env_steps": counters.env_steps, "return": self.ep_return,
                       "training_return": self.ep_training_return, "length": self.ep_length,
                       "fell": info["fell"], "reached_goal": info["reached_goal"], "sigma": self.sigma(counters)})
        if counters.env_steps > self.config.algorithm.learning_starts:
            counters.learning_episodes += 1
        counters.last_return = self.ep_return
        self.ep_return = self.ep_training_return = 0.0
        self.ep_length = 0
        self.reset()

    # -- checkpoint ---------------------------------------------------------------------
    def state(self) -> tuple[dict, list[np.ndarray]]:
        """The episode in hand and the action RNG (JSON), and the episode's actions so far
        (a copied list of references: cheap enough to take at every chunk)."""
        saved = {"ep_return": self.ep_return, "ep_training_return": self.ep_training_return,
                 "ep_length": self.ep_length, "episode_reset": self.episode_reset,
                 "numpy_rng": self.rng.bit_generator.state}
        return saved, list(self.episode_actions)

    def restore(self, saved: dict, actions: np.ndarray, source: str) -> None:
        """Put the env back where ``state`` found it: the episode's reset, then its actions replayed."""
        missing = [key for key in EPISODE_KEYS if key not in saved]
        if missing:
            raise CheckpointError(f"{source}: corrupt checkpoint metadata (missing {', '.join(missing)})")
        self.ep_return, self.ep_training_return = saved["ep_return"], saved["ep_training_return"]
        self.ep_length = saved["ep_length"]
        self.rng.bit_generator.state = saved["numpy_rng"]
        reset = saved["episode_reset"]
        if "seed" in reset:
            self.reset(seed=reset["seed"])
        else:
            self.env.unwrapped.np_random.bit_generator.state = reset["rng_state"]
            self.reset()
        for action in actions:
            self.obs, *_ = self.env.step(action)
            self.episode_actions.append(action)

    def close(self) -> None:
        self.env.close()
