"""n-step targets (algorithm.n_step): the chains the buffer builds, against sums over the
episodes themselves, on synthetic episodes that wrap the ring and on real BipedalWalker ones."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from td3walker import envs, replay as replay_lib, td3
from td3walker.config import TD3Config
from td3walker.errors import ConfigError

GAMMA = 0.9


def store(episodes, capacity, chunk_rows=7):
    """Add the episodes' transitions to an empty buffer in order, a chunk at a time; returns the
    buffer and, for every stored slot, (episode, step) of the transition in it."""
    rows = [(e, t) for e, episode in enumerate(episodes) for t in range(len(episode["reward"]))]
    obs_dim, act_dim = episodes[0]["obs"].shape[1], episodes[0]["action"].shape[1]
    replay = replay_lib.empty(capacity, obs_dim, act_dim)
    for start in range(0, len(rows), chunk_rows):
        part = rows[start:start + chunk_rows]
        pick = lambda name: np.array([episodes[e][name][t] for e, t in part], np.float32)  # noqa: E731
        chunk = replay_lib.Batch(pick("obs"), pick("action"), pick("reward"), pick("next_obs"), pick("terminal"))
        replay = replay_lib.add(replay, chunk, len(part))
    slots = {(start % capacity): row for start, row in enumerate(rows)}  # later rows overwrite earlier ones
    return replay, slots, len(rows)


def expected(episodes, e, t, n):
    """The n-step target's parts for step t of episode e, from the episode's own lists: rewards
    summed until n of them, a fall, or the episode's end (for the last, unfinished episode: its
    newest transition)."""
    ep = episodes[e]
    total, m = 0.0, 0
    while m < n and t + m < len(ep["reward"]):
        total += GAMMA ** m * ep["reward"][t + m]
        m += 1
        if ep["terminal"][t + m - 1]:
            break
    last = t + m - 1
    return total, ep["next_obs"][last], ep["terminal"][last], GAMMA ** m


def check_all_slots(replay, slots, episodes, n):
    index = jnp.arange(int(replay.size))
    batch, discount = replay_lib.gather_n_step(replay, index, n, GAMMA)
    for slot in range(int(replay.size)):
        e, t = slots[slot]
        reward, next_obs, terminal, disc = expected(episodes, e, t, n)
        np.testing.assert_allclose(batch.reward[slot], reward, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(batch.next_obs[slot], next_obs)
        assert batch.terminal[slot] == terminal
        np.testing.assert_allclose(discount[slot], disc, rtol=1e-6)
        np.testing.assert_array_equal(batch.obs[slot], episodes[e]["obs"][t])


def synthetic_episodes(rng, lengths, falls):
    episodes = []
    for length, fell in zip(lengths, falls):
        states = rng.standard_normal((length + 1, 3)).astype(np.float32)
        terminal = np.zeros(length, np.float32)
        terminal[-1] = float(fell)  # the others end by a time-out: not terminal
        episodes.append({"obs": states[:-1], "next_obs": states[1:], "terminal": terminal,
                         "action": rng.uniform(-1, 1, (length, 2)).astype(np.float32),
                         "reward": rng.standard_normal(length).astype(np.float32)})
    return episodes


@pytest.mark.parametrize("n", [1, 3, 5])
def test_chains_stop_at_falls_time_outs_and_the_newest_transition_across_the_ring(n):
    rng = np.random.default_rng(n)
    # 1-step episodes, falls and time-outs; 83 transitions into 40 slots, the last episode unfinished
    episodes = synthetic_episodes(rng, [6, 1, 9, 2, 12, 4, 1, 15, 10, 11, 12], [1, 0, 0, 1, 1, 0, 1, 0, 1, 0, 0])
    replay, slots, count = store(episodes, capacity=40)
    assert int(replay.size) == 40 and int(replay.position) == count % 40  # wrapped
    check_all_slots(replay, slots, episodes, n)


def test_one_step_chains_are_the_stored_transitions():
    rng = np.random.default_rng(0)
    replay, _, _ = store(synthetic_episodes(rng, [5, 8, 3], [1, 0, 1]), capacity=32)
    index = jnp.arange(16)
    batch, discount = replay_lib.gather_n_step(replay, index, 1, GAMMA)
    for got, want in zip(batch, replay_lib.gather(replay, index)):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(discount, GAMMA)


def test_chains_follow_real_bipedal_walker_episodes():
    """Random actions on the training env (a fall is terminal, a time-out, cut here at 60 steps,
    is not): the chain goes on exactly across a real episode's steps and stops at its end."""
    env = envs.make_env("BipedalWalker-v3", fall_reward=-1.0, terminal_on_fall_only=True)
    rng = np.random.default_rng(3)
    episodes = []
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        ep = {name: [] for name in ("obs", "action", "reward", "next_obs", "terminal")}
        for _ in range(60):
            action = rng.uniform(-1, 1, 4).astype(np.float32)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            for name, value in zip(ep, (obs, action, reward, next_obs, float(terminated))):
                ep[name].append(value)
            obs = next_obs
            if terminated or truncated:
                break
        episodes.append({name: np.array(values, np.float32) for name, values in ep.items()})
    env.close()
    replay, slots, _ = store(episodes, capacity=1000, chunk_rows=64)
    check_all_slots(replay, slots, episodes, 4)


def test_n_step_target_is_eq2_with_gamma_to_the_m():
    spec = td3.TD3Spec(3, 2, (-1.0, -1.0), (1.0, 1.0), width=8, gamma=0.97, n_step=3)
    state = td3.init(spec, jax.random.PRNGKey(0))
    rng = np.random.default_rng(1)
    reward, terminal = rng.standard_normal(16).astype(np.float32), (rng.random(16) < 0.3).astype(np.float32)
    next_obs, next_action = rng.standard_normal((16, 3)).astype(np.float32), rng.uniform(-1, 1, (16, 2)).astype(np.float32)
    discount = 0.97 ** rng.integers(1, 4, 16).astype(np.float32)
    got = td3.td_targets(spec, state.critic_target, reward, terminal, next_obs, next_action, discount)
    one_step = td3.td_targets(spec, state.critic_target, reward, terminal, next_obs, next_action)
    q_next = (one_step - reward) / 0.97  # (1 - terminal) * min Q, from the one-step target
    np.testing.assert_allclose(got, reward + discount * q_next, rtol=1e-5, atol=1e-5)


def test_config_checks_n_step():
    with pytest.raises(ConfigError, match="algorithm.n_step"):
        TD3Config().override("algorithm.n_step", 0)
    with pytest.raises(ConfigError, match="algorithm.n_step.*FORK"):
        TD3Config().override("algorithm.fork_model_width", 64).override("algorithm.n_step", 3)


def test_chains_never_run_past_the_newest_transition():
    """Slots after the newest hold old data or zeros; even where it would continue the chain,
    it is not taken."""
    rng = np.random.default_rng(2)
    episode = synthetic_episodes(rng, [8], [0])[0]
    arrays = replay_lib.empty_numpy(10, 3, 2)
    for name in ("obs", "action", "reward", "next_obs", "terminal"):
        arrays[name][:8] = episode[name]
    arrays["position"][...], arrays["size"][...] = 5, 5  # slots 5-7 are stale
    batch, discount = replay_lib.gather_n_step(replay_lib.from_numpy(arrays), jnp.array([3, 4]), 3, GAMMA)
    np.testing.assert_allclose(batch.reward, [episode["reward"][3] + GAMMA * episode["reward"][4],
                                              episode["reward"][4]], rtol=1e-6)
    np.testing.assert_allclose(discount, [GAMMA ** 2, GAMMA], rtol=1e-6)
    np.testing.assert_array_equal(batch.next_obs, episode["next_obs"][[4, 4]])


def test_the_learner_trains_on_n_step_batches():
    """run_updates with n_step = 3 takes the same step as one update on gather_n_step's batch."""
    rng = np.random.default_rng(4)
    episodes = synthetic_episodes(rng, [30, 25, 40], [1, 0, 0])
    replay, _, _ = store(episodes, capacity=128)
    spec = td3.TD3Spec(3, 2, (-1.0, -1.0), (1.0, 1.0), width=8, batch_size=16, gamma=0.97, n_step=3)
    state = td3.init(spec, jax.random.PRNGKey(0))
    got, _ = jax.jit(lambda s, r: td3.run_updates(spec, s, r, jnp.int32(1), 1))(state, replay)
    key, sample_key, noise_key = jax.random.split(state.key, 3)  # as run_updates draws them
    index = replay_lib.sample_indices(replay, sample_key, (1, 16))[0]
    eps = td3.smoothing_noise(spec, noise_key, (1, 16, 2))[0]
    batch, discount = replay_lib.gather_n_step(replay, index, 3, 0.97)
    assert float(discount.min()) < 0.97 ** 2  # some rows are 3-step
    want, _ = td3.update(spec, state._replace(key=key), batch, eps, 0.0, discount)
    for a, b in zip(jax.tree.leaves(got.critic), jax.tree.leaves(want.critic)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    one_step, _ = td3.update(spec, state._replace(key=key), replay_lib.gather(replay, index), eps)
    assert not np.allclose(jax.tree.leaves(got.critic)[0], jax.tree.leaves(one_step.critic)[0])


def test_a_fall_ends_the_chain_even_where_the_next_slot_would_continue_it():
    rng = np.random.default_rng(5)
    episode = synthetic_episodes(rng, [8], [0])[0]
    episode["terminal"][2] = 1.0  # a fall at step 2, with step 3 stored as if it went on
    replay, _, _ = store([episode], capacity=16)
    batch, discount = replay_lib.gather_n_step(replay, jnp.array([1, 2]), 3, GAMMA)
    np.testing.assert_allclose(batch.reward, [episode["reward"][1] + GAMMA * episode["reward"][2],
                                              episode["reward"][2]], rtol=1e-6)
    np.testing.assert_allclose(discount, [GAMMA ** 2, GAMMA], rtol=1e-6)
    np.testing.assert_array_equal(batch.terminal, [1.0, 1.0])
