"""Learning: the learner state, the replay buffer it holds, and the update schedule.

After each chunk of env steps one jitted call (``td3.make_learn``) appends the chunk to the
buffer and runs the update groups due: ``updates_per_step`` critic updates per env step once
``learning_starts`` steps were taken, in whole groups of ``policy_delay`` (an update left
over waits for the next chunk). JAX runs the call asynchronously, so the env collects the
next chunk meanwhile: the exploring actor is at most one chunk of updates old.
"""

from __future__ import annotations

import math
import os

import jax
import numpy as np

from td3walker import compile_cache, td3, threads
from td3walker import replay as replay_lib
from td3walker.config import TD3Config
from td3walker.errors import ConfigError, TrainingDiverged
from td3walker.policy import layer_tensors, layers_from_tensors

Layers = list[dict[str, np.ndarray]]


def updates_due(config: TD3Config, env_steps: int) -> int:
    """Critic updates owed after ``env_steps`` env steps: ``updates_per_step`` for every step past
    ``learning_starts`` (as in the reference TD3, which trains once t >= start_timesteps)."""
    a = config.algorithm
    return math.floor(max(0, env_steps - a.learning_starts) * a.updates_per_step + 1e-9)


def ema_update(average: Layers, layers: Layers, steps: int, horizon: int) -> Layers:
    """The moving average of the actor's weights after ``steps`` more env steps: it keeps
    exp(-steps / horizon) of itself and takes the rest from ``layers`` (new arrays: the old
    ones may be held by a checkpoint being written)."""
    keep = np.float32(math.exp(-steps / horizon))
    return [{k: keep * a[k] + (1 - keep) * layer[k] for k in ("w", "b")} for a, layer in zip(average, layers)]


class Learner:
    def __init__(self, config: TD3Config, obs_dim: int, act_dim: int, low: np.ndarray, high: np.ndarray):
        t, a = config.training, config.algorithm
        threads.start_backend(t.learner_threads)  # before anything here uses JAX
        compile_cache.enable()  # before the first compile
        self.config = config
        self.spec = td3.TD3Spec.from_config(a, obs_dim, act_dim, low, high)
        self.state = td3.init(self.spec, jax.random.PRNGKey(t.seed))
        self.replay = empty_replay(a.replay_size, obs_dim, act_dim)
        # a chunk of n env steps owes at most ceil(n * updates_per_step) updates, plus fewer than
        # policy_delay left over from the chunk before: whole groups of at most this many
        delay = a.policy_delay
        self.max_updates = math.ceil(math.ceil(t.chunk_size * a.updates_per_step) / delay) * delay
        self.learn_call = td3.make_learn(self.spec, self.max_updates)
        self.ema_steps = t.policy_ema_steps
        self.exploring: Layers | None = None  # the actor that explores: one chunk of updates behind
        self.ema: Layers | None = None  # with training.policy_ema_steps: the actor's moving average
        self.metrics: td3.Metrics | None = None  # of the last chunk that updated, not yet logged

    def start(self) -> None:
        """The exploring actor (and its moving average), if a checkpoint did not bring them."""
        if self.exploring is None:
            self.exploring = td3.actor_numpy(self.state)
        if self.ema_steps and self.ema is None:
            self.ema = self.exploring

    def refresh_actor(self, steps: int) -> None:
        """Take the learner's actor to explore with (waits for the chunk of updates in flight),
        and move the moving average ``steps`` env steps on."""
        self.exploring = td3.actor_numpy(self.state)
        if self.ema_steps:
            self.ema = ema_update(self.ema, self.exploring, steps, self.ema_steps)

    def learn(self, chunk: replay_lib.Batch, n_new: int, counters) -> int:
        """Store ``n_new`` transitions of ``chunk`` and dispatch the update groups now due;
        returns the critic updates dispatched."""
        groups = (updates_due(self.config, counters.env_steps) - counters.updates_dispatched) // self.spec.policy_delay
        n_updates = groups * self.spec.policy_delay
        if not 0 <= n_updates <= self.max_updates:  # cannot happen: see max_updates
            raise RuntimeError(f"internal error: {n_updates} updates due for one chunk (at most {self.max_updates})")
        self.state, self.replay, metrics = self.learn_call(self.state, self.replay, chunk, n_new, groups)
        counters.updates_dispatched += n_updates
        if n_updates:
            self.metrics = metrics
        return n_updates

    def take_metrics(self) -> dict[str, float] | None:
        """The last updating chunk's losses, once (waits for them)."""
        metrics, self.metrics = self.metrics, None
        if metrics is None:
            return None
        return {"losses/critic": float(metrics.critic_loss), "losses/actor": float(metrics.actor_loss),
                "losses/q1_mean": float(metrics.q_mean)}

    def output_layers(self) -> Layers:
        """The policy evaluated and saved: the actor's moving average, or the learner's actor."""
        return self.ema if self.ema_steps else td3.actor_numpy(self.state)

    def check_finite(self, env_steps: int) -> None:
        """Raise TrainingDiverged if any learner weight or optimiser moment is NaN or infinite."""
        if not all(bool(np.isfinite(leaf).all()) for leaf in jax.tree_util.tree_leaves(self.state)
                   if np.issubdtype(np.asarray(leaf).dtype, np.floating)):
            raise TrainingDiverged(f"training diverged: the learner's weights are not finite at env step "
                                   f"{env_steps} (try a lower algorithm.actor_lr or critic_lr)")

    # -- checkpoint ---------------------------------------------------------------------
    def checkpoint_bytes(self, env_steps: int) -> int:
        """About the size of the next checkpoint after ``env_steps``: the buffer as filled by then, the learner."""
        t, a = self.config.training, self.config.algorithm
        rows = min(a.replay_size, env_steps + (t.checkpoint_every or t.total_steps))
        learner = sum(np.asarray(leaf).nbytes for leaf in jax.tree_util.tree_leaves(self.state))
        return rows * (2 * self.spec.obs_dim + self.spec.act_dim + 2) * 4 + learner

    def actors(self) -> tuple[Layers, Layers | None]:
        """The exploring actor and the moving average, as references (cheap at every chunk)."""
        return self.exploring, self.ema

    @staticmethod
    def actor_arrays(actors: tuple[Layers, Layers | None]) -> dict[str, np.ndarray]:
        exploring, ema = actors
        arrays = layer_tensors(exploring)
        if ema is not None:
            arrays.update(layer_tensors(ema, prefix="ema"))
        return arrays

    def restore(self, state: td3.LearnerState, replay: replay_lib.Replay, arrays: dict[str, np.ndarray]) -> None:
        self.state, self.replay = state, replay
        n_layers = len(state.actor)
        self.exploring = layers_from_tensors(arrays, n_layers)
        if self.ema_steps and "ema.0.w" in arrays:  # else (a branch that turns it on): from the actor
            self.ema = layers_from_tensors(arrays, n_layers, prefix="ema")


def empty_replay(capacity: int, obs_dim: int, act_dim: int) -> replay_lib.Replay:
    """The buffer, or a ConfigError if it cannot fit in this machine's memory."""
    need = capacity * (2 * obs_dim + act_dim + 2) * 4
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # not every OS tells
        have = None
    problem = (f"'algorithm.replay_size' {capacity:,} needs {need / 2**30:,.1f} GiB for its buffer, more than "
               f"{'the' if have is None else f'the {have / 2**30:,.1f} GiB of'} memory this machine has")
    if have is not None and need > have:
        raise ConfigError(problem)
    try:
        return replay_lib.empty(capacity, obs_dim, act_dim)
    except MemoryError:
        raise ConfigError(problem) from None
