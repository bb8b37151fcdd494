"""Replay buffer held by the learner as JAX arrays and sampled inside jitted code.

The store is a ring of float32 arrays; ``add`` writes a padded chunk of transitions
in place (the buffer is donated by the caller), ``sample`` draws uniform indices.
Nothing crosses back to the host per update.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Replay(NamedTuple):
    obs: jax.Array  # (capacity, obs_dim) float32
    action: jax.Array  # (capacity, act_dim) float32
    reward: jax.Array  # (capacity,) float32
    next_obs: jax.Array  # (capacity, obs_dim) float32
    terminal: jax.Array  # (capacity,) float32: 1.0 where the target must not bootstrap
    position: jax.Array  # () int32: where the next transition goes
    size: jax.Array  # () int32: how many transitions are stored


class Batch(NamedTuple):
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array


def empty_numpy(capacity: int, obs_dim: int, act_dim: int) -> dict[str, np.ndarray]:
    """An empty store as writable numpy arrays (what ``from_numpy`` takes)."""
    z = lambda *shape: np.zeros(shape, np.float32)  # noqa: E731
    return {"obs": z(capacity, obs_dim), "action": z(capacity, act_dim), "reward": z(capacity),
            "next_obs": z(capacity, obs_dim), "terminal": z(capacity),
            "position": np.zeros((), np.int32), "size": np.zeros((), np.int32)}


def empty(capacity: int, obs_dim: int, act_dim: int) -> Replay:
    return from_numpy(empty_numpy(capacity, obs_dim, act_dim))


def add(replay: Replay, chunk: Batch, count: jax.Array) -> Replay:
    """Append the first ``count`` rows of ``chunk`` (a fixed-size, padded array set)."""
    capacity = replay.reward.shape[0]
    rows = jnp.arange(chunk.reward.shape[0])
    index = jnp.where(rows < count, (replay.position + rows) % capacity, capacity)  # padding -> dropped
    put = lambda store, values: store.at[index].set(values, mode="drop")  # noqa: E731
    return Replay(
        put(replay.obs, chunk.obs), put(replay.action, chunk.action), put(replay.reward, chunk.reward),
        put(replay.next_obs, chunk.next_obs), put(replay.terminal, chunk.terminal),
        (replay.position + count) % capacity, jnp.minimum(replay.size + count, capacity),
    )


def sample_indices(replay: Replay, key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Uniform indices into the stored transitions."""
    return jax.random.randint(key, shape, 0, replay.size)


def gather(replay: Replay, index: jax.Array) -> Batch:
    return Batch(replay.obs[index], replay.action[index], replay.reward[index],
                 replay.next_obs[index], replay.terminal[index])


def gather_n_step(replay: Replay, index: jax.Array, n: int, gamma: float) -> tuple[Batch, jax.Array]:
    """n-step transitions from ``index``: the discounted sum of up to ``n`` rewards of the same
    episode as the reward, the next_obs and terminal of the last transition taken, and
    gamma ** (transitions taken), the discount of the target's bootstrap.

    A chain goes on from one stored transition to the next while it did not fall, the next one
    is stored (not past the newest), and the next one starts where it ended (its obs equals this
    next_obs). Episodes are stored in order, step by step, so a new episode's first observation
    ends the chain: after a time-out it bootstraps from the time-out's own next_obs."""
    capacity = replay.reward.shape[0]
    first = gather(replay, index)
    newer = (replay.position - 1 - index) % capacity  # transitions stored after this one
    reward, end_obs, terminal = first.reward, first.next_obs, first.terminal  # of the chain so far
    taken = jnp.ones_like(reward)
    going = terminal == 0.0
    for k in range(1, n):
        j = (index + k) % capacity
        going = going & (k <= newer) & (replay.obs[j] == end_obs).all(axis=-1)
        reward = reward + jnp.where(going, gamma ** k * replay.reward[j], 0.0)
        end_obs = jnp.where(going[:, None], replay.next_obs[j], end_obs)
        terminal = jnp.where(going, replay.terminal[j], terminal)
        taken = taken + going
        going = going & (terminal == 0.0)
    return Batch(first.obs, first.action, reward, end_obs, terminal), jnp.power(jnp.float32(gamma), taken)


def sample(replay: Replay, key: jax.Array, batch_size: int) -> Batch:
    return gather(replay, sample_indices(replay, key, (batch_size,)))


def to_numpy(replay: Replay) -> dict[str, np.ndarray]:
    return {name: np.asarray(value) for name, value in replay._asdict().items()}


def from_numpy(arrays: dict[str, np.ndarray]) -> Replay:
    return Replay(**{name: jnp.asarray(arrays[name]) for name in Replay._fields})
