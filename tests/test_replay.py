"""The replay buffer: ring writes, the padding of a chunk, and uniform sampling."""

import jax
import numpy as np

from td3walker import replay as replay_lib


def chunk(first, n, rows=None):
    """A chunk whose transition i has reward first + i (``rows``: padded to that many rows)."""
    rows = rows or n
    reward = np.full(rows, -1.0, np.float32)
    reward[:n] = np.arange(first, first + n)
    return replay_lib.Batch(np.repeat(reward[:, None], 2, 1), np.zeros((rows, 1), np.float32), reward,
                            np.repeat(reward[:, None], 2, 1), np.zeros(rows, np.float32))


def test_add_writes_a_ring_that_overwrites_the_oldest_and_drops_the_padding():
    replay = replay_lib.empty(10, 2, 1)
    replay = replay_lib.add(replay, chunk(0, 6, rows=8), 6)  # 2 padding rows: not stored
    assert int(replay.size) == 6 and int(replay.position) == 6
    np.testing.assert_array_equal(replay.reward[:6], np.arange(6))
    np.testing.assert_array_equal(replay.reward[6:], 0.0)
    replay = replay_lib.add(replay, chunk(6, 7), 7)  # 13 in all: the 3 oldest are overwritten
    assert int(replay.size) == 10 and int(replay.position) == 3
    np.testing.assert_array_equal(replay.reward, [10, 11, 12, 3, 4, 5, 6, 7, 8, 9])
    np.testing.assert_array_equal(replay.obs[:, 0], replay.reward)
    np.testing.assert_array_equal(replay.next_obs[:, 1], replay.reward)


def test_sampling_is_uniform_over_the_stored_transitions_only():
    replay = replay_lib.add(replay_lib.empty(1000, 2, 1), chunk(0, 400), 400)
    indices = np.asarray(replay_lib.sample_indices(replay, jax.random.PRNGKey(0), (400, 256)))
    assert indices.min() == 0 and indices.max() == 399  # every stored row can be drawn, no empty one
    counts = np.bincount(indices.ravel() // 40, minlength=10)  # ten bins of 40 rows: 10,240 draws each
    assert counts.shape == (10,) and np.all(np.abs(counts - 10_240) < 4 * np.sqrt(10_240))
    batch = replay_lib.sample(replay, jax.random.PRNGKey(1), 64)
    np.testing.assert_array_equal(batch.obs[:, 0], batch.reward)  # rows gathered whole
