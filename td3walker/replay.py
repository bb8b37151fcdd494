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


def sample(replay: Replay, key: jax.Array, batch_size: int) -> Batch:
    return gather(replay, sample_indices(replay, key, (batch_size,)))


def to_numpy(replay: Replay) -> dict[str, np.ndarray]:
    return {name: np.asarray(value) for name, value in replay._asdict().items()}


def from_numpy(arrays: dict[str, np.ndarray]) -> Replay:
    return Replay(**{name: jnp.asarray(arrays[name]) for name in Replay._fields})
